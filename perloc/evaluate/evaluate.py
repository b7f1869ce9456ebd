"""``perloc evaluate``: every method on one set of queries, in the layout of the thesis' tables.

For each model (one per encoding) the methods are: the raw descriptors, the
per-location classifiers without calibration, with w-norm and with p-value
calibration (when the model has the tables), and for dense encodings PCA
whitening and LDA with the calibrated LDA score. Outputs go to ``OUT/``:
``results.md``, ``results.csv``, ``ranks/<method>.csv`` (per-query first
correct rank and top matches) and ``recall.png``.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import scipy.sparse as sp
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from perloc.errors import PerlocError
from perloc.evaluate.baselines import LdaClassifiers, PcaWhitening, raw_similarities
from perloc.evaluate.confusers import ConfuserSuppression
from perloc.evaluate.contributions import contribution_figure, feature_contributions
from perloc.evaluate.recall import (
    DEFAULT_KS,
    MethodResult,
    best_per_panorama,
    correct_at,
    disagreements,
    evaluate_ranking,
    panorama_ids,
    recall_from_ranks,
    results_csv,
    results_markdown,
    slug,
    write_ranks,
)
from perloc.evaluate.stats import intervals_markdown
from perloc.evaluate.streets import default_streets, read_streets
from perloc.features.encoding_folder import QuerySet
from perloc.features.methods import BowImageEncoder
from perloc.features.sift import SiftConfig, extract
from perloc.features.store import FeatureStore
from perloc.io import atomic_write_json, atomic_write_text, write_sparse
from perloc.layout import CACHE, FEATURES, RANKS, RESULTS_CSV, RESULTS_INTERVALS, RESULTS_TABLE
from perloc.learn.calibration import CALIBRATIONS, rank
from perloc.learn.model import Model, load_model
from perloc.localize import LocalizeConfig, Localizer
from perloc.locks import writing


class EvaluateError(PerlocError):
    """Models or queries that cannot be evaluated."""


def _timed(fn):
    """Result of ``fn`` and its wall time in ms, on one BLAS thread (as the thesis reports)."""
    with threadpool_limits(1):
        t0 = time.perf_counter()
        out = fn()
        return out, (time.perf_counter() - t0) * 1000


@dataclass(frozen=True)
class EvaluateOptions:
    """What ``evaluate_models`` measures and draws."""

    ks: tuple[int, ...] = DEFAULT_KS
    threshold: float = 20.0  # metres (or frames) for a correct match
    lda: bool = True  # the LDA baseline (dense encodings)
    confusers: bool = True  # Knopp et al.'s confuser suppression (BOW)
    per_panorama: bool = False  # keep the best view of each panorama (Tokyo 24/7)
    streets: str | Path | None = None  # GeoJSON street lines drawn under the score maps
                                       # (None: the synthetic city's beside the queries)
    localize: bool = False  # a "+ verification" row per model and the localization report
    unknown: str | Path | None = None  # photos of places not in the database (CSV)
    # with localize: LocalizeConfig's settings to change (e.g. dense_candidates=0 for the
    # rootSIFT verification alone); the others are its defaults
    localize_settings: tuple[tuple[str, object], ...] = ()

    def validate(self) -> EvaluateOptions:
        ks = tuple(sorted(set(int(k) for k in self.ks)))
        if not ks or ks[0] < 1:
            raise EvaluateError(f"recall@K: K must be positive integers, got {self.ks}")
        if self.unknown is not None and not self.localize:
            raise EvaluateError("--unknown: unknown places are only scored with --localize")
        if self.unknown is not None and not Path(self.unknown).is_file():
            raise EvaluateError(f"{self.unknown}: no such file of unknown-place photos")
        return replace(self, ks=ks)

    @property
    def depth(self) -> int:
        """Length of the saved ranked lists; with one view per panorama kept, a deeper list
        still fills the first ranks."""
        return max(max(self.ks), 20) * (24 if self.per_panorama else 1)


def queries_of(model: Model, queries_csv: str | Path) -> QuerySet:
    """The encoded queries of the encoding a model was trained on, with their positions."""
    source = model.database.source
    if source is None:
        recorded = model.manifest.get("encoding", {}).get("path", "?")
        raise EvaluateError(f"{model.folder}: the encoding it was trained on ({recorded}, "
                            "relative to the model) is gone or changed, and the encoded "
                            "queries are read from there; retrain, or move the model back")
    return source.load_queries(queries_csv)


def _evaluate_model(folder: str | Path, queries_csv: Path, out: Path, options: EvaluateOptions,
                    streets: list, figures: list) -> list[MethodResult]:
    ks, threshold, depth = options.ks, options.threshold, options.depth
    model = load_model(folder)
    db = model.database
    name = db.name.upper()
    q = queries_of(model, queries_csv)
    qnames = q.names
    x = db.matrix
    raw_bytes = ((x.data.nbytes + x.indices.nbytes + x.indptr.nbytes) / len(db)
                 if sp.issparse(x) else x.shape[1] * 4)
    table_bytes = model.pvalue.table_.shape[1] * 4 + 8 if model.pvalue is not None else 0
    svm_bytes = model.manifest.get("bytes_per_image", float("nan")) - table_bytes
    if sp.issparse(x):
        svm_bytes += raw_bytes  # the dual form W = X A needs the database matrix too
    results: list[MethodResult] = []

    panorama = panorama_ids(db.dataset, db.names) if options.per_panorama else None

    def add(method: str, fn, nbytes: float) -> None:
        ranked, ms = _timed(fn)
        if panorama is not None:
            ranked = best_per_panorama(ranked, panorama)
        r = evaluate_ranking(method, ranked, db.positions, q.positions, ks, threshold)
        r.query_ms, r.bytes_per_image = ms / len(q.positions), nbytes
        results.append(r)
        write_ranks(out / RANKS / f"{slug(method)}.csv", qnames, db.names, r)

    def ranked_by(scores_fn):
        def run():
            s = scores_fn()
            return rank(s, s, None, depth)
        return run

    add(f"{name} raw", ranked_by(lambda: raw_similarities(x, q.matrix)), raw_bytes)
    for cal, kind in CALIBRATIONS.items():
        if cal not in model.calibrations:
            continue
        add(f"{name} {kind.label}", lambda cal=cal: model.query(q.matrix, depth, cal)[0],
            svm_bytes + (table_bytes if kind.files else 0))
    if sp.issparse(x) and options.confusers:
        cs = _confuser_suppression(model, out / CACHE)
        if cs is not None:
            add(f"{name} conf. supp.", ranked_by(lambda: raw_similarities(cs, q.matrix)),
                (cs.data.nbytes + cs.indices.nbytes + cs.indptr.nbytes) / len(db))
    if not sp.issparse(x):
        white = PcaWhitening().fit(np.asarray(x))
        wx = white.transform(x)
        add(f"{name} PCA whitening", ranked_by(lambda: white.transform(q.matrix) @ wx.T),
            x.shape[1] * 4)
        if options.lda:
            classifiers = LdaClassifiers().fit(np.asarray(x))
            add(f"{name} LDA", ranked_by(lambda: classifiers.scores(q.matrix)),
                x.shape[1] * 4 + 4)
    figures.extend(_model_figures(model, q, out, name, threshold, streets))
    figures.extend(_example_figure(model, results, q, out, name, threshold))
    return results


def _confuser_suppression(model, cache: Path) -> sp.csr_matrix | None:
    """The model's database after Knopp et al.'s suppression, "far" as in its negatives;
    None without the local features or a BOW encoder. Kept in ``cache`` for the next run."""
    db = model.database
    if db.dataset is None or not (db.dataset / FEATURES).is_file() \
            or not db.encoding.has_encoder:
        return None
    features = db.dataset / FEATURES
    suppression = ConfuserSuppression(radius=model.manifest["parameters"]["negatives"]["radius"])
    stamp = {"encoding": db.checksum, "parameters": asdict(suppression),
             "features": features.stat().st_mtime_ns}
    path = cache / f"confusers-{slug(db.name)}.npz"
    stamp_path = path.with_suffix(".json")
    if path.is_file() and stamp_path.is_file() and json.loads(stamp_path.read_text()) == stamp:
        return sp.load_npz(path).tocsr()
    image_encoder = db.encoding.encoder()
    if not isinstance(image_encoder, BowImageEncoder):
        return None
    encoder = image_encoder.bow_
    words, keypoints = [], []
    with FeatureStore(features) as store, tqdm(db.names, desc="confuser suppression",
                                               unit="image", leave=False) as names:
        for name in names:
            kp, desc = store.get(name)
            words.append(encoder.vocabulary.assign(desc))
            keypoints.append(kp)
    matrix = suppression.fit(encoder, words, keypoints, db.matrix, db.positions).matrix_
    write_sparse(path, matrix)
    atomic_write_json(stamp_path, stamp)
    return matrix


def _example_figure(model, results: list[MethodResult], q: QuerySet, out: Path, name: str,
                    threshold: float) -> list[tuple[Path, str]]:
    """Queries where the raw descriptor and the model's calibrated classifiers disagree."""
    from perloc.evaluate.figures import ExampleRow, example_queries

    db = model.database
    by_method = {r.method: r for r in results}
    base = by_method.get(f"{name} raw")
    ours = by_method.get(f"{name} {CALIBRATIONS[model.default_calibration].label}")
    if base is None or ours is None or q.folder is None or db.dataset is None:
        return []
    qfolder, qnames = q.folder, q.names

    def read(path: Path):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:  # the images are not where the encodings say: no figure
            raise FileNotFoundError(path)
        return image

    shown = [r for r in (base, by_method.get(f"{name} conf. supp."), ours) if r is not None]
    rows = []
    try:
        for qi, what in disagreements(base, ours):
            matches = {}
            for r in shown:
                top = r.ranked[qi, :3]
                ok = correct_at(top[None], db.positions, q.positions[qi:qi + 1], threshold)[0]
                matches[r.method] = [(read(db.dataset / db.names[j]), bool(c))
                                     for j, c in zip(top, ok, strict=True) if j >= 0]
            rows.append(ExampleRow(read(qfolder / qnames[qi]), f"query {qi}\n{what}", matches))
    except FileNotFoundError:
        return []
    if not rows:
        return []
    path = example_queries(rows, out / f"examples-{slug(name)}.png")
    methods = ", ".join(r.method for r in shown)
    return [(path, f"{name}: example queries and the top 3 of {methods}, "
                   "framed green when within the distance threshold, else red; first the "
                   "queries only the calibrated classifiers find at rank 1 (thesis figs. "
                   "5.9-5.11).")]


