"""Dense SIFT and DenseVLAD against their peers, in one run (medians, one core).

- Dense SIFT of a 640 x 480 image (4 bin sizes, 4 to 10 px) at grid steps 2, 3 and 4:
  perloc.features.dense vs OpenCV's ``cv2.SIFT.compute`` at the same points (upright
  keypoints of the same bins), and vs cyvlfeat's ``dsift`` (vl_phow's calls) when
  cyvlfeat is importable.
- The whole DenseVLAD encoding of an image (descriptors, assignment to 128 words, VLAD)
  per step (target: at most 0.5 s per 640 x 480 image on one core), against the
  descriptors alone.
- Agreement with OpenCV: the mean cosine similarity of the SIFT-normalised descriptors
  (and of their rootSIFT) at the same points, per bin size.

    taskset -c 1 python benchmarks/bench_dense.py [--images 6] [--repeat 3]
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import os
import sys
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import faiss  # noqa: E402
import numpy as np  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import SHARED, median_time  # noqa: E402

from perloc.collect.cutouts import CutoutPlan, default_views  # noqa: E402
from perloc.features.dense import DenseConfig, dense_sift, dense_sift_scales, grid  # noqa: E402
from perloc.features.methods import DenseVladImageEncoder  # noqa: E402
from perloc.features.sift import root_sift  # noqa: E402
from perloc.features.vlad import VladEncoder  # noqa: E402

STEPS = (2, 3, 4)
TARGET = 0.5  # seconds per 640 x 480 image, the whole encoding, one core


def images(n: int) -> tuple[list[np.ndarray], str]:
    """640 x 480 views of a real panorama (or of the synthetic city without ../shared)."""
    real = SHARED / "data/street_panoramas/fuenwang_Equirec2Perspec/src/image.jpg"
    if real.is_file():
        pano, what = cv2.imread(str(real)), "real"
    else:
        from perloc.sim.city import City, CityConfig

        city = City(CityConfig(seed=0, blocks=(1, 1)))
        pano, what = city.render(next(iter(city.nodes)), 3), "synthetic"
    plan = CutoutPlan(pano.shape[1], pano.shape[0])
    views = default_views(12, (4.0,), 90, (640, 480))[:n]
    return [plan.cut_image(pano, 0.0, v) for v in views], what


def opencv_keypoints(image: np.ndarray, config: DenseConfig) -> list[cv2.KeyPoint]:
    """Every centre of the grid at every bin size, upright: OpenCV's spatial bin is 1.5 x
    the keypoint's size."""
    ny, nx = grid(image.shape[:2], config)
    c = 1.5 * max(config.sizes)
    return [cv2.KeyPoint(c + x * config.step, c + y * config.step, s / 1.5, 0)
            for s in config.sizes for y in range(ny) for x in range(nx)]


