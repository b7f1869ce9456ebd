"""A database that outgrows a flat scan (issue 38, item 4): the shortlist of one city's
query photos from its own views among distractors up to a simulated 250,000 views, by a
flat scan of the encoding against compressed faiss indexes: recall@1 and recall@30 (the
localizer's shortlist), query time on one thread, memory per image.

    python experiments/index_scale.py CITY_DATASET QUERIES_CSV --others DATASET ... \
        [--encoding densevlad4096] [--sizes 26000,250000] -o OUT

The city's views and its queries keep their own rows (``encodings/E/database.npy`` and
``queries/``). The distractors are views of other synthetic cities (``--others``, each
encoded here with the city's encoder, so that they lie in its space), then jittered
blends of those up to each size: a view mixed with another (10-40% of it) plus Gaussian
noise scaled so that a jittered view is as alike its source as a city view is to its
most similar view elsewhere (the median over the city); a distractor is never right.
The indexes (all inner product on unit rows, which ranks as L2 does): the flat scan of
the full rows (float32; perloc's own shortlist); the rows cut to their first 512
dimensions and normalised again (DenseVLAD's rows are PCA-whitened, strongest component
first: the usual reduction, which needs no training), scanned flat, by IVF-PQ (64-byte
codes) and by HNSW. The coarse quantizer and the codebooks are trained on the real views
(the city's and the other cities'), never on the queries or the jittered distractors.
Writes ``OUT/results.md`` and ``OUT/results.json`` with the command and commit; the
encoded distractors are kept in ``OUT`` (a rerun reuses them).
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse  # noqa: E402
import csv  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import faiss  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from perloc.features.encoding_folder import load_encoder  # noqa: E402
from perloc.features.images import list_images  # noqa: E402
from perloc.geo.positions import image_positions, row_position  # noqa: E402
from perloc.io import atomic_write_json, atomic_write_text, write_npy  # noqa: E402
from perloc.layout import ENCODINGS  # noqa: E402

# metres: a shortlisted view this close is right (the benchmark scores answers within 20 m;
# this compares indexes with each other, on the same rule for all)
RIGHT = 25.0
SHORTLIST = 30  # the localizer's shortlist (LocalizeConfig.shortlist)
PCA_DIM = 512  # 2 KB a view in float32: the bound
TIMED_QUERIES = 200
REFINE = 300  # candidates re-scored with the full rows


def unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def encoded_others(encoder, others: list[Path], per_city: int, out: Path) -> np.ndarray:
    """``per_city`` views of each other city (spread over its list) in the city's encoding
    (kept in ``out``)."""
    rows = []
    for dataset in others:
        path = out / f"others-{dataset.parent.name}-{dataset.name}-{per_city}.npy"
        if not path.is_file():
            root, names = list_images(dataset)
            names = names[::max(1, len(names) // per_city)][:per_city]
            parts = []
            for name in tqdm(names, desc=f"encode {dataset.parent.name}", unit="img"):
                parts.append(np.asarray(encoder.encode_images(
                    [cv2.imread(str(Path(root) / name))]), np.float32)[0])
            enc = np.stack(parts)
            write_npy(path, enc.astype(np.float16))
        rows.append(np.load(path).astype(np.float32))
    return unit(np.concatenate(rows))


def jitter_scale(database: np.ndarray, positions: np.ndarray) -> float:
    """The noise (per dimension) that leaves a copy as alike its source as a city view is
    to its most similar view elsewhere (more than RIGHT away): the median over views."""
    sims = database @ database.T
    far = np.hypot(*(positions[:, None, :] - positions[None, :, :]).transpose(2, 0, 1)) > RIGHT
    nearest = np.where(far, sims, -np.inf).max(axis=1)
    c = float(np.median(nearest))
    # |x + s g| with |g|^2 ~ D s^2: cos = 1 / sqrt(1 + D s^2)
    return float(np.sqrt(max(1.0 / c ** 2 - 1.0, 1e-6) / database.shape[1]))


def distractors(pool: np.ndarray, n: int, scale: float, seed: int = 0) -> np.ndarray:
    """``n`` rows: the pool, then jittered blends of it: a view of the pool mixed with
    another one (a share of 10-40%: a place between two, no copy of either), plus the
    jitter."""
    rng = np.random.default_rng(seed)
    out = np.empty((n, pool.shape[1]), np.float32)
    k = min(n, len(pool))
    out[:k] = pool[:k]
    for start in range(k, n, 20000):
        stop = min(n, start + 20000)
        a = pool[rng.integers(0, len(pool), stop - start)]
        b = pool[rng.integers(0, len(pool), stop - start)]
        share = rng.uniform(0.1, 0.4, (stop - start, 1)).astype(np.float32)
        out[start:stop] = unit(unit((1 - share) * a + share * b)
                               + scale * rng.standard_normal(a.shape, dtype=np.float32))
    return out


def recalls(found: np.ndarray, right: list[set[int]]) -> dict[str, float]:
    first = np.array([next((r + 1 for r, j in enumerate(row) if j in ok), 0)
                      for row, ok in zip(found.tolist(), right, strict=True)])
    return {f"recall@{k}": float(np.mean((first > 0) & (first <= k))) for k in (1, SHORTLIST)}


def measure(index, name: str, queries: np.ndarray, right: list[set[int]], n: int,
            built: float, memory: int) -> dict:
    faiss.omp_set_num_threads(1)
    _, found = index.search(queries, SHORTLIST)
    times = []
    for q in queries[:TIMED_QUERIES]:
        t = time.perf_counter()
        index.search(q[None], SHORTLIST)
        times.append(time.perf_counter() - t)
    return {"index": name, "views": n, **recalls(found, right),
            "query_ms": 1000 * float(np.median(times)), "bytes_per_view": memory / n,
            "build_s": built}


def indexes(n: int):
    """(name, factory string, dimensions kept (0: all), search parameters) of the indexes
    compared on ``n`` views."""
    nlist = int(min(4096, max(16, 4 * np.sqrt(n))))
    return [
        ("flat, full rows (perloc's)", "Flat", 0, {}),
        (f"flat, first {PCA_DIM} dims", "Flat", PCA_DIM, {}),
        (f"IVF{nlist}-PQ64, first {PCA_DIM} dims, nprobe 32", f"IVF{nlist},PQ64", PCA_DIM,
         {"nprobe": 32}),
        (f"IVF{nlist}-PQ64, first {PCA_DIM} dims, nprobe 128", f"IVF{nlist},PQ64", PCA_DIM,
         {"nprobe": 128}),
        (f"HNSW32, first {PCA_DIM} dims, efSearch 128", "HNSW32", PCA_DIM, {"efSearch": 128}),
        (f"IVF{nlist}-PQ64, first {PCA_DIM} dims, nprobe 128, its best {REFINE} re-scored "
         "with the full rows", f"IVF{nlist},PQ64", PCA_DIM, {"nprobe": 128, "refine": REFINE}),
    ]


class Refined:
    """A compressed index's ``candidates`` best, scored again with the full rows (which a
    localizer would read from the encoding's ``database.npy`` on disk, memory-mapped, not
    keep in memory): faiss' IndexRefine with the full rows outside the index."""

    def __init__(self, index, rows: np.ndarray, dims: int, candidates: int) -> None:
        self.index, self.rows, self.dims, self.candidates = index, rows, dims, candidates

    def search(self, queries: np.ndarray, k: int):
        _, found = self.index.search(cut(queries, self.dims), self.candidates)
        out = np.empty((len(queries), k), np.int64)
        for i, (q, cand) in enumerate(zip(queries, found, strict=True)):
            cand = cand[cand >= 0]
            scores = self.rows[cand] @ q
            out[i] = cand[np.argsort(-scores, kind="stable")[:k]]
        return None, out


