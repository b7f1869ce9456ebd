"""Dense SIFT on a regular grid: a numpy + OpenCV port of VLFeat's ``vl_dsift`` as
``vl_phow`` calls it, the local descriptor of DenseVLAD (Torii et al., *24/7 place
recognition by view synthesis*, TPAMI 2018, section 6.1).

For each spatial bin size ``b`` (4, 6, 8 and 10 pixels by default):

1. the grayscale image, in [0, 1] and resized so that its longer side is at most
   ``max_side``, is smoothed by a Gaussian of sigma ``b / magnif`` (``vl_imsmooth``:
   kernel radius ceil(4 sigma), borders replicated);
2. gradients by central differences (one-sided on the border rows and columns); each
   pixel's magnitude goes to the two nearest of 8 orientation channels, linearly
   (``vl_dsift``'s binning);
3. each channel is filtered with the triangular kernel ``1 - |t| / b`` (|t| < b) in x
   and y (``cv2.sepFilter2D``, borders replicated): its value at a bin's centre is the
   bilinear spatial binning of ``vl_dsift``'s fast (flat window) mode;
4. at every grid centre, the 4 x 4 bins (centres ``b`` apart) are gathered and weighted
   by the mean of a Gaussian window of sigma ``window_size * b`` over each bin
   (``vl_dsift``'s ``windowsize``, 1.5 in ``vl_phow``);
5. descriptors of low contrast are dropped: their mass (sum of the unnormalised
   descriptor over the frame's area ``(3 b + 1)^2``, what ``vl_dsift`` reports as the
   "norm") below ``contrast_threshold`` (``vl_phow``'s 0.005; ``vl_phow`` sets them to
   zero, which for VLAD would add a spurious residual, so they are dropped here);
6. SIFT normalisation (L2, clamp at 0.2, L2) and, with ``root``, rootSIFT (L1, square
   root).

The grid is the same for all sizes (``vl_phow`` offsets each size's bounds so that the
frames share their centres): centres at ``1.5 b_max + k step`` in x and y, as long as the
largest frame fits in the image. ``vl_phow``'s smaller sizes also cover a few more
centres at the right and bottom edges, which this grid leaves out, so that every centre
has one descriptor per size.

The layout is OpenCV's (rows of bins from the top, then columns, then 8 orientations
counter-clockwise from the x axis with y up): an upright ``cv2.SIFT.compute`` descriptor
at the same point is comparable entry by entry (see ``benchmarks/bench_dense.py``).
Everything is deterministic: the same image gives the same bytes.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass

import cv2
import numpy as np

ORIENTATIONS = 8
SPATIAL = 4  # 4 x 4 spatial bins
DIMENSION = SPATIAL * SPATIAL * ORIENTATIONS


@dataclass(frozen=True)
class DenseConfig:
    """The dense grid's settings: ``vl_phow``'s defaults and the paper's 640 pixels."""

    sizes: tuple[int, ...] = (4, 6, 8, 10)  # spatial bin sizes, pixels of the resized image
    step: int = 2  # grid step (pixels of the resized image)
    max_side: int = 640  # images are downscaled so that their longer side is at most this
    magnif: float = 6.0  # Gaussian pre-smoothing sigma = bin size / magnif
    window_size: float = 1.5  # the Gaussian window's sigma, in bins
    contrast_threshold: float = 0.005  # descriptors of a smaller mass are dropped (0: none)
    root: bool = True  # rootSIFT (else SIFT-normalised descriptors)

    def __post_init__(self) -> None:
        if not self.sizes or min(self.sizes) < 1 or self.step < 1:
            raise ValueError(f"dense SIFT: bin sizes {self.sizes} and step {self.step} must be "
                             "positive")
        if len({s % 2 for s in self.sizes}) > 1:
            # vl_phow's alignment of the centres: all even or all odd
            raise ValueError(f"dense SIFT: bin sizes {self.sizes} must be all even or all odd "
                             "to share their centres")

    @classmethod
    def from_json(cls, d: dict) -> DenseConfig:
        d = dict(d)
        if "sizes" in d:
            d["sizes"] = tuple(int(s) for s in d["sizes"])
        return cls(**d)

    def to_json(self) -> dict:
        d = asdict(self)
        d["sizes"] = list(self.sizes)
        return d


