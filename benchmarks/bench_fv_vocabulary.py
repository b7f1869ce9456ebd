"""The FV vocabulary's fit (PCA to 64, a 256-component diagonal GMM by EM) under its
progress bar, against the peer it replaced: one-iteration warm-started scikit-learn fits,
which gave the same parameters bit for bit but ended every iteration with an E-step of
their own for the labels. Real rootSIFT of perspective views of the real panorama in
../shared (or of the synthetic city), resampled with small noise to the benchmark's FV
sample (600 images x 150 descriptors). Runs alternate; medians, with the ratio; the two
fits' parameters are compared.

    python benchmarks/bench_fv_vocabulary.py [--descriptors 90000] [--repeat 3]
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_features import images  # noqa: E402

from perloc.features.fisher import FisherEncoder  # noqa: E402
from perloc.features.sift import SiftConfig, extract  # noqa: E402
from perloc.parallel import FIT_THREADS  # noqa: E402


def warm_started(x: np.ndarray, encoder: FisherEncoder):
    """The peer: the GMM of ``encoder``'s settings by one-iteration warm-started fits."""
    from sklearn.decomposition import PCA
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    with threadpool_limits(FIT_THREADS), warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        y = PCA(encoder.pca_dim, random_state=encoder.seed).fit(x).transform(x)
        gmm = GaussianMixture(encoder.n_components, covariance_type="diag", max_iter=1,
                              random_state=encoder.seed, reg_covar=1e-4, warm_start=True)
        for _ in range(encoder.gmm_iter):
            gmm.fit(y)
            if gmm.converged_:
                break
    return gmm


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--descriptors", type=int, default=90_000)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    base = np.concatenate([extract(im, SiftConfig(max_keypoints=3000))[1] for im in images()])
    rng = np.random.default_rng(0)
    x = base[rng.integers(0, len(base), args.descriptors)]
    x += rng.normal(0, 0.03, x.shape).astype(np.float32)
    np.maximum(x, 0, out=x)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    times: dict[str, list[float]] = {"perloc": [], "peer": []}
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        ours = FisherEncoder().fit(x)
        times["perloc"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        peer = warm_started(x, FisherEncoder())
        times["peer"].append(time.perf_counter() - t0)
    same = all(np.array_equal(getattr(ours.gmm_, n), getattr(peer, n))
               for n in ("weights_", "means_", "covariances_"))
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"FV vocabulary of {args.descriptors} descriptors ({len(base)} real rootSIFT "
          f"resampled), {ours.gmm_.n_iter_} EM iterations, {FIT_THREADS} threads: perloc "
          f"{med['perloc']:.1f} s, one-iteration warm-started fits {med['peer']:.1f} s: "
          f"{med['peer'] / med['perloc']:.2f}x faster (medians of {args.repeat}); "
          f"the same parameters bit for bit: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
