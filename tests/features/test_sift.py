from __future__ import annotations

import numpy as np
import pytest

from perloc.features.extract import extract_features
from perloc.features.sift import SiftConfig, extract, keypoint_order
from perloc.features.store import FeatureStore
from tests.features.conftest import nordland


@pytest.mark.shared
def test_rootsift_on_real_views(real_views):
    kp, desc = extract(real_views[3])
    assert 300 < len(kp) <= 3000 and desc.shape == (len(kp), 128)
    # rootSIFT: unit L2 norm (the square root of an L1-normalised vector), non-negative
    assert np.allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-4) and desc.min() >= 0
    kp2, desc2 = extract(real_views[3])
    assert np.array_equal(desc, desc2)  # deterministic order
    few = extract(real_views[3], SiftConfig(max_keypoints=100))[0]
    assert len(few) == 100
    small = extract(real_views[3], SiftConfig(max_side=320))[0]
    assert small[:, 0].max() > 400  # keypoints in the original image's coordinates


@pytest.mark.shared
def test_keypoint_order_ignores_the_detectors_order(real_views):
    import cv2

    kps = cv2.SIFT_create().detect(cv2.cvtColor(real_views[3], cv2.COLOR_BGR2GRAY), None)
    pts = np.array([(k.pt[0], k.pt[1], k.size, k.angle, k.response) for k in kps], np.float32)
    # one point often has two orientations of the same response: ties to break
    _, counts = np.unique(pts[:, [0, 1, 4]], axis=0, return_counts=True)
    assert (counts > 1).any()
    expected = pts[keypoint_order(pts)]
    for seed in range(3):  # the detector's threads may hand them over in any order
        shuffled = pts[np.random.default_rng(seed).permutation(len(pts))]
        assert np.array_equal(shuffled[keypoint_order(shuffled)], expected)


@pytest.mark.shared
def test_dense_sift_on_tiny_nordland_images(shared):
    image = nordland("summer", 1)[0]
    assert image.shape == (32, 64)
    assert len(extract(image)[0]) < 20  # the detector finds almost nothing at 64x32
    kp, desc = extract(image, SiftConfig(dense=True, dense_step=4, upscale_small=128))
    assert len(kp) > 200 and np.isfinite(desc).all()


@pytest.mark.shared
def test_dask_result_is_the_same_for_any_worker_count(view_folder, tmp_path):
    (view_folder / "zz_corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated")
    (view_folder / "zz_empty.png").write_bytes(b"")
    names = sorted(p.name for p in view_folder.iterdir())
    two = extract_features(view_folder, names, tmp_path / "two.h5", n_workers=2, progress=False)
    one = extract_features(view_folder, names, tmp_path / "one.h5", n_workers=1, progress=False)
    assert two.extracted == one.extracted == 12
    assert [n for n, _ in two.failed] == ["zz_corrupt.jpg", "zz_empty.png"]
    with FeatureStore(tmp_path / "two.h5") as a, FeatureStore(tmp_path / "one.h5") as b:
        assert a.names() == b.names()
        for name in a.names():
            assert np.array_equal(a.get(name)[0], b.get(name)[0])
            assert np.array_equal(a.get(name)[1], b.get(name)[1])
    # a rerun skips what is done
    again = extract_features(view_folder, names, tmp_path / "two.h5", n_workers=1,
                             progress=False)
    assert again.extracted == 0 and again.skipped_done == 12


@pytest.mark.shared
def test_an_existing_dask_scheduler_runs_the_same_job(view_folder, tmp_path):
    from dask.distributed import LocalCluster

    names = sorted(p.name for p in view_folder.glob("view_*.jpg"))[:4]
    with LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None,
                      silence_logs=40) as cluster:
        remote = extract_features(view_folder, names, tmp_path / "remote.h5",
                                  scheduler=cluster.scheduler_address, progress=False)
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1")
    local = extract_features(view_folder, names, tmp_path / "local.h5", n_workers=1,
                             progress=False)
    assert remote.extracted == local.extracted == 4
    with FeatureStore(tmp_path / "remote.h5") as a, FeatureStore(tmp_path / "local.h5") as b:
        for name in names:
            assert np.array_equal(a.get(name)[1], b.get(name)[1])
