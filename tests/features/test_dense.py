"""Dense SIFT on a grid (perloc.features.dense): deterministic, vl_phow's grid and contrast
rule, OpenCV's layout, close to OpenCV's upright SIFT at the same points."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from perloc.features.dense import DenseConfig, dense_sift, dense_sift_scales, grid, subsample_grid


def texture(h: int = 240, w: int = 320, seed: int = 0) -> np.ndarray:
    """A gray image with structure at several scales (smoothed noise, some edges)."""
    rng = np.random.default_rng(seed)
    image = np.zeros((h, w), np.float32)
    for sigma in (1.5, 4.0, 10.0):
        image += cv2.GaussianBlur(rng.normal(size=(h, w)).astype(np.float32), (0, 0), sigma)
    image = (image - image.min()) / (image.max() - image.min()) * 200 + 20
    image[h // 3:h // 2, w // 4:w // 2] += 30
    return np.clip(image, 0, 255).astype(np.uint8)


def test_the_grid_is_deterministic_shared_by_the_sizes_and_in_original_pixels():
    image = texture()
    config = DenseConfig(step=4, contrast_threshold=0)
    k1, d1 = dense_sift(image, config)
    k2, d2 = dense_sift(image.copy(), config)
    assert np.array_equal(k1, k2) and np.array_equal(d1, d2)
    ny, nx = grid(image.shape, config)
    assert (ny, nx) == ((240 - 1 - 30) // 4 + 1, (320 - 1 - 30) // 4 + 1)
    assert d1.shape == (4 * ny * nx, 128) and d1.dtype == np.float32
    assert k1.shape == (4 * ny * nx, 3)
    per_size = [k for k, _ in dense_sift_scales(image, config)]
    assert [int(k[0, 2]) for k in per_size] == [4, 6, 8, 10]
    for k in per_size[1:]:  # the same centres at every size (vl_phow's aligned bounds)
        assert np.array_equal(k[:, :2], per_size[0][:, :2])
    assert per_size[0][0, :2].tolist() == [15.0, 15.0]  # 1.5 x the largest bin
    # rootSIFT: non-negative, unit L2 norm
    assert d1.min() >= 0 and np.allclose(np.linalg.norm(d1, axis=1), 1, atol=1e-5)
    # an image twice as large, capped at the same longer side: the same grid, in its pixels
    big = cv2.resize(image, (640, 480), interpolation=cv2.INTER_CUBIC)
    kb, db = dense_sift(big, DenseConfig(step=4, contrast_threshold=0, max_side=320))
    assert np.allclose(kb, 2 * k1) and db.shape == d1.shape


def test_orientations_and_bins_follow_opencv_sift():
    h, w = 120, 160
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    config = DenseConfig(step=8, root=False, contrast_threshold=0)
    for image, expected in [(x, 0), (h - y, 2), (w - x, 4), (y, 6)]:  # brighter along 0, 90...
        _, d = dense_sift((image * 1.5).astype(np.uint8), config)
        hist = d.reshape(-1, 16, 8).sum(axis=(0, 1))
        assert int(np.argmax(hist)) == expected
        assert hist[expected] > 0.99 * hist.sum()


def test_low_contrast_descriptors_are_dropped():
    flat = np.full((200, 200), 128, np.uint8)
    k, d = dense_sift(flat, DenseConfig(step=4))
    assert len(k) == 0 and d.shape == (0, 128)
    half = flat.copy()
    half[:, 100:] = texture(200, 100, seed=3)
    k, d = dense_sift(half, DenseConfig(step=4))
    everything, _ = dense_sift(half, DenseConfig(step=4, contrast_threshold=0))
    assert 0 < len(k) < len(everything)
    # a kept descriptor's frame reaches the texture: centre + 2.5 bins past column 100
    assert (k[:, 0] + 2.5 * k[:, 2] > 100).all()
    assert np.isfinite(d).all() and np.allclose(np.linalg.norm(d, axis=1), 1, atol=1e-5)


def test_descriptors_agree_with_opencv_upright_sift_at_the_same_points():
    image = texture(seed=1)
    sift = cv2.SIFT_create()
    config = DenseConfig(step=6, root=False)
    cosines = {}
    for keypoints, d in dense_sift_scales(image, config):
        # OpenCV's spatial bin is 1.5 x the keypoint's size; angle 0 is upright
        kps = [cv2.KeyPoint(float(x), float(y), float(s) / 1.5, 0) for x, y, s in keypoints]
        kps, theirs = sift.compute(image, kps)
        assert len(kps) == len(d)
        theirs = theirs / np.linalg.norm(theirs, axis=1, keepdims=True)
        cosines[int(keypoints[0, 2])] = float((d * theirs).sum(axis=1).mean())
    # the windows differ (OpenCV smooths to sigma 1.6 and weights by a wider Gaussian): close,
    # not equal; measured 0.93 (4 px bins) to 0.99 (10 px) on real 640 x 480 views
    assert min(cosines.values()) > 0.85 and cosines[10] > 0.95, cosines


def test_config_round_trips_through_json_and_refuses_bad_sizes():
    config = DenseConfig(sizes=(4, 8), step=3, max_side=512, root=False)
    assert DenseConfig.from_json(config.to_json()) == config
    with pytest.raises(ValueError, match="all even or all odd"):
        DenseConfig(sizes=(4, 5))
    with pytest.raises(ValueError):
        DenseConfig(step=0)


def test_every_other_grid_point_is_the_grid_of_twice_the_step():
    image = cv2.resize(texture(), (640, 480), interpolation=cv2.INTER_CUBIC)  # scaled down
    fine = dense_sift(image, DenseConfig(sizes=(4, 8), step=4, contrast_threshold=0,
                                         max_side=320))
    coarse = dense_sift(image, DenseConfig(sizes=(4, 8), step=8, contrast_threshold=0,
                                           max_side=320))
    kept = subsample_grid(*fine)
    assert np.array_equal(kept[0], coarse[0]) and np.allclose(kept[1], coarse[1], atol=1e-6)
    assert abs(len(kept[0]) / len(fine[0]) - 0.25) < 0.02
    # the pixels alone (a view's grid as the verification keeps it): the same points
    pixels = subsample_grid(np.ascontiguousarray(fine[0][:, :2]), fine[1])
    assert np.array_equal(pixels[0], coarse[0][:, :2]) and np.array_equal(pixels[1], kept[1])
    # low-contrast points dropped: what stays is a subset of the same lattice
    some = dense_sift(image, DenseConfig(sizes=(8,), step=4, max_side=320))
    part = subsample_grid(*some)
    assert 0 < len(part[0]) < len(some[0]) // 3
    lattice = {tuple(p) for p in coarse[0][coarse[0][:, 2] == part[0][0, 2]].tolist()}
    assert {tuple(p) for p in part[0].tolist()} <= lattice