def _model_figures(model, q, out: Path, name: str, threshold: float, streets: list | None
                   ) -> list[tuple[Path, str]]:
    """The calibration of one database image and the score map of one query."""
    from perloc.evaluate.figures import calibration_functions, score_map

    db = model.database
    made = []
    shown = model.default_calibration  # the map shows what the examples and the table rank by
    cal, raw, group = model.scores(q.matrix, shown)
    top = rank(cal, raw, group, 4)
    ok = correct_at(top, db.positions, q.positions, threshold)
    qi = int(np.argmax(ok[:, 0])) if ok[:, 0].any() else 0  # a query found at rank 1
    made.append((score_map(db.positions, cal[qi], q.positions[qi], top[qi], ok[qi],
                           out / f"map-{slug(name)}.png", f"{name}: query {qi}", streets,
                           label=CALIBRATIONS[shown].score_label),
                 f"{name}: {CALIBRATIONS[shown].score_label} of every database image for "
                 f"query {qi} over the map (metres from the query); its top 4 framed green "
                 "(correct) or red (thesis fig. 1.2)."))
    if model.coefficients is not None:
        made += _contribution_figures(model, q, out, name, qi, int(top[qi, 0]))
    if model.pvalue is not None:
        j = int(top[qi, 0])
        others = [i for i in range(len(q.positions)) if i != qi][:2]
        marks = [(f"query {i}", float(raw[i, j])) for i in [qi, *others]]
        made.append((calibration_functions(model.pvalue.table_, model.pvalue.counts_, raw, j,
                                           marks, out / f"calibration-{slug(name)}.png",
                                           f"{name}: database image {j}"),
                     f"{name}: the p-value calibration of database image {j} with the raw "
                     "scores of three queries (thesis figs. 4.1, 5.5)."))
    return made