def vlfeat_peer():
    """cyvlfeat's dsift as vl_phow calls it (smoothing, aligned bounds), or None."""
    try:
        from cyvlfeat.sift import dsift
    except ImportError:
        return None
    from perloc.features.dense import smooth

    def phow(gray: np.ndarray, step: int) -> int:
        im = gray.astype(np.float32) / 255
        n = 0
        for size in (4, 6, 8, 10):
            off = int(np.floor(1.5 * (10 - size)))
            frames, _ = dsift(smooth(im, size / 6), step=step, size=size, fast=True,
                              norm=True, window_size=1.5, float_descriptors=True,
                              bounds=np.array([off, off, im.shape[0] - 1, im.shape[1] - 1]))
            n += len(frames)
        return n

    return phow


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=6)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    faiss.omp_set_num_threads(1)
    warnings.filterwarnings("ignore")
    ims, what = images(args.images)
    grays = [cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) for im in ims]
    print(f"{len(ims)} {what} 640x480 views, one core (cv2, faiss, BLAS on one thread)")
    sift = cv2.SIFT_create()
    phow = vlfeat_peer()
    if phow is None:
        print("cyvlfeat is not importable: its dsift is not measured")

    # the words of the encoding: a sample of every view's descriptors at step 4
    rng = np.random.default_rng(0)
    sample = np.concatenate([d[rng.choice(len(d), min(len(d), 3000), replace=False)]
                             for d in (dense_sift(im, DenseConfig(step=4))[1] for im in ims)])
    with threadpool_limits(1):
        vlad = VladEncoder(128).fit(sample)
        rows = []
        for step in STEPS:
            config = DenseConfig(step=step)
            encoder = DenseVladImageEncoder(dense=config)
            encoder.local_ = vlad
            ours, theirs, whole, scales, vl, kept = [], [], [], [], [], []
            for im, gray in zip(ims, grays, strict=True):  # interleaved per image
                kps = opencv_keypoints(gray, config)
                ours.append(median_time(lambda im=im, c=config: dense_sift(im, c), args.repeat))
                whole.append(median_time(lambda im=im, e=encoder: e.raw_image(im), args.repeat))
                # the descriptors as the encoding computes them: one bin size at a time
                scales.append(median_time(lambda im=im, c=config: list(
                    0 for _ in dense_sift_scales(im, c)), args.repeat))
                theirs.append(median_time(lambda g=gray, k=kps: sift.compute(g, k), 1, 0))
                if phow is not None:
                    vl.append(median_time(lambda g=gray, s=step: phow(g, s), args.repeat))
                kept.append((len(dense_sift(im, config)[0]), len(kps)))
            t_ours, t_cv, t_all, t_scales = (float(np.median(t))
                                             for t in (ours, theirs, whole, scales))
            n_kept, n_all = np.median(kept, axis=0)
            line = (f"step {step}: dense SIFT {t_ours:.3f} s/img ({n_all:.0f} points, "
                    f"{n_kept:.0f} kept by contrast); OpenCV SIFT.compute at the same "
                    f"{n_all:.0f} points {t_cv:.3f} s/img: {t_cv / t_ours:.1f}x faster")
            if vl:
                t_vl = float(np.median(vl))
                line += f"; cyvlfeat dsift {t_vl:.3f} s/img: {t_vl / t_ours:.2f}x"
            print(line)
            rows.append((step, t_all, t_scales))
        for step, t_all, t_scales in rows:
            verdict = "meets" if t_all <= TARGET else "misses"
            print(f"step {step}: whole DenseVLAD encoding (128 words) {t_all:.3f} s/img; the "
                  f"descriptors alone, one bin size at a time, {t_scales:.3f} s: "
                  f"{t_all / t_scales:.2f}x; {verdict} the {TARGET} s target")
        default = DenseConfig().step
        print(f"default step {default}: "
              f"{dict((s, t) for s, t, _ in rows).get(default, float('nan')):.3f} s/img")

    # agreement with OpenCV's upright descriptors at the same points
    config = DenseConfig(step=4, root=False)
    cos: dict[int, list[float]] = {}
    cos_root: dict[int, list[float]] = {}
    for gray in grays:
        for keypoints, d in dense_sift_scales(gray, config):
            kps = [cv2.KeyPoint(float(x), float(y), float(s) / 1.5, 0) for x, y, s in keypoints]
            _, theirs = sift.compute(gray, kps)
            theirs = theirs / np.linalg.norm(theirs, axis=1, keepdims=True)
            size = int(keypoints[0, 2])
            cos.setdefault(size, []).extend((d * theirs).sum(axis=1))
            cos_root.setdefault(size, []).extend((root_sift(d) * root_sift(theirs)).sum(axis=1))
    print("agreement with OpenCV SIFT.compute (upright, same points), mean cosine: " + ", ".join(
        f"{s} px bins {np.mean(cos[s]):.3f} (rootSIFT {np.mean(cos_root[s]):.3f})"
        for s in sorted(cos)))


if __name__ == "__main__":
    main()