def to_gray(image: np.ndarray, max_side: int) -> tuple[np.ndarray, float]:
    """(float32 gray image in [0, 1], at most ``max_side`` on its longer side; the scale
    applied)."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    h, w = gray.shape
    scale = 1.0
    if max_side and max(h, w) > max_side:
        scale = max_side / max(h, w)
        gray = cv2.resize(gray, (max(1, round(w * scale)), max(1, round(h * scale))),
                          interpolation=cv2.INTER_AREA)
    if gray.dtype == np.uint8:
        return gray.astype(np.float32) * np.float32(1 / 255), scale
    if gray.dtype == np.uint16:
        return gray.astype(np.float32) * np.float32(1 / 65535), scale
    return gray.astype(np.float32), scale


def smooth(gray: np.ndarray, sigma: float) -> np.ndarray:
    """``vl_imsmooth``: a normalised Gaussian of radius ceil(4 sigma), borders replicated."""
    if sigma < 0.01:
        return gray
    radius = math.ceil(4 * sigma)
    t = np.arange(-radius, radius + 1, dtype=np.float64)
    kernel = np.exp(-0.5 * (t / sigma) ** 2)
    kernel = (kernel / kernel.sum()).astype(np.float32)
    return cv2.sepFilter2D(gray, cv2.CV_32F, kernel, kernel, borderType=cv2.BORDER_REPLICATE)


def orientation_channels(gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 8) float32: each pixel's gradient magnitude split linearly between its two
    nearest orientation bins (angles counter-clockwise with y up, as OpenCV's SIFT); and
    the magnitude (H, W), the channels' sum."""
    h, w = gray.shape
    gx = np.empty_like(gray)
    gy = np.empty_like(gray)
    if w > 1:
        gx[:, 1:-1] = 0.5 * (gray[:, 2:] - gray[:, :-2])
        gx[:, 0] = gray[:, 1] - gray[:, 0]
        gx[:, -1] = gray[:, -1] - gray[:, -2]
    else:
        gx[:] = 0
    if h > 1:
        # up-pointing y, so that the angles turn as OpenCV's do
        gy[1:-1] = 0.5 * (gray[:-2] - gray[2:])
        gy[0] = gray[0] - gray[1]
        gy[-1] = gray[-2] - gray[-1]
    else:
        gy[:] = 0
    magnitude, angle = cv2.cartToPolar(gx, gy)
    t = angle.ravel()
    t *= np.float32(ORIENTATIONS / (2 * np.pi))
    lower = np.floor(t)
    frac = t - lower
    m = magnitude.ravel()
    upper_share = frac * m
    lower_share = frac
    lower_share -= 1
    lower_share *= -m  # (1 - frac) m, to the bit: frac's buffer reused
    index = lower.astype(np.intp)
    index &= ORIENTATIONS - 1  # % 8 of a non-negative bin (the angle is in [0, 2 pi])
    index += np.arange(0, h * w * ORIENTATIONS, ORIENTATIONS)
    channels = np.zeros(h * w * ORIENTATIONS, np.float32)
    channels[index] = lower_share
    index += 1  # the next bin, wrapping from 7 to 0 within the pixel's 8
    index[(index & (ORIENTATIONS - 1)) == 0] -= ORIENTATIONS
    channels[index] = upper_share
    return channels.reshape(h, w, ORIENTATIONS), magnitude


def window_means(size: int, window_size: float) -> np.ndarray:
    """``vl_dsift``'s flat-window weights: the mean of the Gaussian window over each of the
    4 bins (one value per bin row or column)."""
    sigma = size * window_size
    x = np.arange(-size + 1, size, dtype=np.float64)
    out = []
    for i in range(SPATIAL):
        delta = size * (i - 0.5 * (SPATIAL - 1))
        out.append(np.exp(-0.5 * ((x - delta) / sigma) ** 2).mean())
    return np.array(out)


def grid(shape: tuple[int, int], config: DenseConfig) -> tuple[int, int]:
    """(rows, columns) of the grid of centres in an image of ``shape`` (resized)."""
    h, w = shape
    frame = 3 * max(config.sizes)  # the largest frame spans 3 b_max + 1 pixels
    ny = (h - 1 - frame) // config.step + 1 if h > frame else 0
    nx = (w - 1 - frame) // config.step + 1 if w > frame else 0
    return ny, nx


def _normalise(desc: np.ndarray, root: bool) -> None:
    """SIFT normalisation in place (``vl_dsift``: L2, clamp at 0.2, L2), then with ``root``
    rootSIFT (L1, square root). rootSIFT's L1 of the clamped vector is that of its L2
    normalisation up to a scale, so that second L2 is skipped when rootSIFT follows."""
    eps = np.float32(np.finfo(np.float32).eps)
    norm = np.sqrt(np.einsum("ij,ij->i", desc, desc))
    norm += eps
    desc /= norm[:, None]
    np.minimum(desc, np.float32(0.2), out=desc)
    if root:
        total = desc @ np.ones(DIMENSION, np.float32)
        total += eps
        desc /= total[:, None]
        np.sqrt(desc, out=desc)
    else:
        norm = np.sqrt(np.einsum("ij,ij->i", desc, desc))
        norm += eps
        desc /= norm[:, None]


def _bins(image: np.ndarray, origin: int, size: int, step: int, ny: int, nx: int
          ) -> np.ndarray:
    """A view (ny, nx, 4, 4, ...) of ``image`` at each grid centre's 4 x 4 bin centres: the
    frames' corners at ``origin + k step``, bins ``size`` apart."""
    s = image.strides
    view = image[origin:, origin:]
    return np.lib.stride_tricks.as_strided(
        view, (ny, nx, SPATIAL, SPATIAL) + image.shape[2:],
        (step * s[0], step * s[1], size * s[0], size * s[1]) + s[2:], writeable=False)


