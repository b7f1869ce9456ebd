"""Street View's plane-based depth model: decoding, encoding, depth maps.

The scene around a panorama is approximated by planes fitted to LiDAR points.
The payload is a small binary blob, little endian (thesis fig. 3.6, appendix
A.6, with the label size as served today):

    header  <B H H H B>   header size (8), number of planes, grid width,
                          grid height, byte offset of the labels (one byte,
                          at byte 7)
    labels  width*height  uint8 plane index per grid cell, row-major; 0 = no
                          plane (sky)
    planes  n * <4f>      unit normal (nx, ny, nz) and distance d, in the
                          panorama frame (x right, y forward, z up)

A point ``X`` on plane ``k`` satisfies ``n_k . X = d_k``, so the distance along
a unit ray ``p`` is ``d_k / (p . n_k)`` (thesis eq. 3.4). The label grid is
aligned with the panorama image, not mirrored.

Transport wrappers differ by endpoint: the older metadata endpoint sends
url-safe base64 of zlib-compressed bytes; the current search endpoint sends
base64 whose decoded text is itself url-safe base64 of the raw blob. Both are
detected.
"""

from __future__ import annotations

import base64
import binascii
import re
import struct
import zlib
from dataclasses import dataclass

import numpy as np

from perloc.collect.panorama import angles_to_rays, equirect_angles
from perloc.errors import PerlocError

HEADER = struct.Struct("<BHHHB")
MAX_BLOB = 64 << 20  # bytes; a real model is ~135 KB (a 512 x 256 grid and its planes)
_BASE64_TEXT = re.compile(rb"^[A-Za-z0-9+/_\-]+={0,2}$")


class DepthPayloadError(PerlocError):
    """A depth payload that cannot be decoded (bad base64, truncated, inconsistent)."""


@dataclass(frozen=True)
class DepthModel:
    """Plane labels on a grid aligned with the panorama, and the planes they index."""

    labels: np.ndarray  # (height, width) integer plane index, 0 = no plane
    planes: np.ndarray  # (n_planes, 4) float32 rows (nx, ny, nz, d); row 0 unused

    @property
    def width(self) -> int:
        return int(self.labels.shape[1])

    @property
    def height(self) -> int:
        return int(self.labels.shape[0])

    def ray_depth(self, labels: np.ndarray, rays: np.ndarray) -> np.ndarray:
        """Distance along unit ``rays`` (..., 3) to the planes ``labels`` (...) name.

        NaN where there is no plane (label 0) or the ray does not meet the
        plane in front of the camera.
        """
        plane = self.planes[labels]
        denom = np.einsum("...i,...i->...", rays, plane[..., :3].astype(np.float64))
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = plane[..., 3] / denom
        depth[(labels == 0) | ~(depth > 0)] = np.nan
        return depth.astype(np.float32)

    def labels_at(self, px: np.ndarray, py: np.ndarray, width: int, height: int) -> np.ndarray:
        """Nearest grid label for continuous pixel coordinates of a ``width`` x ``height`` image."""
        gx = np.floor((px + 0.5) * (self.width / width)).astype(np.int64) % self.width
        gy = np.clip(np.floor((py + 0.5) * (self.height / height)).astype(np.int64), 0,
                     self.height - 1)
        return self.labels[gy, gx]

    def equirect_depth(self, width: int | None = None, height: int | None = None) -> np.ndarray:
        """Equirectangular depth map (float32 metres along the ray, NaN = no plane)."""
        width = width or self.width
        height = height or self.height
        lam, phi = equirect_angles(width, height)
        rays = angles_to_rays(lam[None, :], phi[:, None])
        cols = np.floor((np.arange(width) + 0.5) * (self.width / width)).astype(np.int64)
        rows = np.floor((np.arange(height) + 0.5) * (self.height / height)).astype(np.int64)
        labels = self.labels[rows[:, None], cols[None, :]]
        return self.ray_depth(labels, rays)


_URLSAFE = bytes.maketrans(b"-_", b"+/")


def _b64decode(data: bytes, what: str) -> bytes:
    if not data.isascii():
        raise DepthPayloadError(f"depth payload: {what} is not base64 text")
    if any(c in data for c in b" \t\r\n"):
        data = b"".join(data.split())
    data = data.rstrip(b"=").translate(_URLSAFE)
    if not data or len(data) % 4 == 1:
        raise DepthPayloadError(f"depth payload: {what} is not base64 text of a valid length")
    data += b"=" * ((4 - len(data) % 4) % 4)
    try:
        return base64.b64decode(data, validate=True)
    except binascii.Error as exc:
        raise DepthPayloadError(f"depth payload: {what} is not valid base64 ({exc})") from None


def _looks_like_blob(raw: bytes) -> bool:
    return len(raw) >= HEADER.size and raw[0] == HEADER.size


