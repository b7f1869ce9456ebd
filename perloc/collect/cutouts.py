"""Perspective cut-outs (images and pixel-aligned depth) from equirectangular panoramas.

A view is a pinhole camera at the panorama's centre, given by its absolute
compass yaw (clockwise from north), pitch (positive up), roll, horizontal field
of view and output size. The panorama's centre column faces its compass
heading ``H``, so a view of absolute yaw ``y`` looks ``y - H`` degrees to the
right of the centre column.

A yaw rotation of the camera is a horizontal shift of its sampling
coordinates in the equirectangular image, so the coordinates of each distinct
(pitch, roll, fov, size) are computed once per panorama size and reused for
every yaw and every panorama (:class:`CutoutPlan`): the crawler's case of many
panoramas of the same size costs one ``cv2.remap`` per view.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from perloc.collect.depth import DepthModel, decode_depth_payload
from perloc.collect.panorama import rays_to_equirect, read_panorama
from perloc.errors import PerlocError
from perloc.io import write_image, write_npy

DEFAULT_SIZE = (1024, 768)  # width, height (thesis section 3.6)
DEFAULT_FOV = 90.0
DEFAULT_YAW_COUNT = 12
DEFAULT_PITCHES = (4.0, 28.0)


class CutoutError(PerlocError):
    """A view that cannot be cut (bad field of view, size, ...)."""


@dataclass(frozen=True)
class View:
    """A pinhole view: angles in degrees, size in pixels."""

    yaw: float
    pitch: float = DEFAULT_PITCHES[0]
    fov: float = DEFAULT_FOV
    width: int = DEFAULT_SIZE[0]
    height: int = DEFAULT_SIZE[1]
    roll: float = 0.0

    def __post_init__(self) -> None:
        if not 0 < self.fov < 180:
            raise CutoutError(f"field of view {self.fov} deg: must be in (0, 180)")
        if self.width <= 0 or self.height <= 0:
            raise CutoutError(f"view size {self.width}x{self.height}: must be positive")
        if not -90 <= self.pitch <= 90:
            raise CutoutError(f"pitch {self.pitch} deg: must be in [-90, 90]")

    @property
    def focal(self) -> float:
        """Focal length in pixels."""
        return (self.width / 2) / math.tan(math.radians(self.fov) / 2)

    def intrinsics(self) -> np.ndarray:
        """The 3x3 camera matrix K (pixel centres at integer coordinates)."""
        f = self.focal
        return np.array(
            [[f, 0, (self.width - 1) / 2], [0, f, (self.height - 1) / 2], [0, 0, 1]]
        )


def default_views(
    yaws: int | Sequence[float] = DEFAULT_YAW_COUNT,
    pitches: Sequence[float] = DEFAULT_PITCHES,
    fov: float = DEFAULT_FOV,
    size: tuple[int, int] = DEFAULT_SIZE,
) -> list[View]:
    """The thesis' views: ``yaws`` evenly spaced (or the given list) times ``pitches``."""
    if isinstance(yaws, int):
        yaws = [i * 360.0 / yaws for i in range(yaws)]
    return [View(float(y), float(p), fov, size[0], size[1]) for p in pitches for y in yaws]


def view_rotation(view: View, relative_yaw: float | None = None) -> np.ndarray:
    """The 3x3 rotation from a view's camera frame (x right, y forward, z up) to the
    panorama frame; ``relative_yaw`` is the yaw from the panorama's centre column (defaults
    to ``view.yaw``, i.e. a panorama facing north)."""
    yaw = math.radians(view.yaw if relative_yaw is None else relative_yaw)
    pitch, roll = math.radians(view.pitch), math.radians(view.roll)
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    roll_m = np.array([[cr, 0, sr], [0, 1, 0], [-sr, 0, cr]])  # about the optical axis
    pitch_m = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])  # about x: forward tilts up
    yaw_m = np.array([[cy, sy, 0], [-sy, cy, 0], [0, 0, 1]])  # about z: clockwise from above
    return yaw_m @ pitch_m @ roll_m


