"""Per-location classifiers, step by step in memory, and ``perloc train`` that stores them.

The steps are public functions that work in memory (research code calls them
directly; :func:`train` is the thin layer that writes them to a model folder):

1. :func:`perloc.learn.negatives.mine_negatives`  hard negatives by geotag
2. :func:`mine_positives`                        verified extra positives (BOW by default)
3. :func:`build_problems`                        one exemplar problem per database image
4. :func:`fit_classifiers`                       exemplar SVMs in chunks, on Dask
5. ``CALIBRATIONS[name]().fit(...)``             calibrations that learn (p-value tables)
6. :meth:`perloc.learn.model.Model.from_parts`   a model that scores queries

:func:`train` writes, each step skipped when its output is already there with
the same parameters (so an interrupted run resumes): ``negatives.npy``,
``positives.npz``, ``svm/part-*.npz``, the classifiers, the calibrations'
files, the encoding's essentials, then ``manifest.json`` last (a model folder
with a manifest is complete). Every chunk is computed with one BLAS thread and
the same chunk boundaries whatever the number of workers, so the result does
not depend on them.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from threadpoolctl import threadpool_limits

from perloc.errors import ConfigError, PerlocError
from perloc.features.encoding_folder import Encoding
from perloc.io import atomic_write_json, write_npy, write_npz, write_sparse
from perloc.layout import (
    BIASES,
    CLASSIFIERS,
    COEFFICIENTS,
    FEATURES,
    MANIFEST,
    MODELS,
    NEGATIVES,
    NORMS,
    POSITIVES,
    TRAIN_TIMINGS,
)
from perloc.learn.calibration import CALIBRATIONS, default_calibration
from perloc.learn.database import Database, load_database
from perloc.learn.model import (
    FORMAT,
    FORMAT_VERSION,
    Classifiers,
    carry_encoding,
    checksums,
    relative_path,
    versions,
)
from perloc.learn.negatives import (
    NegativeConfig,
    images_without_far_images,
    mine_negatives,
    radius_limit,
)
from perloc.learn.positives import (
    PositiveConfig,
    VerifiedPairs,
    candidate_pairs,
    graph_statistics,
    positives_from_graph,
    save_graph,
    verify_batch,
)
from perloc.learn.svm import ExemplarSVM, Problems, dual_coefficients, factor_norms, gram_factors
from perloc.locks import writing
from perloc.parallel import Runner, local_runner

_SVM = ExemplarSVM()


class TrainError(PerlocError):
    """Training that cannot start or continue."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything ``perloc train`` learns with; :meth:`validate` is the one check."""

    C1: float = _SVM.C1
    C2: float = _SVM.C2
    loss: str = _SVM.loss
    negatives: NegativeConfig = field(default_factory=NegativeConfig)
    positives: PositiveConfig = field(default_factory=PositiveConfig)
    use_positives: bool | None = None  # None: for BOW only, as in the thesis
    pvalue: bool = True
    pvalue_k: int = 1000
    pvalue_all: bool = False  # calibrate on all other images (the paper) instead of far ones
    calibration: str | None = None  # default at query time: pvalue for BOW, wnorm otherwise
    chunk: int = 256

    def svm(self) -> ExemplarSVM:
        return ExemplarSVM(self.C1, self.C2, loss=self.loss)

    def validate(self) -> TrainConfig:
        self.svm().validate()
        if self.calibration is not None and self.calibration not in CALIBRATIONS:
            raise ConfigError("calibration", self.calibration,
                              f"use one of {', '.join(CALIBRATIONS)}")
        if self.negatives.count < 1:
            raise ConfigError("negatives.count", self.negatives.count, "must be at least 1")
        if not self.negatives.radius > 0:
            raise ConfigError("negatives.radius", self.negatives.radius, "must be positive")
        if self.pvalue_k < 1:
            raise ConfigError("pvalue_k", self.pvalue_k, "must be at least 1")
        if self.chunk < 1:
            raise ConfigError("chunk", self.chunk, "must be at least 1")
        return self

    def default_calibration(self, sparse: bool) -> str:
        return self.calibration or default_calibration(sparse)

    def wants_positives(self, sparse: bool) -> bool:
        return self.use_positives if self.use_positives is not None else sparse