def unwrap_payload(payload: str | bytes) -> bytes:
    """Remove the transport layers (base64, zlib, base64 twice) and return the raw blob."""
    data = payload.encode("ascii", "replace") if isinstance(payload, str) else bytes(payload)
    if _looks_like_blob(data):
        return data  # already raw
    raw = _b64decode(data, "the payload")
    for _ in range(3):  # at most: base64 -> base64 -> zlib
        if raw[:1] == b"\x78":
            try:
                inflate = zlib.decompressobj()
                inflated = inflate.decompress(raw, MAX_BLOB + 1)
            except zlib.error:
                pass
            else:
                if len(inflated) > MAX_BLOB:
                    raise DepthPayloadError(f"depth payload: the zlib layer inflates to more "
                                            f"than {MAX_BLOB >> 20} MB")
                raw = inflated
                continue
        if _looks_like_blob(raw):
            return raw
        if raw[:64].strip() and _BASE64_TEXT.match(raw[:64].strip()):
            raw = _b64decode(raw, "the inner base64 layer")
            continue
        break
    if not _looks_like_blob(raw):
        raise DepthPayloadError(
            "depth payload: decoded data does not start with the 8-byte depth header"
        )
    return raw


def parse_depth_blob(raw: bytes) -> DepthModel:
    """Parse the raw binary depth blob (see the module docstring)."""
    if len(raw) < HEADER.size:
        raise DepthPayloadError(f"depth payload: {len(raw)} bytes is shorter than the header")
    header_size, n_planes, width, height, offset = HEADER.unpack_from(raw)
    if header_size != HEADER.size:
        raise DepthPayloadError(f"depth payload: header size {header_size}, expected 8")
    if width == 0 or height == 0:
        raise DepthPayloadError(f"depth payload: empty label grid {width}x{height}")
    if offset < HEADER.size:
        raise DepthPayloadError(f"depth payload: label offset {offset} lies inside the header")
    n_cells = width * height
    # Labels are one byte today; a model with more than 256 planes would need
    # two, so the size of the blob decides.
    for label_bytes in (1, 2):
        if len(raw) == offset + label_bytes * n_cells + 16 * n_planes:
            break
    else:
        expected = offset + n_cells + 16 * n_planes
        raise DepthPayloadError(
            f"depth payload: {len(raw)} bytes, expected {expected} for {n_planes} planes "
            f"on a {width}x{height} grid (truncated or wrong sizes)"
        )
    dtype = np.uint8 if label_bytes == 1 else np.dtype("<u2")
    labels = np.frombuffer(raw, dtype, n_cells, offset).reshape(height, width).copy()
    planes = np.frombuffer(raw, "<f4", 4 * n_planes, offset + label_bytes * n_cells)
    planes = planes.reshape(n_planes, 4).astype(np.float32)
    if n_planes == 0 and labels.any():
        raise DepthPayloadError("depth payload: labels name planes but the plane list is empty")
    top = int(labels.max())
    if top >= max(n_planes, 1):
        raise DepthPayloadError(
            f"depth payload: label {top} points past the plane list ({n_planes} planes)"
        )
    if not np.isfinite(planes).all():
        raise DepthPayloadError("depth payload: plane parameters are not finite numbers")
    return DepthModel(labels=labels, planes=planes)


def decode_depth_payload(payload: str | bytes) -> DepthModel:
    """Decode a depth payload as served (any of the transport wrappers) into a model.

    Raises :class:`DepthPayloadError` with a one-line reason on any malformed input.
    """
    return parse_depth_blob(unwrap_payload(payload))


def encode_depth_blob(model: DepthModel) -> bytes:
    """The raw binary blob of a depth model (inverse of :func:`parse_depth_blob`)."""
    planes = np.asarray(model.planes, dtype="<f4")
    labels = np.asarray(model.labels)
    n_planes = planes.shape[0]
    if n_planes > 65535 or labels.max(initial=0) >= max(n_planes, 1):
        raise DepthPayloadError("depth model: labels and plane list do not fit together")
    label_dtype = np.uint8 if n_planes <= 256 else np.dtype("<u2")
    header = HEADER.pack(HEADER.size, n_planes, labels.shape[1], labels.shape[0], HEADER.size)
    return header + labels.astype(label_dtype).tobytes() + planes.tobytes()


def encode_depth_payload(model: DepthModel, *, compress: bool = False,
                         double_base64: bool = True) -> str:
    """Encode a model as a server sends it.

    ``double_base64`` is today's search endpoint (standard base64 of url-safe
    base64 text); ``compress`` is the older metadata endpoint (url-safe base64
    of zlib bytes).
    """
    raw = encode_depth_blob(model)
    if compress:
        raw = zlib.compress(raw, 9)
    text = base64.urlsafe_b64encode(raw).rstrip(b"=")
    if double_base64:
        text = base64.b64encode(text)
    return text.decode("ascii")