def _contribution_figures(model, q, out: Path, name: str, qi: int, j: int
                          ) -> list[tuple[Path, str]]:
    """Feature contributions to classifier j on the database image and on query qi."""


    db = model.database
    if q.folder is None or db.dataset is None or not db.encoding.has_encoder:
        return []
    image_encoder = db.encoding.encoder()
    encoder = image_encoder.bow_
    query_image = cv2.imread(str(q.folder / q.names[qi]), cv2.IMREAD_COLOR)
    db_image = cv2.imread(str(db.dataset / db.names[j]), cv2.IMREAD_COLOR)
    features = db.dataset / FEATURES
    if query_image is None or db_image is None or not features.is_file():
        return []  # the images are not where the encodings say: no figure, not an error
    w = np.asarray((db.matrix.T @ model.coefficients[:, j]).todense()).ravel()
    with FeatureStore(features) as store:
        db_kp, db_desc = store.get(db.names[j])
    q_kp, q_desc = extract(query_image, SiftConfig.from_json(image_encoder.sift_ or {}))
    panels = [(db_image, db_kp, feature_contributions(encoder, db_desc, w),
               f"database image {j}"),
              (query_image, q_kp, feature_contributions(encoder, q_desc, w), f"query {qi}")]
    path = contribution_figure(panels, out / f"contributions-{slug(name)}.png")
    return [(path, f"{name}: contribution of each local feature to the classifier of database "
                   f"image {j}, on that image and on query {qi}; green positive, red negative, "
                   "area proportional to the contribution (thesis fig. 5.5).")]


