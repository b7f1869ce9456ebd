"""Local features: OpenCV SIFT with rootSIFT descriptors (thesis section 5.1.2).

rootSIFT (Arandjelovic and Zisserman 2012): L1-normalise each SIFT descriptor
and take the element-wise square root, so that the dot product of two
descriptors is the Hellinger kernel of the originals. Dense SIFT (descriptors
on a grid at fixed scales) serves small or low-texture images, such as the
64x32 Nordland frames, where the detector finds almost nothing.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class SiftConfig:
    root: bool = True  # rootSIFT descriptors
    max_side: int = 1024  # images are downscaled so that their longer side is at most this
    max_keypoints: int = 3000  # the strongest ones are kept (0: all)
    dense: bool = False  # descriptors on a grid instead of detected keypoints
    dense_step: int = 4  # grid step in pixels (of the resized image)
    dense_scales: tuple[float, ...] = (4.0, 8.0)  # keypoint sizes on the grid
    upscale_small: int = 0  # upscale images whose longer side is below this (0: never)

    @classmethod
    def from_json(cls, d: dict) -> SiftConfig:
        if "dense_scales" in d:
            d = {**d, "dense_scales": tuple(d["dense_scales"])}
        return cls(**d)

    def to_json(self) -> dict:
        d = asdict(self)
        d["dense_scales"] = list(self.dense_scales)
        return d


def root_sift(descriptors: np.ndarray) -> np.ndarray:
    """L1-normalise then square-root (float32)."""
    d = descriptors.astype(np.float32)
    d /= np.maximum(np.abs(d).sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(d)


def _resize(gray: np.ndarray, config: SiftConfig) -> tuple[np.ndarray, float]:
    h, w = gray.shape
    side = max(h, w)
    scale = 1.0
    if config.max_side and side > config.max_side:
        scale = config.max_side / side
    elif config.upscale_small and side < config.upscale_small:
        scale = config.upscale_small / side
    if scale != 1.0:
        interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC
        gray = cv2.resize(gray, (max(1, round(w * scale)), max(1, round(h * scale))),
                          interpolation=interp)
    return gray, scale


def keypoint_order(points: np.ndarray) -> np.ndarray:
    """Order of (x, y, size, angle, response) rows: strongest first, then x, y, size, angle;
    the same for any permutation of the rows that differ."""
    p = np.asarray(points)
    return np.lexsort((p[:, 3], p[:, 2], p[:, 1], p[:, 0], -p[:, 4]))


def extract(image: np.ndarray, config: SiftConfig | None = None,
            sift: cv2.SIFT | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints (N, 4: x, y, scale, orientation in the original image) and descriptors.

    Descriptors are float32 rootSIFT (or raw SIFT with ``root=False``).
    Keypoints are sorted by response (strongest first), then by position, size and
    orientation (one point can have several orientations of equal response), so the
    result does not depend on the detector's internal, thread-dependent order.
    """
    config = config or SiftConfig()
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    gray, scale = _resize(gray, config)
    sift = sift or cv2.SIFT_create()
    if config.dense:
        h, w = gray.shape
        m = int(max(config.dense_scales) // 2)
        kps = [cv2.KeyPoint(float(x), float(y), float(s))
               for s in config.dense_scales
               for y in range(m, max(m + 1, h - m), config.dense_step)
               for x in range(m, max(m + 1, w - m), config.dense_step)]
        kps, desc = sift.compute(gray, kps)
    else:
        kps, desc = sift.detectAndCompute(gray, None)
    if desc is None or not kps:
        return np.zeros((0, 4), np.float32), np.zeros((0, 128), np.float32)
    pts = np.array([(k.pt[0], k.pt[1], k.size, k.angle, k.response) for k in kps], np.float32)
    order = keypoint_order(pts)
    if config.max_keypoints and not config.dense:
        order = order[: config.max_keypoints]
    pts, desc = pts[order], desc[order]
    keypoints = pts[:, :4].copy()
    keypoints[:, :3] /= scale
    desc = root_sift(desc) if config.root else desc.astype(np.float32)
    return keypoints, desc
