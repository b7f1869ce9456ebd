"""A 100k-word vocabulary from 2M rootSIFT descriptors on 2 cores (bar: under 30 minutes).

The descriptors are real rootSIFT of perspective views of the real panorama in
../shared (or of the synthetic city), resampled with small noise to 2M: the
statistics of real descriptors at the thesis' scale. The peer in the same
run: one exhaustive (faiss IndexFlatL2) assignment pass of the same 2M
descriptors to the final centroids, i.e. the cost of a single exact Lloyd
iteration.

    python benchmarks/bench_vocabulary.py [--words 100000] [--descriptors 2000000] [--iter 20]
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import sys
import time
from pathlib import Path

import cv2
import faiss
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import SHARED  # noqa: E402

from perloc.collect.cutouts import CutoutPlan, default_views  # noqa: E402
from perloc.features.sift import extract  # noqa: E402
from perloc.features.vocabulary import Vocabulary  # noqa: E402


def real_descriptors() -> np.ndarray:
    real = SHARED / "data/street_panoramas/fuenwang_Equirec2Perspec/src/image.jpg"
    if real.is_file():
        pano = cv2.imread(str(real))
    else:
        from perloc.sim.city import City, CityConfig

        city = City(CityConfig(seed=0, blocks=(1, 1)))
        pano = city.render(next(iter(city.nodes)), 3)
    plan = CutoutPlan(pano.shape[1], pano.shape[0])
    views = default_views(12, (4.0, 28.0), 90, (1024, 768))
    return np.concatenate([extract(plan.cut_image(pano, 0.0, v))[1] for v in views])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--words", type=int, default=100_000)
    parser.add_argument("--descriptors", type=int, default=2_000_000)
    parser.add_argument("--iter", type=int, default=20)
    args = parser.parse_args()
    faiss.omp_set_num_threads(2)
    base = real_descriptors()
    rng = np.random.default_rng(0)
    x = base[rng.integers(0, len(base), args.descriptors)]
    x += rng.normal(0, 0.03, x.shape).astype(np.float32)
    np.maximum(x, 0, out=x)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    t0 = time.perf_counter()
    vocab = Vocabulary(args.words, n_iter=args.iter, seed=0, n_threads=2).fit(x)
    t_fit = time.perf_counter() - t0
    flat = faiss.IndexFlatL2(x.shape[1])
    flat.add(vocab.centroids_)
    t0 = time.perf_counter()
    flat.search(x, 1)
    t_exact = time.perf_counter() - t0
    print(f"{args.words} words from {args.descriptors} descriptors ({len(base)} real rootSIFT "
          f"resampled), {args.iter} iterations, 2 threads: {t_fit / 60:.1f} min "
          f"(bar 30 min: {'met' if t_fit < 1800 else 'NOT met'})")
    print(f"peer: one exhaustive assignment pass (faiss IndexFlatL2) {t_exact:.0f} s; "
          f"{args.iter} exact iterations would take about {args.iter * t_exact / 60:.0f} min")


if __name__ == "__main__":
    main()
