"""Per-location classifiers at N = 25,000 against their peers, in one run (medians).

Synthetic descriptors with the statistics that matter: images on a street grid
(5 km x 5 km), each place's descriptor shared by the images within ~30 m plus
image noise, a low-rank component common to far-away places (the confusers),
L2-normalised; BOW vectors sparse over 100k words with Zipf word frequencies,
nearby images sharing words.

- FV128 w-norm, one query: vs the bare numpy mat-vec + top-K on the same matrix (bar 1.2x);
  100 queries at once vs faiss IndexFlatIP (bar: at least as fast).
- p-value (FV128 and BOW): vs the uncalibrated query on the same data (bar 2x).
- BOW dual form (q X^T) A + b: vs the two scipy sparse products alone (bar 1.5x), vs the
  raw BOW inverted-file query; bytes per image vs a dense W.
- Training FV128 (negatives + SVMs + p-value tables) on 2 cores (bar 5 min); the SVM stage
  vs a loop of scikit-learn LinearSVC fits on the same problems (bar 5x); stage times at
  N = 5,000 and 25,000.

    python benchmarks/bench_learn.py [--n 25000] [--skip-train]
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
os.environ.setdefault("PYTHONUNBUFFERED", "1")

import faiss  # noqa: E402
import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import median_time  # noqa: E402

from perloc.features.encoding_folder import Encoding  # noqa: E402
from perloc.learn.calibration import PValueCalibration, pvalue_chunk  # noqa: E402
from perloc.learn.database import Database  # noqa: E402
from perloc.learn.model import Model  # noqa: E402
from perloc.learn.svm import Classifiers  # noqa: E402

TOP = 10


def city_positions(n: int, rng) -> np.ndarray:
    """Images every ~12 m along a grid of streets 100 m apart, 5 km wide."""
    streets = rng.integers(0, 50, n) * 100.0
    along = rng.uniform(0, 5000, n)
    horizontal = rng.random(n) < 0.5
    pos = np.where(horizontal[:, None], np.c_[along, streets], np.c_[streets, along])
    return pos + rng.normal(0, 1.0, (n, 2))


def fv_descriptors(pos: np.ndarray, d: int, rng) -> np.ndarray:
    cell = np.floor(pos / 30.0).astype(np.int64)
    key = cell[:, 0] * 1000 + cell[:, 1]
    _, place = np.unique(key, return_inverse=True)
    places = rng.normal(size=(place.max() + 1, d))
    confusers = rng.normal(size=(8, d)) * 3
    mix = rng.integers(0, 8, place.max() + 1)
    x = places[place] + confusers[mix[place]] + 0.7 * rng.normal(size=(len(pos), d))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def bow_descriptors(pos: np.ndarray, words: int, per_image: int, rng) -> sp.csr_matrix:
    cell = np.floor(pos / 30.0).astype(np.int64)
    _, place = np.unique(cell[:, 0] * 1000 + cell[:, 1], return_inverse=True)
    zipf = 1.0 / np.arange(1, words + 1) ** 0.8
    zipf /= zipf.sum()
    place_words = rng.choice(words, size=(place.max() + 1, per_image // 2), p=zipf)
    rows, cols = [], []
    for i in range(len(pos)):
        own = rng.choice(words, per_image // 2, p=zipf)
        w = np.unique(np.concatenate([place_words[place[i]], own]))
        rows.append(np.full(len(w), i))
        cols.append(w)
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    x = sp.csr_matrix((rng.uniform(0.5, 2, len(rows)).astype(np.float32), (rows, cols)),
                      shape=(len(pos), words))
    norms = np.sqrt(np.asarray(x.multiply(x).sum(axis=1)).ravel())
    return sp.csr_matrix(sp.diags(1 / norms.astype(np.float32)) @ x)


def numpy_top(matrix: np.ndarray, q: np.ndarray) -> np.ndarray:
    s = matrix @ q
    cand = np.argpartition(-s, TOP)[:TOP]
    return cand[np.argsort(-s[cand])]


def pvalue_table(matrix, xt, weights, norms, biases, pos) -> PValueCalibration:
    """The real offline stage (Algorithm 2): every classifier on its far-away images."""
    n, parts = len(norms), []
    with threadpool_limits(2):
        for s in range(0, n, 2048):
            rows = slice(s, min(s + 2048, n))
            block = weights[:, rows] if sp.issparse(weights) else weights[rows]
            parts.append(pvalue_chunk(matrix, xt, block, norms, biases, pos, rows, 1000, 200.0))
    return PValueCalibration.from_tables(np.concatenate([p["table"] for p in parts]),
                                        np.concatenate([p["counts"] for p in parts]), 1000)


def _database(matrix, positions: np.ndarray) -> Database:
    """An in-memory database of synthetic descriptors (no files behind it)."""
    names = [f"img{i:06d}.jpg" for i in range(matrix.shape[0])]
    return Database(Encoding(Path(".")), matrix, names, positions, "bench", "in-memory")


def bench_queries(n: int, rng) -> None:
    pos = city_positions(n, rng)
    x = fv_descriptors(pos, 128, rng)
    # the classifiers: normalised, as stored; norms and biases as the SVMs give them
    w = x + 0.05 * rng.normal(size=x.shape).astype(np.float32)
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    norms = rng.uniform(1.5, 2.5, n)
    biases = (-norms * 0.6).astype(np.float32)
    model = Model.from_parts(_database(x, pos), Classifiers(w, norms, biases),
                             {"pvalue": pvalue_table(x, None, w, norms, biases, pos)}, "wnorm")
    q1 = x[:1] + 0.3 * rng.normal(size=(1, 128)).astype(np.float32)
    with threadpool_limits(1):
        t_np = median_time(lambda: numpy_top(w, q1[0]), 200, 10)
        t_wn = median_time(lambda: model.query(q1, TOP, "wnorm"), 200, 10)
        t_none = median_time(lambda: model.query(q1, TOP, "none"), 200, 10)
        t_pv = median_time(lambda: model.query(q1, TOP, "pvalue"), 200, 10)
        q100 = x[:100] + 0.3 * rng.normal(size=(100, 128)).astype(np.float32)
        index = faiss.IndexFlatIP(128)
        index.add(w)
        faiss.omp_set_num_threads(1)
        t_faiss = median_time(lambda: index.search(q100, TOP), 20, 2)
        t_b100 = median_time(lambda: model.query(q100, TOP, "wnorm"), 20, 2)
    print(f"FV128 w-norm, N={n}, one query, one core: perloc {t_wn * 1e3:.3f} ms, numpy "
          f"mat-vec + top-{TOP} {t_np * 1e3:.3f} ms: {t_wn / t_np:.2f}x (bar 1.2x)")
    print(f"FV128 w-norm, 100 queries: perloc {t_b100 * 1e3:.2f} ms, faiss IndexFlatIP "
          f"{t_faiss * 1e3:.2f} ms: {t_faiss / t_b100:.2f}x faiss' speed (bar 1x)")
    print(f"FV128 p-value, one query: {t_pv * 1e3:.3f} ms vs uncalibrated {t_none * 1e3:.3f} ms:"
          f" {t_pv / t_none:.2f}x (bar 2x)")

    xb = bow_descriptors(pos, 100_000, 600, rng)
    # dual coefficients: each classifier's support on itself and 500 hard negatives
    cols = np.repeat(np.arange(n), 501)
    rows = np.concatenate([np.r_[j, rng.choice(n, 500, replace=False)] for j in range(n)])
    vals = np.where(rows == cols, 1.0, -rng.exponential(0.002, len(rows))).astype(np.float32)
    a = sp.csc_matrix((vals, (rows, cols)), shape=(n, n))
    bow = Model.from_parts(_database(xb, pos), Classifiers(a, norms, biases))
    xt = bow.database_t
    bow.calibrations["pvalue"] = pvalue_table(xb, xt, a, norms, biases, pos)
    qb = xb[:1]
    from perloc.features.bow import InvertedFile

    inv = InvertedFile(xb)
    with threadpool_limits(1):
        at = sp.csr_matrix(a.T)

        def floor() -> np.ndarray:  # the two products, the fast way: dense s, then A^T s
            return at @ (qb @ xt).toarray().ravel()

        t_floor = median_time(floor, 20, 2)
        t_dual = median_time(lambda: bow.query(qb, TOP, "none"), 20, 2)
        t_bpv = median_time(lambda: bow.query(qb, TOP, "pvalue"), 20, 2)
        t_raw = median_time(lambda: inv.scores_fast(qb), 20, 2)
    dual_bytes = (a.data.nbytes + a.indices.nbytes + a.indptr.nbytes) / n
    print(f"BOW dual form, N={n}, 100k words, one query: perloc {t_dual * 1e3:.2f} ms, the two "
          f"scipy products {t_floor * 1e3:.2f} ms: {t_dual / t_floor:.2f}x (bar 1.5x); raw BOW "
          f"inverted file {t_raw * 1e3:.2f} ms ({t_dual / t_raw:.1f}x)")
    print(f"BOW p-value, one query: {t_bpv * 1e3:.2f} ms vs uncalibrated {t_dual * 1e3:.2f} ms:"
          f" {t_bpv / t_dual:.2f}x (bar 2x)")
    print(f"BOW storage: A {dual_bytes / 1024:.1f} KiB per image vs dense W "
          f"{100_000 * 4 / 1024:.0f} KiB per image ({100_000 * 4 / dual_bytes:.0f}x smaller)")


def bench_train(sizes: list[int], rng) -> None:
    from sklearn.svm import LinearSVC

    from perloc.io import atomic_write_json, write_npy
    from perloc.learn.train import TrainConfig, train

    cache = Path(__file__).resolve().parent / ".cache" / "learn"
    for n in sizes:
        pos = city_positions(n, rng)
        x = fv_descriptors(pos, 128, rng)
        enc = cache / f"n{n}" / "encodings" / "fv128"
        write_npy(enc / "database.npy", x)
        (enc / "names.txt").write_text("".join(f"img{i:06d}.jpg\n" for i in range(n)))
        (enc / "model.pkl").unlink(missing_ok=True)  # from an older run of this benchmark
        import csv

        with open(cache / f"n{n}" / "positions.csv", "w", newline="") as f:
            wr = csv.writer(f)
            wr.writerow(["file", "x", "y"])
            wr.writerows([f"img{i:06d}.jpg", f"{p[0]:.2f}", f"{p[1]:.2f}"]
                         for i, p in enumerate(pos))
        atomic_write_json(enc / "manifest.json", {"kind": "fv", "method": "fv128"})
        out = cache / f"n{n}" / "model"
        import shutil

        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        train(enc, out, TrainConfig(), positions_csv=cache / f"n{n}" / "positions.csv",
              n_workers=2, progress=False)
        total = time.perf_counter() - t0
        import json

        t = json.loads((out / "timings.json").read_text())["timings_s"]
        print(f"train FV128 N={n}, 2 workers: total {total:.1f} s (bar 300 s at 25k): negatives "
              f"{t['negatives']:.1f} s, SVMs {t['svm']:.1f} s, p-value {t['pvalue']:.1f} s")
        if n == max(sizes):
            neg = np.load(out / "negatives.npy")
            m = 200
            warnings.filterwarnings("ignore")
            with threadpool_limits(1):
                t0 = time.perf_counter()
                for j in range(m):
                    idx = np.r_[j, neg[j]]
                    y = np.r_[1.0, -np.ones(len(neg[j]))]
                    LinearSVC(C=1.0, loss="squared_hinge").fit(
                        x[idx], y, sample_weight=np.where(y > 0, 0.5, 0.05))
                per = (time.perf_counter() - t0) / m
            print(f"SVM stage at N={n}: perloc {t['svm']:.1f} s on 2 workers; a loop of "
                  f"scikit-learn LinearSVC fits {per * 1e3:.2f} ms each ({m} timed) = "
                  f"{per * n:.0f} s: {per * n / t['svm']:.1f}x faster (bar 5x)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=25_000)
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--skip-queries", action="store_true")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    if not args.skip_queries:
        bench_queries(args.n, rng)
    if not args.skip_train:
        bench_train([5000, args.n], rng)


if __name__ == "__main__":
    main()
