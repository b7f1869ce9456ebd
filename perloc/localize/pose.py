"""Camera pose from 2D-3D matches (pycolmap's LO-RANSAC + non-linear refinement) and a
2D-2D fallback (OpenCV's USAC) for views without depth.

Frames: world points are east, north, up (metres); COLMAP's camera frame is x right,
y down, z forward; its pixel centres are at half-integers, OpenCV's (and perloc's
keypoints') at integers, hence the 0.5 shift.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import pycolmap

from perloc.features.matching import fundamental_inliers

# COLMAP logs a warning for every pose whose covariance is degenerate ("Jacobian matrix is
# rank deficient"): the answer then has no covariance and says so by its sigma; errors stay
pycolmap.logging.minloglevel = max(int(pycolmap.logging.minloglevel), 2)


@dataclass(frozen=True)
class PoseConfig:
    max_error: float = 8.0  # RANSAC inlier threshold, pixels (of the query photo)
    min_inliers: int = 12  # fewer inliers: no pose
    fov: float | None = None  # the photo's horizontal field of view; None: estimate it
    guess_fov: float = 60.0  # the starting focal length when it is estimated
    seed: int = 0  # RANSAC's random seed: the same photo gives the same pose


@dataclass(frozen=True)
class Pose:
    """A camera pose in the world frame and the matches that support it."""

    rotation: np.ndarray  # (3, 3) camera-from-world (COLMAP camera frame)
    translation: np.ndarray  # (3,)
    focal: float  # pixels
    inliers: np.ndarray  # (M,) bool over the matches given
    # (3, 3) covariance of the camera centre in the world frame (m^2), from the refinement's
    # covariance of the translation; None when the refinement gave none
    centre_covariance: np.ndarray | None = None

    @property
    def centre(self) -> np.ndarray:
        """The camera centre in the world frame."""
        return -self.rotation.T @ self.translation

    @property
    def axis(self) -> np.ndarray:
        """The optical axis (unit) in the world frame."""
        return self.rotation.T @ np.array([0.0, 0.0, 1.0])

    @property
    def heading(self) -> float:
        """Compass heading of the optical axis, degrees clockwise from north."""
        a = self.axis
        return math.degrees(math.atan2(a[0], a[1])) % 360.0

    @property
    def pitch(self) -> float:
        """Elevation of the optical axis, degrees, positive up."""
        return math.degrees(math.asin(float(np.clip(self.axis[2], -1.0, 1.0))))

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def position_sigma(self) -> float | None:
        """The standard deviation (m) of the centre's ground position along its least
        certain direction; None without a covariance."""
        if self.centre_covariance is None:
            return None
        ground = self.centre_covariance[:2, :2]
        return float(np.sqrt(max(np.linalg.eigvalsh(ground).max(), 0.0)))


def focal_from_fov(width: int, fov: float) -> float:
    return (width / 2) / math.tan(math.radians(fov) / 2)


def estimate_pose(points2d: np.ndarray, points3d: np.ndarray, width: int, height: int,
                  config: PoseConfig = PoseConfig()) -> Pose | None:
    """The absolute pose of a ``width`` x ``height`` photo from matches of its keypoints
    ``points2d`` (OpenCV pixel convention) to world points ``points3d``; None when fewer
    than ``config.min_inliers`` matches agree."""
    points2d = np.asarray(points2d, np.float64).reshape(-1, 2)
    points3d = np.asarray(points3d, np.float64).reshape(-1, 3)
    if len(points2d) < max(4, config.min_inliers):
        return None
    estimate = config.fov is None
    focal = focal_from_fov(width, config.fov if config.fov is not None else config.guess_fov)
    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=int(width), height=int(height),
                             params=[focal, width / 2, height / 2])
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.estimate_focal_length = estimate
    options.ransac.max_error = float(config.max_error)
    options.ransac.random_seed = int(config.seed)
    refine = pycolmap.AbsolutePoseRefinementOptions()
    refine.refine_focal_length = estimate
    result = pycolmap.estimate_and_refine_absolute_pose(points2d + 0.5, points3d, camera,
                                                        options, refine, return_covariance=True)
    if result is None or result["num_inliers"] < config.min_inliers:
        return None
    pose = result["cam_from_world"]
    rotation = np.asarray(pose.rotation.matrix(), np.float64)
    return Pose(rotation, np.asarray(pose.translation, np.float64), float(camera.params[0]),
                np.asarray(result["inlier_mask"], bool),
                _centre_covariance(result.get("covariance"), rotation))


def _centre_covariance(covariance, rotation: np.ndarray) -> np.ndarray | None:
    """The centre's covariance from COLMAP's 6x6 (rotation, translation) covariance of
    camera-from-world. The centre is -R^T t; the world origin is the best view's panorama,
    metres from the camera, so the rotation's share (|t| times its ~1e-4 rad) is left out."""
    if covariance is None:
        return None
    c = np.asarray(covariance, np.float64)
    if c.shape != (6, 6) or not np.isfinite(c).all():
        return None
    return rotation.T @ c[3:, 3:] @ rotation


def project(pose: Pose, points3d: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pixel coordinates (OpenCV convention) of world points seen by ``pose``."""
    cam = np.asarray(points3d, np.float64) @ pose.rotation.T + pose.translation
    with np.errstate(divide="ignore", invalid="ignore"):
        x = cam[:, 0] / cam[:, 2] * pose.focal + width / 2 - 0.5
        y = cam[:, 1] / cam[:, 2] * pose.focal + height / 2 - 0.5
    return np.stack([x, y], axis=1)


def verify_2d(query_xy: np.ndarray, database_xy: np.ndarray,
              max_error: float = 4.0, min_inliers: int = 12) -> np.ndarray | None:
    """Inlier mask of 2D-2D matches under one fundamental matrix (OpenCV USAC MAGSAC++),
    for views without depth; None when too few agree."""
    if len(query_xy) < min_inliers:
        return None
    inliers = fundamental_inliers(query_xy, database_xy, max_error, cv2.USAC_MAGSAC)
    return inliers if inliers is not None and inliers.sum() >= min_inliers else None