# grid rows whose descriptors are gathered, weighted and normalised together: a block
# (0.6 MB at 640 x 480, step 2) stays in the cache through the passes that the whole
# size's 35 MB made through main memory (1.1x faster dense SIFT in paired runs on ten of
# the 2x2 build's views, one core; 2 to 16 rows measured alike)
_BLOCK_ROWS = 4


def _descriptors(bins: np.ndarray, keep: np.ndarray, weights: np.ndarray, root: bool
                 ) -> np.ndarray:
    """(n, 128) float32: the kept grid centres' 4 x 4 bins (``bins``: ny, nx, 4, 4, 8),
    times the window's ``weights``, normalised (:func:`_normalise`), in row order."""
    counts = keep.sum(axis=1)
    out = np.empty((int(counts.sum()), DIMENSION), np.float32)
    start = 0
    for row in range(0, len(keep), _BLOCK_ROWS):
        rows = slice(row, row + _BLOCK_ROWS)
        block = bins[rows][keep[rows]]  # (m, 4, 4, 8), a copy
        block *= weights[None, :, :, None]
        block = block.reshape(len(block), DIMENSION)
        _normalise(block, root)
        out[start:start + len(block)] = block
        start += len(block)
    return out


def dense_sift_scales(image: np.ndarray, config: DenseConfig | None = None
                      ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(keypoints, descriptors) of each bin size in turn; see :func:`dense_sift`. The
    descriptors of one size (about 35 MB at 640 x 480, step 2) are all that is held."""
    config = config or DenseConfig()
    gray, scale = to_gray(image, config.max_side)
    ny, nx = grid(gray.shape, config)
    step, largest = config.step, max(config.sizes)
    for size in config.sizes:
        if ny == 0 or nx == 0:
            yield np.zeros((0, 3), np.float32), np.zeros((0, DIMENSION), np.float32)
            continue
        channels, magnitude = orientation_channels(smooth(gray, size / config.magnif))
        tent = (1 - np.abs(np.arange(-size + 1, size, dtype=np.float32)) / size)
        binned = cv2.sepFilter2D(channels, cv2.CV_32F, tent, tent,
                                 borderType=cv2.BORDER_REPLICATE)
        w = window_means(size, config.window_size)
        weights = np.outer(w, w).astype(np.float32)
        origin = math.floor(1.5 * (largest - size))  # the frames' top-left corners
        keep = np.ones((ny, nx), bool)
        if config.contrast_threshold > 0:
            # the mass of every descriptor, from the channels' sum at the bin centres
            total = _bins(cv2.sepFilter2D(magnitude, cv2.CV_32F, tent, tent,
                                          borderType=cv2.BORDER_REPLICATE),
                          origin, size, step, ny, nx)
            mass = np.einsum("yxij,ij->yx", total, weights.astype(np.float64))
            keep = mass / (3 * size + 1) ** 2 >= config.contrast_threshold
        desc = _descriptors(_bins(binned, origin, size, step, ny, nx), keep, weights,
                            config.root)
        ys, xs = np.nonzero(keep)
        centre = origin + 1.5 * size
        keypoints = np.stack([centre + xs * step, centre + ys * step,
                              np.full(len(xs), size, np.float64)], axis=1) / scale
        yield keypoints.astype(np.float32), desc


def dense_sift(image: np.ndarray, config: DenseConfig | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints (N, 3: x, y and bin size, in pixels of the original image) and float32
    descriptors (N, 128) of a BGR or gray image, size after size (the grid's centres in
    row order within each)."""
    parts = list(dense_sift_scales(image, config))
    return (np.concatenate([k for k, _ in parts]), np.concatenate([d for _, d in parts]))


def subsample_grid(keypoints: np.ndarray, descriptors: np.ndarray, every: int = 2
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Every ``every``-th point of a :func:`dense_sift` grid along each axis, size by size
    (``every`` = 2: a quarter of the points, a grid of twice the step). Keypoints of two
    columns (pixels only) are one grid: the sizes share their centres."""
    keep = np.zeros(len(keypoints), bool)
    sizes = keypoints[:, 2] if keypoints.shape[1] > 2 else np.zeros(len(keypoints))
    for size in np.unique(sizes):
        part = np.flatnonzero(sizes == size)
        ok = np.ones(len(part), bool)
        for axis in (0, 1):
            v = keypoints[part, axis].astype(np.float64)
            centres = np.unique(v)
            if len(centres) < 2:
                continue
            index = np.rint((v - centres[0]) / np.diff(centres).min()).astype(np.int64)
            ok &= index % every == 0
        keep[part[ok]] = True
    return keypoints[keep], descriptors[keep]