def cut(rows: np.ndarray, dims: int) -> np.ndarray:
    return rows if not dims or dims >= rows.shape[1] else unit(rows[:, :dims])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("city", help="the city's dataset (its encoding and queries encoded)")
    ap.add_argument("queries", help="its queries.csv (positions)")
    ap.add_argument("--others", nargs="+", required=True, help="other cities' datasets")
    ap.add_argument("--per-city", type=int, default=1000,
                    help="views of each other city encoded (0.7 s each for DenseVLAD)")
    ap.add_argument("--encoding", default="densevlad4096")
    ap.add_argument("--sizes", default="26000,250000")
    ap.add_argument("--indexes", help="only the indexes whose name has this text")
    ap.add_argument("-o", "--output", required=True)
    args = ap.parse_args()
    # the code that runs: the commit when the run starts
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    folder = Path(args.city) / ENCODINGS / args.encoding
    names = (folder / "names.txt").read_text().split()
    database = unit(np.load(folder / "database.npy").astype(np.float32))
    positions = image_positions(args.city, names)
    qnames = (folder / "queries" / "names.txt").read_text().split()
    queries = unit(np.load(folder / "queries" / "database.npy").astype(np.float32))
    with open(args.queries, newline="") as f:
        table = {Path(r["file"]).name: row_position(r) for r in csv.DictReader(f)}
    qpos = np.array([table[n] for n in qnames])
    dist = np.hypot(*(qpos[:, None, :] - positions[None, :, :]).transpose(2, 0, 1))
    right = [set(np.flatnonzero(row <= RIGHT).tolist()) for row in dist]
    pool = encoded_others(load_encoder(folder), [Path(p) for p in args.others],
                          args.per_city, out)
    scale = jitter_scale(database, positions)
    print(f"city: {len(database)} views, {len(queries)} queries, {len(pool)} other views, "
          f"jitter {scale:.4g} a dimension", flush=True)
    results = []
    for size in (int(s) for s in args.sizes.split(",")):
        rows = np.concatenate([database, distractors(pool, size - len(database), scale)])
        real = np.concatenate([database, pool])
        for name, factory, dims, params in indexes(len(rows)):
            if factory != "Flat" and size <= len(database):
                continue  # the city alone: a flat scan is the index
            if args.indexes and args.indexes not in name:
                continue
            faiss.omp_set_num_threads(2)
            t = time.perf_counter()
            index = faiss.index_factory(cut(rows[:1], dims).shape[1], factory,
                                        faiss.METRIC_INNER_PRODUCT)
            if not index.is_trained:
                index.train(cut(real, dims))
            for start in range(0, len(rows), 50_000):
                index.add(cut(rows[start:start + 50_000], dims))
            built = time.perf_counter() - t
            memory = len(faiss.serialize_index(index))  # in memory (not the refine's rows)
            for key, value in params.items():
                if key != "refine":
                    faiss.ParameterSpace().set_index_parameter(index, key, value)
            if "refine" in params:
                index, dims = Refined(index, rows, dims, params["refine"]), 0
            r = measure(index, name, cut(queries, dims), right, len(rows), built, memory)
            results.append(r)
            print(json.dumps(r), flush=True)
            del index
        del rows
    command = "python experiments/" + " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])
    lines = [f"Measured by `{command}` at commit {commit}, "
             f"{time.strftime('%Y-%m-%d')}: {len(database)} views of the city and "
             f"{len(queries)} of its query photos (right within {RIGHT:g} m), distractors "
             f"from {len(pool)} views of other cities and their jittered copies; one query at "
             f"a time on one thread (median of {TIMED_QUERIES}).", "",
             "| views | index | recall@1 | recall@30 | query (ms) | memory per view | build |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['views']:,} | {r['index']} | {100 * r['recall@1']:.1f} | "
                     f"{100 * r['recall@30']:.1f} | {r['query_ms']:.2f} | "
                     f"{r['bytes_per_view']:,.0f} B | {r['build_s']:.0f} s |")
    atomic_write_text(out / "results.md", "\n".join(lines) + "\n")
    atomic_write_json(out / "results.json", {"command": command, "commit": commit,
                                             "jitter": scale, "results": results})
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
