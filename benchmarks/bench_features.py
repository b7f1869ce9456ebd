"""Image representations against their peers, in one run (medians, one core unless stated).

- SIFT extraction through perloc (rootSIFT, keypoint sorting) vs bare OpenCV SIFT on the
  same images (bar: at most 10% overhead).
- Fisher vector of 3,000 descriptors (64-D, 256 components) vs scikit-image's
  fisher_vector on the same GMM (bars: at most 25 ms, at least 5x faster).
- Word assignment of 3,000 descriptors against a large vocabulary (IVF) vs exact
  faiss IndexFlatL2 search (bar: at most 50 ms per image at 100k words).

    python benchmarks/bench_features.py [--words 100000]
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import faiss  # noqa: E402
import numpy as np  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import SHARED, median_time  # noqa: E402

from perloc.features.fisher import GmmTerms, fisher_gradients  # noqa: E402
from perloc.features.sift import SiftConfig, extract  # noqa: E402
from perloc.features.vocabulary import Vocabulary  # noqa: E402


def images() -> list[np.ndarray]:
    real = SHARED / "data/street_panoramas/fuenwang_Equirec2Perspec/src/image.jpg"
    if real.is_file():
        from perloc.collect.cutouts import CutoutPlan, default_views

        pano = cv2.imread(str(real))
        plan = CutoutPlan(pano.shape[1], pano.shape[0])
        return [cv2.cvtColor(plan.cut_image(pano, 0.0, v), cv2.COLOR_BGR2GRAY)
                for v in default_views(12, (4.0,), 90, (1024, 768))]
    from perloc.sim.city import City, CityConfig

    city = City(CityConfig(seed=0, blocks=(1, 1)))
    pano = city.render(next(iter(city.nodes)), 3)
    plan = CutoutPlan(pano.shape[1], pano.shape[0])
    return [cv2.cvtColor(plan.cut_image(pano, 0.0, v), cv2.COLOR_BGR2GRAY)
            for v in default_views(12, (4.0,), 90, (1024, 768))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--words", type=int, default=100_000)
    parser.add_argument("--train", type=int, default=300_000,
                        help="descriptors to train the large vocabulary on (speed only)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    faiss.omp_set_num_threads(1)
    warnings.filterwarnings("ignore")
    ims = images()
    sift = cv2.SIFT_create()
    config = SiftConfig(max_side=0, max_keypoints=0)
    # interleaved per image, so that the shared machine's noise hits both alike
    bare, ours = [], []
    for _ in range(3):
        for im in ims:
            bare.append(median_time(lambda im=im: sift.detectAndCompute(im, None), 1, 0))
            ours.append(median_time(lambda im=im: extract(im, config, sift), 1, 0))
    t_bare, t_ours = float(np.median(bare)) * len(ims), float(np.median(ours)) * len(ims)
    print(f"SIFT, {len(ims)} real 1024x768 views: OpenCV {t_bare / len(ims) * 1000:.1f} ms/img, "
          f"perloc rootSIFT {t_ours / len(ims) * 1000:.1f} ms/img: overhead "
          f"{(t_ours / t_bare - 1) * 100:+.1f}% (bar +10%)")

    from skimage.feature import fisher_vector
    from sklearn.mixture import GaussianMixture

    rng = np.random.default_rng(0)
    descs = np.concatenate([extract(im, SiftConfig(max_keypoints=3000), sift)[1] for im in ims])
    from sklearn.decomposition import PCA

    y = PCA(64, random_state=0).fit_transform(descs).astype(np.float32)
    gmm = GaussianMixture(256, covariance_type="diag", max_iter=20, random_state=0,
                          reg_covar=1e-4).fit(y)
    terms = GmmTerms(gmm.weights_, gmm.means_, gmm.covariances_)
    one = y[rng.choice(len(y), 3000, replace=False)]
    with threadpool_limits(1):
        t_fv = median_time(lambda: fisher_gradients(one, gmm.weights_, gmm.means_,
                                                    gmm.covariances_, terms), 15)
        t_sk = median_time(lambda: fisher_vector(one.astype(np.float64), gmm), 5)
    print(f"Fisher vector, 3000 x 64-D descriptors, 256 components, one core: perloc "
          f"{t_fv * 1000:.1f} ms (bar 25 ms), scikit-image {t_sk * 1000:.1f} ms: "
          f"{t_sk / t_fv:.1f}x faster (bar 5x)")

    train = rng.normal(size=(args.train, 128)).astype(np.float32)
    train /= np.linalg.norm(train, axis=1, keepdims=True)
    train[: len(descs)] = descs[: args.train]
    t0 = time.perf_counter()
    vocab = Vocabulary(args.words, n_iter=4, seed=0).fit(train)
    t_train = time.perf_counter() - t0
    query = descs[:3000]
    vocab.assign(query)
    t_approx = median_time(lambda: vocab.assign(query), 5)
    flat = faiss.IndexFlatL2(128)
    flat.add(vocab.centroids_)
    t_flat = median_time(lambda: flat.search(query, 1), 3)
    agree = float((vocab.assign(query) == flat.search(query, 1)[1][:, 0]).mean())
    print(f"assignment of 3000 descriptors to {args.words} words, one core: IVF "
          f"{t_approx * 1000:.1f} ms (bar 50 ms), exact faiss flat {t_flat * 1000:.0f} ms: "
          f"{t_flat / t_approx:.0f}x faster, {agree:.1%} same word; (k-means of "
          f"{args.train} descriptors, 4 iterations: {t_train:.0f} s)")


if __name__ == "__main__":
    main()
