"""``perloc train``: per-location classifiers for every database image of an encoding.

Steps, each writing one output into the model folder and skipped when that
output is already there with the same parameters (so an interrupted run resumes):

1. ``negatives.npy``   hard negatives (:mod:`perloc.learn.negatives`)
2. ``positives.npz``   verified extra positives (:mod:`perloc.learn.positives`; BOW by default)
3. ``svm/part-*.npz``  exemplar SVMs in chunks of problems, on Dask (:mod:`perloc.learn.svm`)
4. ``classifiers.npy`` or ``coefficients.npz``, ``biases.npy``, ``norms.npy``
5. ``pvalue.npz``      the top-K negative scores of every classifier, on Dask
6. ``manifest.json``   written last: a model folder with a manifest is complete

Every chunk is computed with one BLAS thread and the same chunk boundaries
whatever the number of workers, so the result does not depend on them.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from tqdm import tqdm

from perloc.errors import PerlocError
from perloc.io import atomic_write_json, write_npy, write_npz, write_sparse
from perloc.learn.calibration import CALIBRATIONS, PValueCalibration, rank
from perloc.learn.database import Database, load_database, read_matrix, read_names
from perloc.learn.model import FORMAT, MANIFEST, checksums, relative_path, versions
from perloc.learn.negatives import NegativeConfig, far_mask, mine_negatives
from perloc.learn.positives import (
    PositiveConfig,
    candidate_pairs,
    graph_statistics,
    positives_from_graph,
    save_graph,
    verify_batch,
)
from perloc.learn.svm import LOSSES, ExemplarSVM, Problems, dual_coefficients, gram_factors
from perloc.learn.tune import DEFAULT_GRID_C1, DEFAULT_GRID_C2, recall_at_k

MODELS = "models"


class TrainError(PerlocError):
    """Training that cannot start or continue."""


@dataclass(frozen=True)
class TrainConfig:
    C1: float = 1.0
    C2: float = 0.1
    loss: str = "squared_hinge"
    negatives: NegativeConfig = field(default_factory=NegativeConfig)
    positives: PositiveConfig = field(default_factory=PositiveConfig)
    use_positives: bool | None = None  # None: for BOW only, as in the thesis
    pvalue: bool = True
    pvalue_k: int = 1000
    pvalue_all: bool = False  # calibrate on all other images (the paper) instead of far ones
    calibration: str | None = None  # default at query time: pvalue for BOW, wnorm otherwise
    chunk: int = 256

    def validate(self) -> None:
        if self.loss not in LOSSES:
            raise TrainError(f"--loss {self.loss}: use one of {', '.join(LOSSES)}")
        if not (self.C1 > 0 and self.C2 > 0):
            raise TrainError(f"--C1 {self.C1} --C2 {self.C2}: both must be positive")
        if self.calibration is not None and self.calibration not in CALIBRATIONS:
            raise TrainError(f"--calibration {self.calibration}: use one of "
                             f"{', '.join(CALIBRATIONS)}")
        if self.negatives.count < 1 or self.negatives.radius <= 0:
            raise TrainError("negatives: count must be >= 1 and radius > 0")


def _stamp(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _limit_threads():
    from threadpoolctl import threadpool_limits

    return threadpool_limits(1)


# ---- work done on Dask workers (module-level functions, so they pickle) ----

def svm_chunk(matrix, examples: np.ndarray, labels: np.ndarray, C1: float, C2: float,
              loss: str) -> dict:
    """Train one chunk of problems: alpha, biases, norms (and dense w for dense matrices)."""
    with _limit_threads():
        svm = ExemplarSVM(C1, C2, loss=loss).fit(matrix, Problems(examples, labels))
        coef = svm.alpha_ * labels  # alpha_i y_i
        if sp.issparse(matrix):
            z = gram_factors(matrix, examples)  # ||w||^2 = ||Z^T (alpha y)||^2
            norms = np.linalg.norm(np.einsum("bnr,bn->br", z, coef), axis=1)
            w = None
        else:  # dense: keep w itself, N x d is the compact form
            safe = np.where(examples >= 0, examples, 0)
            rows = np.asarray(matrix[safe.ravel()], np.float64).reshape(*examples.shape, -1)
            w = np.einsum("bnd,bn->bd", rows, coef)
            norms = np.linalg.norm(w, axis=1)
    return {"alpha": svm.alpha_.astype(np.float32), "bias": svm.bias_, "norms": norms,
            "w": None if w is None else w.astype(np.float32)}


def pvalue_chunk(matrix, xt, block, norms: np.ndarray, biases: np.ndarray,
                 positions: np.ndarray, rows: slice, k: int, radius: float | None) -> dict:
    """Top-k scores of classifiers ``rows`` on their negatives; ``block`` is W_B or A_B."""
    with _limit_threads():
        if sp.issparse(matrix):
            sim = matrix @ (xt @ block)  # X (X^T A_B) = (N, B)
            sim = sim.toarray() if sp.issparse(sim) else np.asarray(sim)
        else:
            sim = np.asarray(matrix, np.float32) @ np.asarray(block, np.float32).T
        raw = (sim * norms[rows] + biases[rows]).astype(np.float32).T  # (B, N)
        if radius is None:
            valid = np.ones(raw.shape, bool)
            valid[np.arange(raw.shape[0]), np.arange(rows.start, rows.stop)] = False
        else:
            valid = far_mask(positions, rows, radius)
        counts = valid.sum(axis=1)
        raw[~valid] = -np.inf
        kk = min(k, raw.shape[1])
        top = -np.partition(-raw, kk - 1, axis=1)[:, :kk]
        top = np.sort(top, axis=1)
        # too few negatives: repeat the lowest real score so that every row has k entries
        low = np.where(np.isfinite(top), top, np.inf).min(axis=1, keepdims=True)
        top = np.where(np.isfinite(top), top, np.where(np.isfinite(low), low, 0.0))
    return {"table": top.astype(np.float32), "counts": counts}


# ---- steps ----

def _problems(db: Database, negatives: np.ndarray, extra: list[list[int]] | None
              ) -> Problems:
    n = len(db)
    max_pos = 1 + max((len(e) for e in extra), default=0) if extra else 1
    width = max_pos + negatives.shape[1]
    examples = np.full((n, width), -1, np.int64)
    labels = np.zeros((n, width))
    examples[:, 0], labels[:, 0] = np.arange(n), 1.0
    if extra:
        for j, e in enumerate(extra):
            examples[j, 1:1 + len(e)], labels[j, 1:1 + len(e)] = e, 1.0
    examples[:, max_pos:] = negatives
    labels[:, max_pos:] = np.where(negatives >= 0, -1.0, 0.0)
    return Problems(examples, labels)


class _Runner:
    """Maps chunk functions over a Dask cluster, or in this process with ``n_workers=0``."""

    def __init__(self, scheduler: str | None, n_workers: int | None) -> None:
        self.inline = n_workers == 0 and not scheduler
        self.client = self.cluster = None
        if not self.inline:
            from perloc.features.extract import make_client

            self.client, self.cluster = make_client(scheduler, n_workers)

    def scatter(self, obj):
        return obj if self.inline else self.client.scatter(obj, broadcast=True)

    def map(self, fn, args_list: list[tuple], desc: str, progress: bool, on_result=None):
        bar = tqdm(total=len(args_list), desc=desc, unit="chunk", disable=not progress)
        results = [None] * len(args_list)
        if self.inline:
            for i, args in enumerate(args_list):
                results[i] = fn(*args)
                if on_result:
                    on_result(i, results[i])
                bar.update(1)
        else:
            from dask.distributed import as_completed

            futures = [self.client.submit(fn, *args, pure=False) for args in args_list]
            index = {f.key: i for i, f in enumerate(futures)}
            for future in as_completed(futures):
                i = index[future.key]
                results[i] = future.result()
                if on_result:
                    on_result(i, results[i])
                future.release()
                bar.update(1)
        bar.close()
        return results

    def close(self) -> None:
        if self.client is not None:
            from perloc.features.extract import close_client

            close_client(self.client, self.cluster)


def _step_negatives(db: Database, out: Path, config: NegativeConfig, progress: bool
                    ) -> np.ndarray:
    path, stamp_path = out / "negatives.npy", out / "negatives.json"
    stamp = {"config": asdict(config), "encoding": db.checksum}
    if path.is_file() and stamp_path.is_file() and json.loads(stamp_path.read_text()) == stamp:
        return np.load(path)
    neg = mine_negatives(db.matrix, db.positions, config, progress=progress)
    write_npy(path, neg)
    atomic_write_json(stamp_path, stamp)
    return neg


def _step_positives(db: Database, out: Path, config: PositiveConfig, runner: _Runner,
                    progress: bool) -> tuple[list[list[int]], dict]:
    from perloc.features.extract import FEATURES_FILE

    path, stamp_path = out / "positives.npz", out / "positives.json"
    stamp = {"config": config.to_json(), "encoding": db.checksum}
    if path.is_file() and stamp_path.is_file() and \
            json.loads(stamp_path.read_text())["stamp"] == stamp:
        with np.load(path) as z:
            pairs, matches = z["pairs"], z["matches"]
    else:
        features = db.dataset / FEATURES_FILE
        if not features.is_file():
            raise TrainError(f"{features}: verified positives need the local features; run "
                             f"'perloc features {db.dataset}' or pass --no-positives")
        pairs = candidate_pairs(db.matrix, db.positions, config)
        batches = [pairs[i:i + 64] for i in range(0, len(pairs), 64)]
        counts = runner.map(verify_batch, [(str(features), db.names, b, config)
                                           for b in batches], "verify positives", progress)
        matches = np.concatenate(counts) if counts else np.zeros(0, np.int32)
        save_graph(path, pairs, matches)
        atomic_write_json(stamp_path, {"stamp": stamp,
                                       "statistics": graph_statistics(len(db), pairs, matches,
                                                                      config)})
    stats = graph_statistics(len(db), pairs, matches, config)
    return positives_from_graph(len(db), pairs, matches, config), stats


def _step_svm(db: Database, problems: Problems, config: TrainConfig, folder: Path,
              runner: _Runner, matrix_ref, progress: bool, keep_parts: bool = True) -> dict:
    """Train all classifiers; returns alpha (N, width), bias, norms, and w for dense."""
    stamp = {"C1": config.C1, "C2": config.C2, "loss": config.loss, "chunk": config.chunk,
             "problems": _stamp([problems.examples.tolist()]), "encoding": db.checksum}
    stamp_path = folder / "params.json"
    if folder.is_dir() and (not stamp_path.is_file()
                            or json.loads(stamp_path.read_text()) != stamp):
        shutil.rmtree(folder)  # parts of another configuration: start over
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_json(stamp_path, stamp)
    n, chunk = len(db), config.chunk
    starts = list(range(0, n, chunk))
    parts: dict[int, dict] = {}
    todo = []
    for s in starts:
        p = folder / f"part-{s:08d}.npz"
        if p.is_file():
            with np.load(p, allow_pickle=False) as z:
                parts[s] = {k: z[k] for k in z.files}
        else:
            todo.append(s)

    def save(i: int, result: dict) -> None:
        s = todo[i]
        arrays = {k: v for k, v in result.items() if v is not None}
        if keep_parts:
            write_npz(folder / f"part-{s:08d}.npz", **arrays)
        parts[s] = arrays

    args = [(matrix_ref, problems.examples[s:s + chunk], problems.labels[s:s + chunk],
             config.C1, config.C2, config.loss) for s in todo]
    runner.map(svm_chunk, args, "svm", progress, on_result=save)
    out = {k: np.concatenate([parts[s][k] for s in starts])
           for k in ("alpha", "bias", "norms")}
    if "w" in parts[starts[0]]:
        out["w"] = np.concatenate([parts[s]["w"] for s in starts])
    return out


def _pvalue_tables(db: Database, weights, norms: np.ndarray, biases: np.ndarray,
                   config: TrainConfig, runner: _Runner, matrix_ref, xt_ref,
                   progress: bool) -> PValueCalibration:
    n = len(db)
    blocks = [slice(s, min(s + config.chunk, n)) for s in range(0, n, config.chunk)]
    radius = None if config.pvalue_all else config.negatives.radius
    args = [(matrix_ref, xt_ref, weights[:, b] if sp.issparse(weights) else weights[b],
             norms, biases, db.positions, b, config.pvalue_k, radius) for b in blocks]
    results = runner.map(pvalue_chunk, args, "p-value tables", progress)
    return PValueCalibration(config.pvalue_k).fit(
        np.concatenate([r["table"] for r in results]),
        np.concatenate([r["counts"] for r in results]))


def _classifiers(db: Database, problems: Problems, svm: dict):
    norms = np.maximum(svm["norms"], 1e-12)
    if "w" in svm:
        return (svm["w"] / norms[:, None].astype(np.float32)).astype(np.float32), norms
    return dual_coefficients(problems, svm["alpha"], len(db), norms), norms


def _score(db: Database, weights, norms, biases, queries, calibration: str,
           pvalue: PValueCalibration | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from perloc.learn.model import Model

    model = Model(Path("."), db, {"parameters": {"calibration": calibration}}, biases, norms,
                  classifiers=None if sp.issparse(weights) else weights,
                  coefficients=weights if sp.issparse(weights) else None, pvalue=pvalue)
    return model.scores(queries, calibration)


@dataclass(frozen=True)
class TuneQueries:
    matrix: np.ndarray | sp.csr_matrix
    positions: np.ndarray
    threshold: float = 20.0


def load_tune_queries(encoding: Path, positions_csv: Path, threshold: float = 20.0
                      ) -> TuneQueries:
    from perloc.learn.database import positions_from_csv

    folder = encoding / "queries"
    if not folder.is_dir():
        raise TrainError(f"{folder}: no encoded queries; run 'perloc encode "
                         f"{encoding.parent.parent} --queries FOLDER' first")
    matrix, names = read_matrix(folder), read_names(folder)
    table = positions_from_csv(positions_csv)
    by_base = {Path(k).name: v for k, v in table.items()}
    try:
        pos = np.array([table.get(n) or by_base[Path(n).name] for n in names], np.float64)
    except KeyError as exc:
        raise TrainError(f"{positions_csv}: no position for query {exc.args[0]!r}") from None
    return TuneQueries(matrix, pos, threshold)


def train(encoding: str | Path, out: str | Path | None = None,
          config: TrainConfig = TrainConfig(), positions_csv: str | Path | None = None,
          scheduler: str | None = None, n_workers: int | None = None,
          tune: TuneQueries | None = None, grid: tuple[tuple[float, ...], tuple[float, ...]]
          = (DEFAULT_GRID_C1, DEFAULT_GRID_C2), progress: bool = True) -> Path:
    """Train (and with ``tune``, first choose C1, C2 for) one encoding's classifiers."""
    config.validate()
    db = load_database(encoding, positions_csv)
    out = Path(out) if out else db.dataset / MODELS / db.encoding.name
    out.mkdir(parents=True, exist_ok=True)
    calibration = config.calibration or ("pvalue" if db.sparse else "wnorm")
    if calibration == "pvalue" and not config.pvalue:
        raise TrainError("--calibration pvalue needs the p-value tables (drop --no-pvalue)")
    use_pos = config.use_positives if config.use_positives is not None else db.sparse
    timings: dict[str, float] = {}
    if not db.sparse:
        db.matrix = np.ascontiguousarray(db.matrix, dtype=np.float32)
    runner = _Runner(scheduler, n_workers)
    try:
        t0 = time.perf_counter()
        negatives = _step_negatives(db, out, config.negatives, progress)
        timings["negatives"] = time.perf_counter() - t0
        extra, graph = None, None
        if use_pos:
            t0 = time.perf_counter()
            extra, graph = _step_positives(db, out, config.positives, runner, progress)
            timings["positives"] = time.perf_counter() - t0
        problems = _problems(db, negatives, extra)
        matrix_ref = runner.scatter(db.matrix)
        xt = sp.csr_matrix(db.matrix.T) if db.sparse else None
        xt_ref = runner.scatter(xt) if xt is not None else None
        tuning = None
        if tune is not None:
            t0 = time.perf_counter()
            config, tuning = _tune(db, problems, config, calibration, tune, grid, out, runner,
                                   matrix_ref, xt_ref, progress)
            timings["tune"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        svm = _step_svm(db, problems, config, out / "svm", runner, matrix_ref, progress)
        weights, norms = _classifiers(db, problems, svm)
        biases = svm["bias"].astype(np.float32)
        timings["svm"] = time.perf_counter() - t0
        files = ["biases.npy", "norms.npy", "negatives.npy"]
        write_npy(out / "biases.npy", biases)
        write_npy(out / "norms.npy", norms)
        if sp.issparse(weights):
            write_sparse(out / "coefficients.npz", weights)
            files.append("coefficients.npz")
            (out / "classifiers.npy").unlink(missing_ok=True)
        else:
            write_npy(out / "classifiers.npy", weights)
            files.append("classifiers.npy")
            (out / "coefficients.npz").unlink(missing_ok=True)
        if config.pvalue:
            t0 = time.perf_counter()
            cal = _pvalue_tables(db, weights, norms, biases, config, runner, matrix_ref, xt_ref,
                                 progress)
            write_npz(out / "pvalue.npz", table=cal.table_, counts=cal.counts_)
            timings["pvalue"] = time.perf_counter() - t0
            files.append("pvalue.npz")
        else:
            (out / "pvalue.npz").unlink(missing_ok=True)
        if use_pos:
            files.append("positives.npz")
    finally:
        runner.close()
    storage = sum((out / f).stat().st_size for f in files if f not in ("negatives.npy",
                                                                      "positives.npz"))
    params = {**asdict(config), "calibration": calibration, "use_positives": bool(use_pos)}
    manifest = {
        "format": FORMAT, "version": 1, "versions": versions(), "parameters": params,
        "positions": relative_path(Path(positions_csv), out) if positions_csv else None,
        "encoding": {"path": relative_path(db.encoding, out), "checksum": db.checksum,
                     "kind": db.kind, "images": len(db),
                     "dimension": int(db.matrix.shape[1])},
        "files": checksums(out, files), "timings_s": timings,
        "bytes_per_image": storage / max(len(db), 1),
        "positives": graph, "tuning": tuning,
    }
    atomic_write_json(out / MANIFEST, manifest)
    return out


def _tune(db, problems, config, calibration, tune: TuneQueries, grid, out, runner,
          matrix_ref, xt_ref, progress):
    """Train with every (C1, C2) of the grid; keep the best recall@1 on the held-out queries."""
    results = []
    best = None
    for c1 in grid[0]:
        for c2 in grid[1]:
            cfg = replace(config, C1=c1, C2=c2)
            svm = _step_svm(db, problems, cfg, out / "tune" / f"C1={c1:g},C2={c2:g}", runner,
                            matrix_ref, False, keep_parts=False)
            weights, norms = _classifiers(db, problems, svm)
            biases = svm["bias"].astype(np.float32)
            pv = None
            if calibration == "pvalue":
                pv = _pvalue_tables(db, weights, norms, biases, cfg, runner, matrix_ref, xt_ref,
                                    False)
            cal, raw, group = _score(db, weights, norms, biases, tune.matrix, calibration, pv)
            ranked = rank(cal, raw, group, 1)
            r1 = recall_at_k(ranked, db.positions, tune.positions, (1,), tune.threshold)[1]
            results.append({"C1": c1, "C2": c2, "recall@1": r1})
            if progress:
                print(f"tune: C1={c1:g} C2={c2:g} recall@1 {r1:.3f}")
            if best is None or r1 > best[0]:
                best = (r1, c1, c2)
    shutil.rmtree(out / "tune", ignore_errors=True)
    return (replace(config, C1=best[1], C2=best[2]),
            {"calibration": calibration, "grid": results, "C1": best[1], "C2": best[2],
             "queries": int(tune.matrix.shape[0]), "threshold_m": tune.threshold})


__all__ = ["TrainConfig", "TrainError", "TuneQueries", "load_tune_queries", "train"]