def pixel_rays(view: View, x: np.ndarray, y: np.ndarray,
               relative_yaw: float | None = None) -> np.ndarray:
    """Unit rays (..., 3) in the panorama frame through pixel coordinates ``x``, ``y`` of a
    view (pixel centres at integer coordinates, as OpenCV's keypoints)."""
    f = view.focal
    x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
    cam = np.empty((*x.shape, 3))
    cam[..., 0] = (x - (view.width - 1) / 2) / f
    cam[..., 1] = 1.0
    cam[..., 2] = ((view.height - 1) / 2 - y) / f
    cam /= np.linalg.norm(cam, axis=-1, keepdims=True)
    return cam @ view_rotation(view, relative_yaw).T


def view_rays(view: View, relative_yaw: float | None = None) -> np.ndarray:
    """Unit rays (height, width, 3) of a view in the panorama frame (x right, y fwd, z up).

    ``relative_yaw`` is the yaw from the panorama's centre column (defaults to
    ``view.yaw``, i.e. a panorama facing north).
    """
    x = np.arange(view.width, dtype=np.float64)[None, :]
    y = np.arange(view.height, dtype=np.float64)[:, None]
    return pixel_rays(view, x, y, relative_yaw)


@dataclass
class _BaseMaps:
    map_x: np.ndarray  # float32, sampling column at relative yaw 0
    map_y: np.ndarray  # float32, sampling row
    rays: np.ndarray | None = None  # float32 rays at relative yaw 0 (for depth)


class CutoutPlan:
    """Sampling maps for views of panoramas of one size, computed once and reused.

    >>> plan = CutoutPlan(6656, 3328)
    >>> images = plan.cut(panorama, heading=63.9, views=default_views())
    """

    def __init__(self, pano_width: int, pano_height: int) -> None:
        self.pano_width = int(pano_width)
        self.pano_height = int(pano_height)
        self._maps: dict[tuple, _BaseMaps] = {}

    def _base(self, view: View) -> _BaseMaps:
        key = (view.pitch, view.roll, view.fov, view.width, view.height)
        maps = self._maps.get(key)
        if maps is None:
            rays = view_rays(view, relative_yaw=0.0)
            px, py = rays_to_equirect(rays, self.pano_width, self.pano_height)
            # Rows stay inside the image (no wrap over the poles); columns wrap.
            py = np.clip(py, 0, self.pano_height - 1)
            maps = _BaseMaps(px.astype(np.float32), py.astype(np.float32))
            self._maps[key] = maps
        return maps

    def _shift(self, view: View, heading: float) -> float:
        """Column shift that turns the yaw-0 maps into the view's yaw."""
        relative = (view.yaw - heading) % 360.0
        return relative * self.pano_width / 360.0

    def sampling_maps(self, view: View, heading: float) -> tuple[np.ndarray, np.ndarray]:
        """Float32 (map_x, map_y) in [-0.5, width) x [0, height - 1] for ``cv2.remap``."""
        base = self._base(view)
        # OpenCV's element-wise ops: several times faster than numpy's float
        # modulo on maps of a million entries, which would dominate the remap.
        map_x = cv2.add(base.map_x, self._shift(view, heading))
        wrapped = cv2.compare(map_x, float(self.pano_width), cv2.CMP_GE)
        cv2.subtract(map_x, float(self.pano_width), dst=map_x, mask=wrapped)
        return map_x, base.map_y

    def cut_image(self, panorama: np.ndarray, heading: float, view: View) -> np.ndarray:
        """Bilinear perspective image of one view, wrapping around the 0/360 seam."""
        self._check(panorama)
        map_x, map_y = self.sampling_maps(view, heading)
        return cv2.remap(panorama, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)

    def cut(self, panorama: np.ndarray, heading: float,
            views: Iterable[View]) -> list[np.ndarray]:
        """Perspective images of several views of one panorama."""
        return [self.cut_image(panorama, heading, v) for v in views]

    def cut_depth(self, model: DepthModel, heading: float, view: View) -> np.ndarray:
        """Pixel-aligned depth (float32 metres along the ray, NaN = none) of one view.

        Labels are sampled nearest-neighbour from the label grid; the depth of
        each output pixel is then the exact intersection of its own ray with
        its plane (thesis section 3.8), not an interpolated depth value.
        """
        base = self._base(view)
        if base.rays is None:
            base.rays = view_rays(view, relative_yaw=0.0).astype(np.float32)
        map_x, map_y = self.sampling_maps(view, heading)
        labels = model.labels_at(map_x, map_y, self.pano_width, self.pano_height)
        relative = math.radians((view.yaw - heading) % 360.0)
        c, s = math.cos(relative), math.sin(relative)
        rays = base.rays @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float32)
        return model.ray_depth(labels, rays)

    def _check(self, panorama: np.ndarray) -> None:
        if panorama.shape[1] != self.pano_width or panorama.shape[0] != self.pano_height:
            raise CutoutError(
                f"panorama is {panorama.shape[1]}x{panorama.shape[0]}, this plan was made "
                f"for {self.pano_width}x{self.pano_height}"
            )


