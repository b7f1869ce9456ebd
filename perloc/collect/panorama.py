"""Equirectangular panoramas: tile grids, stitching, validation.

Street View serves a panorama as square JPEG tiles per zoom level. The size of
the image at each zoom comes from the panorama's metadata (several camera
generations exist, with different sizes), so the grid and the crop are always
derived from the sizes given, never from a table.
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from perloc.errors import PerlocError

TILE_SIZE = 512
# A pixel is "black" when no channel exceeds this value (JPEG noise on black
# tiles stays well below it).
BLACK_LEVEL = 16
# A stitched panorama with more black pixels than this is not a panorama.
MAX_BLACK_FRACTION = 0.5


class PanoramaError(PerlocError):
    """A panorama image or tile that cannot be used."""


@dataclass(frozen=True)
class TileGrid:
    """How an image of ``width`` x ``height`` is split into square tiles."""

    width: int
    height: int
    tile_size: int = TILE_SIZE

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0 or self.tile_size <= 0:
            raise PanoramaError(
                f"tile grid: sizes must be positive, got {self.width}x{self.height} "
                f"with tile size {self.tile_size}"
            )

    @property
    def cols(self) -> int:
        return math.ceil(self.width / self.tile_size)

    @property
    def rows(self) -> int:
        return math.ceil(self.height / self.tile_size)

    def tiles(self) -> list[tuple[int, int]]:
        """All (x, y) tile indices, row by row."""
        return [(x, y) for y in range(self.rows) for x in range(self.cols)]


def zoom_sizes_13312(max_zoom: int = 5) -> dict[int, tuple[int, int]]:
    """Per-zoom sizes of the 13312x6656 camera generation (for building metadata)."""
    return {z: (13312 >> (5 - z), 6656 >> (5 - z)) for z in range(max_zoom + 1)}


def zoom_sizes_16384(max_zoom: int = 5) -> dict[int, tuple[int, int]]:
    """Per-zoom sizes of the 16384x8192 camera generation (for building metadata)."""
    return {z: (512 << z, 256 << z) for z in range(max_zoom + 1)}


def decode_tile(data: bytes, tile_size: int = TILE_SIZE, name: str = "tile") -> np.ndarray:
    """Decode one tile's bytes into a BGR image, checking that it is a whole tile.

    The size in the image's header is checked before decoding: a garbled header can
    claim a gigapixel image, which would take seconds and gigabytes to decode."""
    _check_header(data, tile_size, name)
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    except cv2.error:  # OpenCV refuses some images by assertion instead of returning None
        image = None
    if image is None:
        raise PanoramaError(f"{name}: not a decodable image ({len(data)} bytes)")
    if image.shape[0] != tile_size or image.shape[1] != tile_size:
        raise PanoramaError(
            f"{name}: expected a {tile_size}x{tile_size} tile, got "
            f"{image.shape[1]}x{image.shape[0]}"
        )
    return image


def _check_header(data: bytes, tile_size: int, name: str) -> None:
    """Refuse a tile whose header gives another size, without decoding it. A header that
    Pillow cannot read is left to OpenCV to judge."""


    expected = f"{name}: expected a {tile_size}x{tile_size} tile"
    try:
        with Image.open(io.BytesIO(data)) as img:
            size = img.size
    except Image.DecompressionBombError:
        raise PanoramaError(f"{expected}, the image header claims over "
                            f"{Image.MAX_IMAGE_PIXELS} pixels") from None
    except Exception:  # Pillow raises many types on garbage
        return
    if size != (tile_size, tile_size):
        raise PanoramaError(f"{expected}, the image header says {size[0]}x{size[1]}")


def black_fraction(image: np.ndarray, level: int = BLACK_LEVEL) -> float:
    """Fraction of pixels whose every channel is at most ``level``."""
    # Subsample: the answer only needs to be accurate to about a percent.
    step = max(1, min(image.shape[:2]) // 256)
    sample = image[::step, ::step]
    if sample.ndim == 3:
        sample = sample.max(axis=2)
    return float(np.count_nonzero(sample <= level)) / sample.size


def check_not_black(image: np.ndarray, name: str = "panorama") -> None:
    """Raise :class:`PanoramaError` when most of the image is black.

    Street View answers requests for tiles it does not have (a withdrawn
    panorama, a zoom level beyond the camera's) with valid all-black JPEGs, so a
    stitch can succeed and still hold no imagery.
    """
    fraction = black_fraction(image)
    if fraction > MAX_BLACK_FRACTION:
        raise PanoramaError(
            f"{name}: {fraction:.0%} of the image is black; the server sent no imagery"
        )


TileSource = Mapping[tuple[int, int], np.ndarray] | Callable[[int, int], np.ndarray]


def stitch_tiles(tiles: TileSource, grid: TileGrid, *, check_black: bool = True) -> np.ndarray:
    """Stitch tiles into the equirectangular image of ``grid.width`` x ``grid.height``.

    ``tiles`` maps ``(x, y)`` to a decoded tile (or is a callable returning one).
    Edge tiles are padded to the full tile size by the server (with black or with
    wrapped-around content); the mosaic is cropped to the image size.
    """
    get = tiles if callable(tiles) else (lambda x, y: tiles[(x, y)])
    ts = grid.tile_size
    mosaic: np.ndarray | None = None
    for x, y in grid.tiles():
        try:
            tile = get(x, y)
        except KeyError:
            raise PanoramaError(f"stitch: tile x={x} y={y} is missing") from None
        if tile.shape[0] != ts or tile.shape[1] != ts:
            raise PanoramaError(
                f"stitch: tile x={x} y={y} is {tile.shape[1]}x{tile.shape[0]}, "
                f"expected {ts}x{ts}"
            )
        if mosaic is None:
            channels = tile.shape[2:] if tile.ndim == 3 else ()
            mosaic = np.zeros((grid.height, grid.width, *channels), dtype=tile.dtype)
        y0, x0 = y * ts, x * ts
        h = min(ts, grid.height - y0)
        w = min(ts, grid.width - x0)
        mosaic[y0 : y0 + h, x0 : x0 + w] = tile[:h, :w]
    assert mosaic is not None  # a grid has at least one tile
    if check_black:
        check_not_black(mosaic, "stitched panorama")
    return mosaic


def read_tile_folder(folder: Path, grid: TileGrid, pattern: str = "x{x}_y{y}.jpg") -> np.ndarray:
    """Stitch a folder of tile files named by ``pattern``."""

    def load(x: int, y: int) -> np.ndarray:
        path = Path(folder) / pattern.format(x=x, y=y)
        try:
            data = path.read_bytes()
        except OSError:
            raise PanoramaError(f"{path}: tile file is missing or unreadable") from None
        return decode_tile(data, grid.tile_size, str(path))

    return stitch_tiles(load, grid)


def read_panorama(path: str | Path) -> np.ndarray:
    """Read an equirectangular panorama (BGR) and check its 2:1 aspect."""
    path = Path(path)
    image = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.is_file() else None
    if image is None:
        raise PanoramaError(f"{path}: not a readable image")
    check_equirectangular(image.shape[1], image.shape[0], str(path))
    return image


def check_equirectangular(width: int, height: int, name: str = "panorama") -> None:
    """Equirectangular images cover 360 x 180 degrees: width is twice the height."""
    if abs(width - 2 * height) > 2:
        raise PanoramaError(
            f"{name}: {width}x{height} is not equirectangular (width must be twice the height)"
        )


# --- Spherical geometry -----------------------------------------------------
#
# The panorama frame: x to the right of the camera's heading, y forward along
# the heading (the centre column of the image), z up. The depth planes that
# Street View serves are expressed in this frame (checked on a recorded real
# payload: every labelled pixel then has a positive ray/plane distance).
# Longitude lam grows clockwise seen from above (to the right), 0 at the
# centre column; latitude phi is positive upwards.


def equirect_angles(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Longitude (per column) and latitude (per row) of pixel centres, radians."""
    lam = (np.arange(width, dtype=np.float64) + 0.5) * (2 * np.pi / width) - np.pi
    phi = np.pi / 2 - (np.arange(height, dtype=np.float64) + 0.5) * (np.pi / height)
    return lam, phi


def angles_to_rays(lam: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Unit rays (..., 3) in the panorama frame for longitudes and latitudes."""
    lam, phi = np.broadcast_arrays(lam, phi)
    cos_phi = np.cos(phi)
    return np.stack([cos_phi * np.sin(lam), cos_phi * np.cos(lam), np.sin(phi)], axis=-1)


def equirect_rays(width: int, height: int) -> np.ndarray:
    """Unit ray (height, width, 3) of every pixel centre of an equirectangular image."""
    lam, phi = equirect_angles(width, height)
    return angles_to_rays(lam[None, :], phi[:, None])


def rays_to_equirect(rays: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous pixel coordinates (x, y) in an equirectangular image for unit rays.

    Pixel centres are at integer coordinates (OpenCV's convention); x is in
    [-0.5, width - 0.5) and wraps around, y is in [-0.5, height - 0.5].
    """
    x, y, z = rays[..., 0], rays[..., 1], rays[..., 2]
    lam = np.arctan2(x, y)
    phi = np.arcsin(np.clip(z, -1.0, 1.0))
    px = (lam + np.pi) * (width / (2 * np.pi)) - 0.5
    py = (np.pi / 2 - phi) * (height / np.pi) - 0.5
    return px, py
