"""The pose solver and the keypoints' 3D points from depth models (synthetic and real)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from perloc.collect.cutouts import CutoutPlan, View
from perloc.collect.depth import decode_depth_payload
from perloc.localize.geometry import ViewPlacement, keypoint_points, panorama_to_world
from perloc.localize.pose import PoseConfig, estimate_pose, focal_from_fov, project, verify_2d
from perloc.sim.city import City, CityConfig


def _camera(heading: float, pitch: float, centre: np.ndarray):
    """COLMAP camera-from-world for a camera at ``centre`` looking along heading/pitch."""
    h, p = math.radians(heading), math.radians(pitch)
    forward = np.array([math.sin(h) * math.cos(p), math.cos(h) * math.cos(p), math.sin(p)])
    right = np.array([math.cos(h), -math.sin(h), 0.0])
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    return rotation, -rotation @ centre


def _scene(rng, n, heading, pitch, centre, width, height, focal):
    rotation, translation = _camera(heading, pitch, centre)
    cam = np.c_[rng.uniform(-8, 8, n), rng.uniform(-5, 3, n), rng.uniform(4, 40, n)]
    world = (cam - translation) @ rotation  # R^T (cam - t)
    x = cam[:, 0] / cam[:, 2] * focal + width / 2 - 0.5
    y = cam[:, 1] / cam[:, 2] * focal + height / 2 - 0.5
    return np.c_[x, y], world


@pytest.mark.parametrize("known_focal", [True, False])
def test_exact_correspondences_give_the_pose(known_focal):
    rng = np.random.default_rng(1)
    width, height, fov = 640, 480, 58.0
    centre = np.array([3.0, -7.0, 1.6])
    xy, world = _scene(rng, 200, 123.0, 4.0, centre, width, height,
                       focal_from_fov(width, fov))
    pose = estimate_pose(xy, world, width, height,
                         PoseConfig(fov=fov if known_focal else None, max_error=2.0))
    assert pose is not None and pose.n_inliers == 200
    assert np.abs(pose.centre - centre).max() < 1e-6
    assert abs(pose.heading - 123.0) < 1e-6 and abs(pose.pitch - 4.0) < 1e-6
    assert abs(pose.focal - focal_from_fov(width, fov)) < 1e-4
    assert np.abs(project(pose, world, width, height) - xy).max() < 1e-5


def test_half_outliers_still_give_the_pose():
    rng = np.random.default_rng(2)
    width, height = 640, 480
    centre = np.array([-12.0, 40.0, 1.7])
    xy, world = _scene(rng, 300, 301.0, -2.0, centre, width, height, 520.0)
    xy = xy + rng.normal(0, 0.5, xy.shape)  # half a pixel of detector noise
    bad = rng.permutation(300)[:150]
    xy[bad] = rng.uniform([0, 0], [width, height], (150, 2))
    pose = estimate_pose(xy, world, width, height, PoseConfig(max_error=4.0))
    assert pose is not None
    found = np.flatnonzero(pose.inliers)
    assert len(np.setdiff1d(found, bad)) >= 140 and len(np.intersect1d(found, bad)) <= 10
    assert np.linalg.norm(pose.centre - centre) < 0.1
    assert abs((pose.heading - 301.0 + 180) % 360 - 180) < 0.2


def test_too_few_or_random_matches_give_no_pose():
    rng = np.random.default_rng(3)
    assert estimate_pose(rng.uniform(0, 100, (5, 2)), rng.uniform(0, 9, (5, 3)), 640, 480) \
        is None
    xy = rng.uniform([0, 0], [640, 480], (200, 2))
    world = rng.uniform(-20, 20, (200, 3)) + [0, 30, 0]
    assert estimate_pose(xy, world, 640, 480, PoseConfig(max_error=2.0, min_inliers=20)) is None
    # 2D-2D fallback: random pairs do not verify, a homography's do
    assert verify_2d(xy, rng.uniform(0, 640, (200, 2)), max_error=1.0, min_inliers=40) is None
    shifted = xy * 0.9 + [20, 10]
    assert verify_2d(xy, shifted).sum() >= 190


def _placement(view: View, heading: float) -> ViewPlacement:
    return ViewPlacement("v.jpg", "p", view, heading, 0.0, 0.0, 0.0, "")


def _check_points_match_depth_maps(model, heading: float, views: list[View], width: int) -> int:
    """Keypoint points at every 7th pixel centre agree with the cut-out depth maps."""
    plan = CutoutPlan(width, width // 2)
    checked = 0
    for view in views:
        depth = plan.cut_depth(model, heading, view)
        ys, xs = np.mgrid[0:view.height:7, 0:view.width:7]
        pts = keypoint_points(_placement(view, heading), model, np.c_[xs.ravel(), ys.ravel()])
        along = np.linalg.norm(pts, axis=1)
        expected = depth[ys.ravel(), xs.ravel()].astype(np.float64)
        both = np.isfinite(expected)
        assert (np.isfinite(along) == both).all()
        assert np.abs(along[both] - expected[both]).max() < 0.01
        checked += int(both.sum())
    return checked


def test_keypoint_points_agree_with_the_depth_maps_of_a_synthetic_panorama():
    city = City(CityConfig(seed=3, blocks=(1, 1)))
    pid = sorted(city.nodes)[0]
    node = city.nodes[pid]
    model = city.depth_model(pid)
    views = [View(y, p, 70.0, 320, 240) for y in (0.0, 95.0, 250.0) for p in (-10.0, 8.0)]
    assert _check_points_match_depth_maps(model, node.heading, views, 2048) > 1000


@pytest.mark.shared
def test_keypoint_points_agree_with_the_depth_maps_of_the_real_belgravia_panorama(
        belgravia_depth_payload):
    model = decode_depth_payload(belgravia_depth_payload)
    views = [View(y, p, 90.0, 400, 300) for y in (10.0, 130.0, 200.0, 300.0)
             for p in (-20.0, 5.0)]
    assert _check_points_match_depth_maps(model, 63.9, views, 4096) > 2000


def test_panorama_frame_turns_with_the_heading():
    # forward in a panorama facing east (90 deg) is east; its right is south
    out = panorama_to_world(np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.5]]), 90.0)
    assert np.allclose(out, [[1.0, 0.0, 0.0], [0.0, -1.0, 0.5]])