def cut_views(panorama: np.ndarray, heading: float, views: Iterable[View]) -> list[np.ndarray]:
    """One-off convenience: perspective images of ``views`` of one panorama."""
    plan = CutoutPlan(panorama.shape[1], panorama.shape[0])
    return plan.cut(panorama, heading, views)


def depth_to_png(depth: np.ndarray, max_depth: float | None = None) -> np.ndarray:
    """A viewable 8-bit colour image of a depth map (near = warm, far = cool, none = black)."""
    valid = np.isfinite(depth)
    if max_depth is None:
        max_depth = float(np.percentile(depth[valid], 98)) if valid.any() else 1.0
    scaled = np.zeros(depth.shape, np.uint8)
    scaled[valid] = np.clip(255 - depth[valid] * (255 / max(max_depth, 1e-6)), 1, 255)
    colour = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)
    colour[~valid] = 0
    return colour


def view_stem(stem: str, view: View) -> str:
    """File stem of a view: ``<stem>_yaw<YYY>_pitch<PP>`` (negative pitch as ``m``)."""

    def fmt(value: float, digits: int) -> str:
        sign = "m" if value < 0 else ""
        value = abs(value)
        if float(value).is_integer():
            return f"{sign}{int(value):0{digits}d}"
        return f"{sign}{value:0{digits + 2}.1f}"

    return f"{stem}_yaw{fmt(view.yaw % 360.0, 3)}_pitch{fmt(view.pitch, 2)}"


def write_cutouts(
    panorama_path: str | Path,
    heading: float,
    out: str | Path,
    depth_payload: str | Path | None = None,
    yaws: Sequence[float] | None = None,
    pitches: Sequence[float] | None = None,
    fov: float = DEFAULT_FOV,
    size: tuple[int, int] = DEFAULT_SIZE,
) -> list[Path]:
    """Cut views of a panorama file into JPEGs (and depth ``.npy`` + ``.png``); return the paths.

    With one yaw and one pitch, ``out`` may name the output file; otherwise it
    is a folder, and files are named by :func:`view_stem`.
    """
    panorama_path = Path(panorama_path)
    panorama = read_panorama(panorama_path)
    model = None
    if depth_payload is not None:
        try:
            payload = Path(depth_payload).read_bytes()
        except OSError as exc:
            raise CutoutError(
                f"{depth_payload}: cannot read depth payload ({exc.strerror})"
            ) from None
        model = decode_depth_payload(payload)
    views = default_views(
        yaws if yaws else DEFAULT_YAW_COUNT, pitches or DEFAULT_PITCHES, fov, size
    )
    out = Path(out)
    single_file = len(views) == 1 and out.suffix.lower() in (".jpg", ".jpeg", ".png")
    plan = CutoutPlan(panorama.shape[1], panorama.shape[0])
    written = []
    for view in views:
        if single_file:
            image_path = out
        else:
            image_path = out / f"{view_stem(panorama_path.stem, view)}.jpg"
        written.append(write_image(image_path, plan.cut_image(panorama, heading, view)))
        if model is not None:
            depth = plan.cut_depth(model, heading, view)
            base = image_path.with_suffix("")
            written.append(write_npy(f"{base}_depth.npy", depth))
            written.append(write_image(f"{base}_depth.png", depth_to_png(depth)))
    return written