def _plain(matrix):
    """A dense matrix as a C-contiguous float32 ndarray (a memory map would be sent to the
    workers as a map of a file they may not see); sparse ones as they are."""
    return matrix if sp.issparse(matrix) else np.ascontiguousarray(matrix, dtype=np.float32)


def _stamp(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


# ---- work done on Dask workers (module-level functions, so they pickle) ----

def svm_chunk(matrix, examples: np.ndarray, labels: np.ndarray, C1: float, C2: float,
              loss: str) -> dict:
    """Train one chunk of problems: alpha, biases, norms (and dense w for dense matrices)."""
    with threadpool_limits(1):
        svm = ExemplarSVM(C1, C2, loss=loss).fit(matrix, Problems(examples, labels))
        coef = svm.alpha_ * labels  # alpha_i y_i
        if sp.issparse(matrix):
            norms = svm.norms_ if svm.norms_ is not None else \
                factor_norms(gram_factors(matrix, examples), coef)
            w = None
        else:  # dense: keep w itself, N x d is the compact form
            safe = np.where(examples >= 0, examples, 0)
            rows = np.asarray(matrix[safe.ravel()], np.float64).reshape(*examples.shape, -1)
            w = np.einsum("bnd,bn->bd", rows, coef)
            norms = np.linalg.norm(w, axis=1)
    return {"alpha": svm.alpha_.astype(np.float32), "bias": svm.bias_, "norms": norms,
            "w": None if w is None else w.astype(np.float32)}


# ---- the steps, in memory ----

def mine_positives(database: Database, config: PositiveConfig | None = None,
                   runner: Runner | None = None, progress: bool = False,
                   known: dict[tuple[str, str], int] | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(pairs (P, 2), verified match counts (P,)): the candidate pairs within the radius,
    matched and verified geometrically on the runner's workers. Turn them into each
    image's extra positives with :func:`perloc.learn.positives.positives_from_graph`.

    ``known``: counts by pair of image names from earlier calls on the same features with
    the same ``config`` (another encoding's candidates overlap most of these); its pairs
    are not verified again and the new ones are added to it. A pair's count depends on
    its two images only (``tests/learn/test_positives.py``)."""
    config = config or PositiveConfig()
    if database.dataset is None or not (database.dataset / FEATURES).is_file():
        where = database.dataset / FEATURES if database.dataset else "the dataset's features"
        raise TrainError(f"{where}: verified positives need the local features; run "
                         f"'perloc features {database.dataset}' or pass --no-positives")
    features = database.dataset / FEATURES
    pairs = candidate_pairs(database.matrix, database.positions, config)
    keys = [(database.names[a], database.names[b]) for a, b in pairs]
    todo = pairs if known is None else pairs[[k not in known for k in keys]]
    args = []
    for i in range(0, len(todo), 64):
        # each task carries the names of its own images only: with the whole list (26k
        # names, 2.8 MB pickled) in each of 2,513 tasks, the client held 7 GB at 8x8 blocks
        used, local = np.unique(todo[i:i + 64], return_inverse=True)
        args.append((str(features), [database.names[j] for j in used],
                     local.reshape(-1, 2), config))
    counts = []
    if args:
        runner, own = local_runner(runner)
        try:
            counts = runner.map(verify_batch, args, "verify positives", progress)
        finally:
            if own:
                runner.close()
    verified = np.concatenate(counts) if counts else np.zeros(0, np.int32)
    if known is None:
        return pairs, verified
    for (a, b), count in zip(todo, verified, strict=True):
        known[database.names[a], database.names[b]] = int(count)
    return pairs, np.array([known[k] for k in keys], np.int32)


def build_problems(n: int, negatives: np.ndarray, extra: list[list[int]] | None = None
                   ) -> Problems:
    """One exemplar problem per database image: the image itself (and its ``extra``
    positives) against its hard ``negatives`` (N x count, -1 pads)."""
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


def fit_classifiers(database: Database, problems: Problems, config: TrainConfig = TrainConfig(),
                    runner: Runner | None = None, progress: bool = False,
                    parts: Path | None = None, matrix_ref=None) -> Classifiers:
    """The exemplar SVMs of every problem, in chunks of ``config.chunk`` on the runner.

    With ``parts`` (a folder), each finished chunk is kept there and reused by the next
    call with the same parameters, so an interrupted run resumes.
    """
    svm = _fit_svm_chunks(database, problems, config, runner, progress, parts, matrix_ref)
    norms = np.maximum(svm["norms"], 1e-12)
    if "w" in svm:
        weights = (svm["w"] / norms[:, None].astype(np.float32)).astype(np.float32)
    else:
        weights = dual_coefficients(problems, svm["alpha"], len(database), norms)
    return Classifiers(weights, norms, svm["bias"].astype(np.float32))


def _fit_svm_chunks(database: Database, problems: Problems, config: TrainConfig,
                    runner: Runner | None, progress: bool, folder: Path | None,
                    matrix_ref) -> dict:
    config.svm().validate()
    n, chunk = len(database), config.chunk
    starts = list(range(0, n, chunk))
    parts: dict[int, dict] = {}
    if folder is not None:
        stamp = {"C1": config.C1, "C2": config.C2, "loss": config.loss, "chunk": config.chunk,
                 "problems": _stamp([problems.examples.tolist()]),
                 "encoding": database.checksum}
        stamp_path = folder / "params.json"
        if folder.is_dir() and (not stamp_path.is_file()
                                or json.loads(stamp_path.read_text()) != stamp):
            shutil.rmtree(folder)  # parts of another configuration: start over
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_json(stamp_path, stamp)
        for s in starts:
            p = folder / f"part-{s:08d}.npz"
            if p.is_file():
                with np.load(p, allow_pickle=False) as z:
                    parts[s] = {k: z[k] for k in z.files}
    todo = [s for s in starts if s not in parts]

    def save(i: int, result: dict) -> None:
        s = todo[i]
        arrays = {k: v for k, v in result.items() if v is not None}
        if folder is not None:
            write_npz(folder / f"part-{s:08d}.npz", **arrays)
        parts[s] = arrays

    runner, own = local_runner(runner)
    try:
        ref = matrix_ref if matrix_ref is not None else runner.scatter(_plain(database.matrix))
        args = [(ref, problems.examples[s:s + chunk], problems.labels[s:s + chunk],
                 config.C1, config.C2, config.loss) for s in todo]
        runner.map(svm_chunk, args, "svm", progress, on_result=save)
    finally:
        if own:
            runner.close()
    out = {k: np.concatenate([parts[s][k] for s in starts]) for k in ("alpha", "bias", "norms")}
    if "w" in parts[starts[0]]:
        out["w"] = np.concatenate([parts[s]["w"] for s in starts])
    return out


def fit_calibrations(classifiers: Classifiers, database: Database, config: TrainConfig,
                     runner: Runner | None = None, progress: bool = False) -> dict:
    """The calibrations that ``config`` asks for, trained (name -> calibration)."""
    runner, own = local_runner(runner)
    try:
        return {name: cal().fit(classifiers, database, config, runner, progress)
                for name, cal in CALIBRATIONS.items() if cal.wanted(config)}
    finally:
        if own:
            runner.close()


# ---- perloc train: the steps, stored ----

Selector = Callable[[Database, Problems, TrainConfig, Runner], tuple[TrainConfig, dict]]


def _stored_negatives(db: Database, out: Path, config: NegativeConfig, progress: bool
                      ) -> np.ndarray:
    path, stamp_path = out / NEGATIVES, out / "negatives.json"
    stamp = {"config": asdict(config), "encoding": db.checksum}
    if path.is_file() and stamp_path.is_file() and json.loads(stamp_path.read_text()) == stamp:
        return np.load(path)
    neg = mine_negatives(db.matrix, db.positions, config, progress=progress)
    write_npy(path, neg)
    atomic_write_json(stamp_path, stamp)
    return neg


def _check_negative_radius(db: Database, config: NegativeConfig) -> None:
    # a classifier without a negative is w = 0, b = 1: it scores every query above all the
    # others and tops every list (at 3x4 blocks and 200 m, 144 such images took recall@1
    # from 19.6 to 1.9)
    alone = images_without_far_images(db.positions, config.radius, config.block)
    if alone:
        limit = radius_limit(db.positions, 1)
        raise TrainError(f"{db.encoding.folder}: {alone} of {len(db)} database images have no "
                         f"image farther than {config.radius:g} m to learn from; use a "
                         f"--negative-radius below {limit:.0f} m")


def _stored_positives(db: Database, out: Path, config: PositiveConfig, runner: Runner,
                      progress: bool, verified: VerifiedPairs | None = None
                      ) -> tuple[list[list[int]], dict]:
    path, stamp_path = out / POSITIVES, out / "positives.json"
    stamp = {"config": config.to_json(), "encoding": db.checksum}
    if path.is_file() and stamp_path.is_file() and \
            json.loads(stamp_path.read_text())["stamp"] == stamp:
        with np.load(path) as z:
            pairs, matches = z["pairs"], z["matches"]
    else:
        pairs, matches = mine_positives(db, config, runner, progress,
                                        verified.known(config) if verified else None)
        save_graph(path, pairs, matches)
        atomic_write_json(stamp_path, {"stamp": stamp,
                                       "statistics": graph_statistics(len(db), pairs, matches,
                                                                      config)})
    stats = graph_statistics(len(db), pairs, matches, config)
    return positives_from_graph(len(db), pairs, matches, config), stats


def train(encoding: str | Path | Encoding, out: str | Path | None = None,
          config: TrainConfig = TrainConfig(), positions_csv: str | Path | None = None,
          scheduler: str | None = None, n_workers: int | None = None,
          select: Selector | None = None, progress: bool = True,
          verified: VerifiedPairs | None = None) -> Path:
    """Train one encoding's classifiers into a model folder (default
    ``DATASET/models/<encoding>``) and return it.

    ``select(database, problems, config, runner) -> (config, record)`` may choose the
    parameters first (``perloc train --tune``: :func:`perloc.evaluate.tune.grid_search`);
    its record goes into the manifest. ``verified``: the extra positives' pairs verified
    by earlier trainings on the same dataset (:class:`perloc.learn.positives.VerifiedPairs`),
    not verified again, and added to.
    """
    config.validate()
    db = load_database(encoding, positions_csv)
    out = Path(out) if out else db.encoding.dataset / MODELS / db.encoding.name
    with writing(out, "perloc train"):
        out.mkdir(parents=True, exist_ok=True)
        calibration = config.default_calibration(db.sparse)
        if not CALIBRATIONS[calibration].wanted(config):
            raise TrainError(f"--calibration {calibration} needs its tables (drop --no-"
                             f"{calibration})")
        _check_negative_radius(db, config.negatives)
        use_pos = config.wants_positives(db.sparse)
        timings: dict[str, float] = {}
        if not db.sparse:
            db.matrix = np.ascontiguousarray(db.matrix, dtype=np.float32)
        with Runner(scheduler, n_workers) as runner:
            t0 = time.perf_counter()
            negatives = _stored_negatives(db, out, config.negatives, progress)
            timings["negatives"] = time.perf_counter() - t0
            extra, graph = None, None
            if use_pos:
                t0 = time.perf_counter()
                extra, graph = _stored_positives(db, out, config.positives, runner, progress,
                                                 verified)
                timings["positives"] = time.perf_counter() - t0
            problems = build_problems(len(db), negatives, extra)
            tuning = None
            if select is not None:
                t0 = time.perf_counter()
                config, tuning = select(db, problems, config, runner)
                timings["tune"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            classifiers = fit_classifiers(db, problems, config, runner, progress, out / "svm")
            timings["svm"] = time.perf_counter() - t0
            files = [BIASES, NORMS, NEGATIVES]
            write_npy(out / BIASES, classifiers.biases)
            write_npy(out / NORMS, classifiers.norms)
            if classifiers.dual:
                write_sparse(out / COEFFICIENTS, classifiers.weights)
                files.append(COEFFICIENTS)
                (out / CLASSIFIERS).unlink(missing_ok=True)
            else:
                write_npy(out / CLASSIFIERS, classifiers.weights)
                files.append(CLASSIFIERS)
                (out / COEFFICIENTS).unlink(missing_ok=True)
            for name, cal in CALIBRATIONS.items():
                if not cal.files:
                    continue
                if cal.wanted(config):
                    t0 = time.perf_counter()
                    files += cal().fit(classifiers, db, config, runner, progress).save(out)
                    timings[name] = time.perf_counter() - t0
                else:
                    for f in cal.files:
                        (out / f).unlink(missing_ok=True)
        if use_pos:
            files.append(POSITIVES)
        storage = sum((out / f).stat().st_size for f in files if f not in (NEGATIVES, POSITIVES))
        files += carry_encoding(db, out)
        params = {**asdict(config), "calibration": calibration, "use_positives": bool(use_pos)}
        manifest = {
            "format": FORMAT, "version": FORMAT_VERSION, "versions": versions(),
            "parameters": params,
            "positions": relative_path(Path(positions_csv), out) if positions_csv else None,
            "encoding": {"path": relative_path(db.encoding.folder, out), "checksum": db.checksum,
                         "kind": db.kind, "images": len(db),
                         "dimension": int(db.matrix.shape[1])},
            "files": checksums(out, files),
            "bytes_per_image": storage / max(len(db), 1),
            "negatives": {"fewest": int((negatives >= 0).sum(axis=1).min()),
                          "images_with_fewer": int((negatives[:, -1] < 0).sum())},
            "positives": graph, "tuning": tuning,
        }
        # wall times apart from the manifest, whose digest is the model's identity (a
        # confidence map records it): the same training gives the same manifest bytes
        atomic_write_json(out / TRAIN_TIMINGS, {"timings_s": timings})
        atomic_write_json(out / MANIFEST, manifest)
        return out


def trained(model: str | Path, encoding: Encoding, config: TrainConfig) -> bool:
    """Whether ``model`` holds classifiers of this perloc's format trained on ``encoding``
    as it is now (its files' checksum) with ``config``."""
    try:
        manifest = json.loads((Path(model) / MANIFEST).read_text())
        done = manifest["parameters"]
        checksum = manifest["encoding"]["checksum"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    if manifest.get("version") != FORMAT_VERSION or checksum != encoding.checksum():
        return False
    wanted = json.loads(json.dumps(asdict(config)))  # tuples as the manifest's lists
    # the two a model resolves for its encoding's kind are compared as resolved
    wanted.pop("calibration"), wanted.pop("use_positives")
    if config.calibration is not None and done.get("calibration") != config.calibration:
        return False
    if config.use_positives is not None and done.get("use_positives") != config.use_positives:
        return False
    return all(done.get(k) == v for k, v in wanted.items())


def training_step(encoding: str | Path | Encoding, out: str | Path | None = None,
                  config: TrainConfig = TrainConfig(), progress: bool = True,
                  overwrite: bool = False, **kwargs) -> Path:
    """A pipeline's step (hloc's idiom): :func:`train` unless ``out`` already holds a model
    of the same encoding (by checksum) and settings; the model folder."""
    enc = Encoding.resolve(encoding) if not isinstance(encoding, Encoding) else encoding
    target = Path(out) if out else enc.dataset / MODELS / enc.name
    if not overwrite and trained(target, enc, config):
        return target
    return train(enc, target, config, progress=progress, **kwargs)


__all__ = ["TrainConfig", "TrainError", "build_problems", "fit_calibrations",
           "fit_classifiers", "mine_positives", "svm_chunk", "train", "trained",
           "training_step"]
