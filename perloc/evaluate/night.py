"""What decides matching at night, measured on a day/night pair of the same place: the
image statistics of each photo and the matching statistics of the pair (issue 36, item 5;
docs/night.md). Measuring only: the pairs come from the caller (Gardens Point's frames, or
the simulator's photos in ``experiments/night_statistics.py`` and its test).

Per image: the luminance (Rec. 601 Y, 0-255: mean, 10th, 50th, 90th percentile), the colour
saturation (HSV S of pixels with V > 25, 0-1), the noise (Immerkaer's estimate of a Gaussian
noise's sigma from the Laplacian) against the signal (Y's standard deviation), and DoG
keypoints (OpenCV SIFT). Per pair: the share of rootSIFT matches (ratio 0.85, mutual) that
one fundamental matrix (USAC MAGSAC++, 3 px) keeps, and the same of the dense grid matches
(perloc's dense verification); how far the sparse inliers move (median, as a share of the
night photo's width: the viewpoint change between the two walks); the DoG repeatability (the
share of the day photo's keypoints that, moved by the homography of the sparse inliers, land
within 3 px of a night keypoint; pairs with fewer than 15 inliers left out).
"""

from __future__ import annotations

import cv2
import faiss
import numpy as np

from perloc.features.dense import dense_sift
from perloc.features.matching import MatchConfig, match_descriptors
from perloc.features.sift import SiftConfig, extract
from perloc.localize.config import LocalizeConfig
from perloc.localize.pose import verify_2d

IMMERKAER = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], float)


def image_statistics(bgr: np.ndarray, sift: cv2.SIFT) -> dict:
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    y = gray.astype(np.float64)
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    lit = hsv[..., 2] > 25
    laplacian = cv2.filter2D(y, -1, IMMERKAER)
    h, w = y.shape
    noise = np.sqrt(np.pi / 2) / (6 * (w - 2) * (h - 2)) * np.abs(laplacian[1:-1, 1:-1]).sum()
    return {"luminance_mean": y.mean(), "luminance_p10": np.percentile(y, 10),
            "luminance_p50": np.percentile(y, 50), "luminance_p90": np.percentile(y, 90),
            "saturation": float(hsv[..., 1][lit].mean() / 255.0) if lit.any() else 0.0,
            "noise_sigma": noise, "signal_std": y.std(),
            "snr": y.std() / noise if noise > 0 else np.inf,
            "dog_keypoints": len(sift.detect(gray, None))}


def _inliers(night_xy: np.ndarray, day_xy: np.ndarray) -> np.ndarray | None:
    return verify_2d(night_xy, day_xy, 3.0, 8) if len(night_xy) > 8 else None


def pair_statistics(day: np.ndarray, night: np.ndarray, sift: cv2.SIFT) -> dict:
    out = {}
    kd, dd = extract(day, SiftConfig())
    kn, dn = extract(night, SiftConfig())
    pairs = match_descriptors(dn, dd, MatchConfig())
    inliers = _inliers(kn[pairs[:, 0], :2], kd[pairs[:, 1], :2])
    out["sparse_matches"] = len(pairs)
    out["sparse_inlier_share"] = float(inliers.mean()) if inliers is not None else 0.0
    dense = LocalizeConfig().dense  # the dense verification's grid
    xd, ed = dense_sift(day, dense)
    xn, en = dense_sift(night, dense)
    grid = match_descriptors(en, ed, MatchConfig())
    grid_inliers = _inliers(xn[grid[:, 0], :2], xd[grid[:, 1], :2])
    out["dense_matches"] = len(grid)
    out["dense_inlier_share"] = float(grid_inliers.mean()) if grid_inliers is not None else 0.0
    out["displacement"] = None
    out["repeatability"] = None
    if inliers is None or inliers.sum() < 10:
        return out
    night_xy = kn[pairs[inliers, 0], :2] / night.shape[1]
    day_xy = kd[pairs[inliers, 1], :2] / day.shape[1]
    out["displacement"] = float(np.median(np.linalg.norm(night_xy - day_xy, axis=1)))
    if inliers.sum() < 15:
        return out
    src = kd[pairs[inliers, 1], :2].astype(np.float32)
    dst = kn[pairs[inliers, 0], :2].astype(np.float32)
    homography, _ = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, 3.0)
    if homography is None:
        return out
    g_day = cv2.cvtColor(day, cv2.COLOR_BGR2GRAY)
    g_night = cv2.cvtColor(night, cv2.COLOR_BGR2GRAY)
    p_day = np.array([k.pt for k in sift.detect(g_day, None)], np.float32)
    p_night = np.array([k.pt for k in sift.detect(g_night, None)], np.float32)
    if not len(p_day) or not len(p_night):
        return out
    moved = cv2.perspectiveTransform(p_day[None], homography)[0]
    h, w = g_night.shape
    inside = (moved[:, 0] >= 0) & (moved[:, 0] < w) & (moved[:, 1] >= 0) & (moved[:, 1] < h)
    if inside.sum():
        d, _ = faiss.knn(np.ascontiguousarray(moved[inside]), p_night, 1)
        out["repeatability"] = float((np.sqrt(d[:, 0]) <= 3.0).mean())
    return out


def quartiles(rows: list[dict]) -> dict[str, list[float]]:
    """Per statistic, its 25th, 50th and 75th percentile over ``rows`` (None left out)."""
    out = {}
    for key in rows[0]:
        values = np.array([r[key] for r in rows if r.get(key) is not None], float)
        if len(values):
            out[key] = [float(np.percentile(values, q)) for q in (25, 50, 75)]
    return out


# What the synthetic night must meet against the real one (docs/night.md), fixed on
# 2026-12-23 before any method was measured on a calibrated night: the night's median
# statistic, or its ratio to its own day's median, within these bounds.
TOLERANCES = {
    "saturation": ("night", 0.0, 0.05),  # the real night: 0 (grey)
    "noise_sigma": ("night/day", 2.0, 3.3),
    "snr": ("night/day", 0.35, 0.55),
    "sparse_inlier_share": ("pair", 0.20, 0.36),
    "dense_inlier_share": ("pair", 0.68, 0.84),
    "repeatability": ("pair", 0.24, 0.34),
}


def against_tolerances(day: dict, night: dict, pair: dict) -> dict[str, tuple[float, bool]]:
    """Each tolerance's measured value (from :func:`quartiles` of the three kinds of rows)
    and whether it is met."""
    out = {}
    for key, (kind, low, high) in TOLERANCES.items():
        if kind == "night":
            value = night[key][1]
        elif kind == "night/day":
            value = night[key][1] / day[key][1]
        else:
            value = pair[key][1]
        out[key] = (value, low <= value <= high)
    return out