def evaluate_models(models: list[str | Path], queries_csv: str | Path, out: str | Path,
                    options: EvaluateOptions = EvaluateOptions()) -> list[MethodResult]:
    """Evaluate every method of every model; write the table, per-query ranks and figures.

    ``options.streets``: a GeoJSON file of street lines drawn under the score maps; by
    default the synthetic city's ``streets.geojson`` beside the query list, if it is there."""
    from perloc.evaluate.report import write_report

    out = Path(out)
    options = options.validate()
    with writing(out, "perloc evaluate"):
        streets_file = options.streets or default_streets(Path(queries_csv))
        streets = list(read_streets(streets_file)) if streets_file else []
        results: list[MethodResult] = []
        figures: list[tuple[Path, str]] = []
        for folder in models:
            results += _evaluate_model(folder, Path(queries_csv), out, options, streets, figures)
        if not results:
            raise EvaluateError("no model to evaluate")
        summaries = [localize_model(folder, queries_csv, out, options, len(models) > 1)
                     for folder in models] if options.localize else []
        verified = [verified_result(s, results[0].unanswerable, options.ks) for s in summaries]
        for r in verified:  # their first ranks too, for paired tests (perloc benchmark)
            write_ranks(out / RANKS / f"{slug(r.method)}.csv", _query_files(queries_csv),
                        [], replace(r, ranked=np.zeros((len(r.first_rank), 0), np.int64)),
                        keep=0)
        results += verified
        atomic_write_text(out / RESULTS_TABLE, results_markdown(results, options.ks))
        atomic_write_text(out / RESULTS_CSV, results_csv(results, options.ks))
        atomic_write_text(out / RESULTS_INTERVALS, intervals_markdown(results, options.ks))
        write_report(results, out, ks=options.ks, extra_figures=figures, localization=summaries)
        return results


def localize_model(folder: str | Path, queries_csv: str | Path, out: Path,
                   options: EvaluateOptions, several: bool) -> dict:
    """``perloc localize`` on the queries with one model (its confidence map, if fitted)."""
    from perloc.evaluate.localization import evaluate_localization

    loc = Localizer(folder, replace(LocalizeConfig(), correct_radius=options.threshold,
                                    **dict(options.localize_settings)))
    where = out / Path(folder).name if several else out
    return evaluate_localization(loc, queries_csv, where, unknown_csv=options.unknown,
                                 ks=options.ks, n_workers=None)


def _query_files(queries_csv: str | Path) -> list[str]:
    with open(queries_csv, newline="") as f:
        return [r["file"] for r in csv.DictReader(f)]


def verified_result(summary: dict, unanswerable: int, ks) -> MethodResult:
    """The "+ verification" row of the results table, from a localization summary."""
    first = np.asarray(summary["first_rank_after"])
    return MethodResult(summary["method"], recall_from_ranks(first, ks), first, unanswerable)
