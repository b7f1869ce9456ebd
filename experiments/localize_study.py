"""How good ``perloc localize`` is on synthetic cities, with enough queries to tell.

For each seed a city of ``--blocks`` blocks is built, served and crawled as in ``make
demo`` (:func:`perloc.pipeline.demo.run_demo`, the demo's views and zoom), with ``--queries``
query photos. Then, for the FV128 encoding only: features, encoding, the per-location
classifiers (the demo's settings), ``evaluate_models`` on the queries (raw FV128 and
the calibrations) and :func:`perloc.pipeline.demo.run_localization`: the confidence map is
fitted on tuning photos of the same city (another random stream, as many as the
queries, never the reported ones) and the reported queries are localized, with
photos of another city mixed in as unknown places.

The numbers are checked against the targets of ``perloc localize``:

- recall@1 after verification >= 1.5x the raw FV128 recall@1;
- median position error <= 1.5 m and median heading error <= 3 deg of the right
  answers with a pose;
- AUC-PR of the perloc probability above every confidence baseline's;
- ECE of the probability <= 0.05;
- >= 90% of the unknown-place photos answered "unknown".

Writes ``OUT/localize_study.md`` (the combined table, then each city's tables) and
``OUT/localize_study.json``; each city's folders are ``OUT/seed<S>/{city,dataset,
evaluation}``. Rerunning reuses what is done (the crawl, features, encoding, model, rendered
photos and, when nothing it depends on changed, the confidence map and the
localization), so it is cheap; ``--force`` refits the map and localizes again (after a
change to perloc's localization code). Seed 0 can start from a copy of a ``make demo``
folder (``--demo-source``, default ``demo_output``): its query photos are a prefix of the
same random stream, so all are rendered again and the first ones are the same photos.

    python experiments/localize_study.py [--out experiments/.work/localize_study] [--seeds 0,1]
        [--queries 480] [--blocks 2x2]
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import csv
import json
import math
import shutil
import subprocess
import time
import traceback
from pathlib import Path

import numpy as np

ENCODING = "fv128"
TARGETS = {  # what "met" means, as the report states it
    "ratio": ">= 1.5x",
    "position": "<= 1.5 m",
    "heading": "<= 3 deg",
    "auc": "> every baseline",
    "ece": "<= 0.05",
    "unknown": ">= 90%",
}


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _count(path: Path) -> int:
    return len(_rows(path)) if path.is_file() else -1


def _k(d: dict, k: int):
    """A recall@k entry of a dict whose keys are ints, or strings after JSON."""
    return d[k] if k in d else d[str(k)]


def _remove(*paths: Path) -> None:
    for p in paths:
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


# --- preparing one city ----------------------------------------------------------------


def copy_demo(source: Path, run_dir: Path, city_config) -> bool:
    """Start ``run_dir`` from a copy of a demo folder of the same city; whether it did."""
    from perloc.sim.build import load_city

    if run_dir.exists() or not (source / "city" / "city.json").is_file() \
            or not (source / "dataset").is_dir():
        return False
    city, _ = load_city(source / "city")
    if city.config != city_config:
        log(f"{source}: another city (seed {city.config.seed}, blocks {city.config.blocks}) "
            f"than seed {city_config.seed}, blocks {city_config.blocks}; not copied")
        return False
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    log(f"copying {source} -> {run_dir} (cp -a)")
    subprocess.run(["cp", "-a", str(source), str(run_dir)], check=True)
    _remove(run_dir / "evaluation")  # the demo's tables (both encodings, its queries)
    return True


def invalidate_queries(run_dir: Path) -> None:
    """The reported queries changed: what was computed from them goes."""
    city_dir, dataset = run_dir / "city", run_dir / "dataset"
    for enc in (dataset / "encodings").glob("*"):
        _remove(enc / "queries")  # encoded queries of every encoding no longer match
    _remove(city_dir / "tuning.csv", city_dir / "tuning", city_dir / "unknown.csv",
            city_dir / "unknown")
    for model in (dataset / "models").glob("*"):
        _remove(model / "confidence.json")
    _remove(run_dir / "evaluation" / "localization")


def ensure_queries(run_dir: Path, city_config, n: int) -> None:
    """``city/queries.csv`` with ``n`` photos of the city's query stream (re-rendered, and
    everything derived from them dropped, when it holds another number)."""
    from perloc.sim.build import load_city, write_queries

    city_dir = run_dir / "city"
    csv_path = city_dir / "queries.csv"
    if not (city_dir / "city.json").is_file() or not csv_path.is_file():
        return  # run_demo builds the city with its queries
    have = _count(csv_path)
    if have == n:
        return
    city, _ = load_city(city_dir)
    if city.config != city_config:
        raise SystemExit(f"{city_dir}: holds another city ({city.config}), not {city_config}")
    old = _rows(csv_path)
    log(f"{csv_path}: {have} queries, rendering {n}")
    _remove(city_dir / "queries")
    # the width run_demo renders its queries at, so the first ones are the same photos
    write_queries(city, city_dir, n, query_pano_width=2048)
    new = _rows(csv_path)
    m = min(len(old), len(new))
    same = all(a == b for a, b in zip(old[:m], new[:m], strict=True))
    log(f"first {m} queries identical to the previous ones: {same}")
    invalidate_queries(run_dir)


def ensure_consistent(run_dir: Path, n: int) -> None:
    """Drop derived files that do not match ``n`` queries (an interrupted earlier run)."""
    from perloc.features.encoding_folder import Encoding
    from perloc.io import file_digest
    from perloc.layout import MODELS
    from perloc.localize.confidence import ConfidenceMap

    city_dir, dataset = run_dir / "city", run_dir / "dataset"
    enc = Encoding.of(dataset, ENCODING)
    if enc.has_queries and len(enc.query_names()) != n:
        log(f"{enc.queries_folder}: not {n} encoded queries; re-encoding")
        _remove(enc.queries_folder)
    tuning, unknown = city_dir / "tuning.csv", city_dir / "unknown.csv"
    if tuning.is_file() and _count(tuning) != n:
        log(f"{tuning}: not {n} photos; re-rendering")
        _remove(tuning, city_dir / "tuning")
    if unknown.is_file() and _count(unknown) != max(n // 3, 10):
        log(f"{unknown}: not {max(n // 3, 10)} photos; re-rendering")
        _remove(unknown, city_dir / "unknown")
    model = dataset / MODELS / ENCODING
    conf = model / "confidence.json"
    if conf.is_file():
        try:
            m = ConfidenceMap.load(conf)
            fitted = m.fitted_on
            ok = (tuning.is_file() and fitted.get("count") == n
                  and fitted.get("queries") == str(tuning.resolve())
                  and fitted.get("queries_checksum") == file_digest(tuning)
                  and fitted.get("model_checksum") == file_digest(model / "manifest.json"))
        except Exception as exc:  # noqa: BLE001 - an old or broken map is refitted
            log(f"{conf}: unreadable ({exc}); refitting")
            ok = False
        if not ok:
            log(f"{conf}: not fitted on this model's {n} tuning photos; refitting")
            _remove(conf)


# --- recognition and localization --------------------------------------------------------


def recognition(dataset: Path, queries_csv: Path) -> tuple[Path, list]:
    """Features, the FV128 encoding, its classifiers (the demo's settings: see
    ``perloc.pipeline.demo.run_recognition``) and ``evaluate_models`` on the queries."""
    from perloc.evaluate.evaluate import evaluate_models
    from perloc.evaluate.recall import results_markdown
    from perloc.features.encode import encode_dataset, encode_queries
    from perloc.features.encoding_folder import Encoding
    from perloc.features.extract import extract_features
    from perloc.features.images import list_images
    from perloc.features.methods import parse_method
    from perloc.layout import FEATURES, MODELS
    from perloc.learn.negatives import NegativeConfig
    from perloc.learn.train import TrainConfig, training_step

    root, names = list_images(dataset)
    log(f"features: {extract_features(root, names, dataset / FEATURES)}")
    # as run_recognition: 40 m negative radius, 50 hard negatives, no extra positives
    config = TrainConfig(negatives=NegativeConfig(radius=40.0, count=50), pvalue_k=300,
                         use_positives=False)
    method = parse_method(ENCODING)
    enc = Encoding.of(dataset, method.name)
    if not (enc.exists and enc.has_encoder):
        log(f"encoding {method.name}")
        encode_dataset(dataset, method, sample_images=600, per_image=150)
        enc = Encoding.of(dataset, method.name)
    if not enc.has_queries:
        log(f"encoding the queries with {method.name}")
        encode_queries(enc, queries_csv.parent / "queries")
    model = training_step(enc, dataset / MODELS / method.name, config)
    log(f"model: {model}")
    results = evaluate_models([model], queries_csv, dataset.parent / "evaluation")
    print(results_markdown(results), end="", flush=True)
    return model, results


def _cached_localization(model: Path, queries_csv: Path, out_eval: Path, n: int) -> dict | None:
    """The localization summary of an earlier run, if nothing it depends on changed."""
    from perloc.io import file_digest

    path = out_eval / "localization" / "summary.json"
    conf = model / "confidence.json"
    tuning = queries_csv.parent / "tuning.csv"
    unknown = queries_csv.parent / "unknown.csv"
    if not (path.is_file() and conf.is_file() and tuning.is_file() and unknown.is_file()):
        return None
    s = json.loads(path.read_text())
    fitted = s.get("confidence_fitted_on") or {}
    fresh = (s.get("count") == n and s.get("queries") == str(queries_csv)
             and fitted.get("queries") == str(tuning.resolve()) and fitted.get("count") == n
             and fitted.get("queries_checksum") == file_digest(tuning)
             and fitted.get("model_checksum") == file_digest(model / "manifest.json")
             and (s.get("unknown_places") or {}).get("count") == _count(unknown)
             and path.stat().st_mtime > max(conf.stat().st_mtime, queries_csv.stat().st_mtime,
                                            unknown.stat().st_mtime))
    return _canonical(s) if fresh else None


def _canonical(s: dict) -> dict:
    """A summary read back from JSON in the shape evaluate_localization returns: recall@K
    keys as ints in order, and the table columns in their order (the file sorts keys)."""
    for key in ("recall_before", "recall_after"):
        s[key] = {int(k): v for k, v in sorted(s[key].items(), key=lambda kv: int(kv[0]))}

    def ordered(row: dict, first: list[str]) -> dict:
        return {**{k: row[k] for k in first if k in row},
                **{k: v for k, v in row.items() if k not in first}}

    s["abstain"] = [ordered(r, ["confidence", "auc_pr", "auc_pr_low", "auc_pr_high"])
                    for r in s["abstain"]]
    columns = ["count", "recall_at_1_before", "recall_at_1_after", "answered", "median_m",
               "median_answered_m", "share_1m", "share_5m", "share_20m", "median_heading_deg"]
    s["by_condition"] = {c: ordered(v, columns) for c, v in s["by_condition"].items()}
    return s


def localization(dataset: Path, queries_csv: Path, model: Path, out_eval: Path, n: int,
                 force: bool, n_workers: int | None) -> dict:
    from perloc.evaluate.localization import summary_markdown
    from perloc.pipeline.demo import run_localization

    if force:  # after a change to perloc's localization: fit the map again, too
        _remove(model / "confidence.json")
    else:
        cached = _cached_localization(model, queries_csv, out_eval, n)
        if cached is not None:
            log(f"localization: reusing {out_eval / 'localization' / 'summary.json'}")
            print(summary_markdown(cached), end="", flush=True)
            return cached
    log("localization: tuning photos, confidence map, queries and unknown places")
    return run_localization(dataset, queries_csv, model, out_eval, n_workers=n_workers)


# --- the numbers ------------------------------------------------------------------------


def _finite(x) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def measure(seed: int, results: list, summary: dict, out_eval: Path, n: int) -> dict:
    """What the combined table shows for one city, with the targets met or not."""
    from perloc.evaluate.answers import bootstrap_interval
    from perloc.learn.calibration import CALIBRATIONS

    by_method = {r.method: r for r in results}
    name = ENCODING.upper()
    raw = by_method[f"{name} raw"]
    default_cal = load_default_calibration(out_eval)
    cal_label = f"{name} {CALIBRATIONS[default_cal].label}"
    calibrated = by_method.get(cal_label)

    after = float(_k(summary["recall_after"], 1))
    before = float(_k(summary["recall_before"], 1))
    count = int(summary["count"])
    # the bootstrap of a share over resampled queries depends only on how many were hits:
    # per-query resampling of the hit/miss outcomes of recall@1 after verification
    hits = int(round(after * count))
    outcomes = np.r_[np.ones(hits), np.zeros(count - hits)]
    after_lo, after_hi = bootstrap_interval(lambda y: float(y.mean()), outcomes, n=2000)

    answers_csv = out_eval / "localization" / "answers.csv"
    right_share = right_lo = right_hi = None
    if answers_csv.is_file():
        rows = _rows(answers_csv)
        right = np.array([int(r["right"]) for r in rows], np.float64)
        if len(right) == count:
            right_share = float(right.mean())
            right_lo, right_hi = bootstrap_interval(lambda y: float(y.mean()), right, n=2000)

    raw1 = float(raw.recall[1])
    ratio = after / raw1 if raw1 > 0 else float("inf")
    pose = summary["pose"]
    pos_m = _finite(pose.get("median_answered_m"))
    head_deg = _finite(pose.get("median_heading_deg"))
    table = {row["confidence"]: row for row in summary["abstain"]}
    ours = table["perloc probability"]
    baselines = [row for label, row in table.items() if label != "perloc probability"]
    best = max(baselines, key=lambda r: (_finite(r["auc_pr"]) or -1.0))
    ours_auc = _finite(ours["auc_pr"]) or 0.0
    auc_met = all(ours_auc > (_finite(r["auc_pr"]) or -1.0) for r in baselines)
    # stricter: the lower end of ours above the upper end of every baseline's interval
    auc_separated = all((_finite(ours["auc_pr_low"]) or 0.0) > (_finite(r["auc_pr_high"]) or 0.0)
                        for r in baselines)
    ece = _finite(summary.get("ece"))
    unknown = (summary.get("unknown_places") or {}).get("answered_unknown")
    unknown = _finite(unknown)
    return {
        "seed": seed,
        "queries": count,
        "raw_recall_at_1": raw1,
        "default_calibration": default_cal,
        "default_calibration_method": cal_label,
        "default_calibration_recall_at_1": (float(calibrated.recall[1])
                                            if calibrated is not None else None),
        "shortlist_recall_at_1": before,
        "verified_recall_at_1": after,
        "verified_recall_at_1_interval": [after_lo, after_hi],
        "right_answer_share": right_share,
        "right_answer_share_interval": [right_lo, right_hi],
        "ratio_to_raw": ratio,
        "ratio_met": ratio >= 1.5,
        "right_posed_share": float(pose.get("share_of_queries", 0.0)),
        "right_posed_count": int(pose.get("count", 0)),
        "median_position_error_m": pos_m,
        "position_met": pos_m is not None and pos_m <= 1.5,
        "median_heading_error_deg": head_deg,
        "heading_met": head_deg is not None and head_deg <= 3.0,
        "auc_pr": {r["confidence"]: [_finite(r["auc_pr"]), _finite(r["auc_pr_low"]),
                                     _finite(r["auc_pr_high"])] for r in summary["abstain"]},
        "best_baseline": best["confidence"],
        "auc_met": auc_met,
        "auc_intervals_separated": auc_separated,
        "ece": ece,
        "ece_met": ece is not None and ece <= 0.05,
        "answered_share": summary["answered"]["share"],
        "answered_precision": summary["answered"]["precision"],
        "unknown_answered_unknown": unknown,
        "unknown_count": (summary.get("unknown_places") or {}).get("count"),
        "unknown_met": unknown is not None and unknown >= 0.9,
    }


def load_default_calibration(out_eval: Path) -> str:
    from perloc.layout import MODELS
    from perloc.learn.model import load_model

    return load_model(out_eval.parent / "dataset" / MODELS / ENCODING).default_calibration


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f}%"


def _met(ok: bool) -> str:
    return "met" if ok else "not met"


def combined_markdown(rows: list[dict]) -> str:
    seeds = [f"seed {r['seed']} ({r['queries']} q.)" for r in rows]
    head = "| metric | target | " + " | ".join(seeds) + " | all seeds |"
    lines = [head, "|" + "---|" * (len(rows) + 3)]

    def line(metric, target, cells, flags=None):
        allc = "-" if flags is None else f"met in {sum(flags)}/{len(flags)}"
        lines.append(f"| {metric} | {target} | " + " | ".join(cells) + f" | {allc} |")

    line("raw FV128 recall@1", "-", [_pct(r["raw_recall_at_1"]) for r in rows])
    line("FV128 classifiers recall@1 (default calibration)", "-",
         [f"{_pct(r['default_calibration_recall_at_1'])} ({r['default_calibration']})"
          for r in rows])
    line("localize shortlist recall@1 (before verification)", "-",
         [_pct(r["shortlist_recall_at_1"]) for r in rows])
    line("recall@1 after verification [95% CI]", "-",
         [f"{_pct(r['verified_recall_at_1'])} [{_pct(r['verified_recall_at_1_interval'][0])}, "
          f"{_pct(r['verified_recall_at_1_interval'][1])}]" for r in rows])
    line("ratio after verification / raw FV128", TARGETS["ratio"],
         [f"{r['ratio_to_raw']:.2f}x ({_met(r['ratio_met'])})" for r in rows],
         [r["ratio_met"] for r in rows])
    line("answers within 20 m [95% CI]", "-",
         [f"{_pct(r['right_answer_share'])} [{_pct(r['right_answer_share_interval'][0])}, "
          f"{_pct(r['right_answer_share_interval'][1])}]" for r in rows])
    line("right answers with a pose (share of queries)", "-",
         [f"{_pct(r['right_posed_share'])} ({r['right_posed_count']})" for r in rows])

    def num(v, unit, digits=2):
        return "-" if v is None else f"{v:.{digits}f} {unit}"

    line("median position error, right posed answers", TARGETS["position"],
         [f"{num(r['median_position_error_m'], 'm')} ({_met(r['position_met'])})" for r in rows],
         [r["position_met"] for r in rows])
    line("median heading error, right posed answers", TARGETS["heading"],
         [f"{num(r['median_heading_error_deg'], 'deg')} ({_met(r['heading_met'])})"
          for r in rows], [r["heading_met"] for r in rows])

    def f(x):
        return "-" if x is None else f"{x:.3f}"

    def auc(r, label):
        v, lo, hi = r["auc_pr"][label]
        return f"{f(v)} [{f(lo)}, {f(hi)}]"

    line("AUC-PR of the perloc probability [95% CI]", TARGETS["auc"],
         [f"{auc(r, 'perloc probability')} ({_met(r['auc_met'])}"
          f"{', intervals apart' if r['auc_intervals_separated'] else ', intervals overlap'})"
          for r in rows], [r["auc_met"] for r in rows])
    line("AUC-PR of the best baseline [95% CI]", "-",
         [f"{auc(r, r['best_baseline'])} ({r['best_baseline']})" for r in rows])
    line("ECE of the probability (10 bins)", TARGETS["ece"],
         [f"{num(r['ece'], '', 3).strip()} ({_met(r['ece_met'])})" for r in rows],
         [r["ece_met"] for r in rows])
    line("answered (share of queries; precision)", "-",
         [f"{_pct(r['answered_share'])}; {_pct(r['answered_precision'])}" for r in rows])
    line("unknown-place photos answered unknown", TARGETS["unknown"],
         [f"{_pct(r['unknown_answered_unknown'])} of {r['unknown_count']} "
          f"({_met(r['unknown_met'])})" for r in rows], [r["unknown_met"] for r in rows])
    return "\n".join(lines) + "\n"


def _clean(obj):
    """JSON-safe: NaN and infinity as null, numpy scalars as numbers."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def code_version() -> dict:
    """The perloc commit the numbers come from, and whether perloc/ had local changes."""
    repo = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], check=True,
                                capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--",
                                "perloc"], check=True, capture_output=True,
                               text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "perloc_modified": None}
    return {"commit": commit, "perloc_modified": bool(dirty)}


def main() -> None:
    from perloc.evaluate.localization import summary_markdown
    from perloc.evaluate.recall import results_markdown
    from perloc.pipeline.demo import run_demo
    from perloc.sim.city import CityConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("experiments/.work/localize_study"))
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--queries", type=int, default=480)
    ap.add_argument("--blocks", default="2x2")
    ap.add_argument("--demo-source", default="demo_output",
                    help="a 'make demo' folder of seed 0 to start seed 0 from ('' : none)")
    ap.add_argument("--workers", type=int, default=None,
                    help="Dask workers of the localization (default: one per core)")
    ap.add_argument("--force", action="store_true",
                    help="refit the confidence map and localize again even if done (after a "
                         "change to perloc's localization code)")
    args = ap.parse_args()

    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    bx, by = (int(v) for v in args.blocks.lower().split("x"))
    n = args.queries
    out: Path = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    version = code_version()
    measured, details, failed = [], {}, {}

    def study(seed: int) -> None:
        t0 = time.time()
        city_config = CityConfig(seed=seed, blocks=(bx, by))
        run_dir = out / f"seed{seed}"
        log(f"=== seed {seed}: {run_dir}")
        if args.demo_source:
            copy_demo(Path(args.demo_source), run_dir, city_config)
        ensure_queries(run_dir, city_config, n)
        dataset = run_demo(run_dir, city_config, n_queries=n)
        queries_csv = run_dir / "city" / "queries.csv"
        if _count(queries_csv) != n:
            raise RuntimeError(f"{queries_csv}: {_count(queries_csv)} queries, not {n}")
        ensure_consistent(run_dir, n)
        model, results = recognition(dataset, queries_csv)
        out_eval = run_dir / "evaluation"
        summary = localization(dataset, queries_csv, model, out_eval, n, args.force,
                               args.workers)
        measured.append(measure(seed, results, summary, out_eval, n))
        details[seed] = {"results": {r.method: {"recall": r.recall, "query_ms": r.query_ms,
                                                "bytes_per_image": r.bytes_per_image}
                                     for r in results},
                         "results_markdown": results_markdown(results),
                         "localization": summary,
                         "localization_markdown": summary_markdown(summary),
                         "folder": str(run_dir)}
        log(f"seed {seed} done in {(time.time() - t0) / 60:.1f} min")

    for seed in seeds:
        try:
            study(seed)
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception:  # noqa: BLE001 - one city failing must not lose the others
            failed[seed] = traceback.format_exc()
            log(f"seed {seed} FAILED:\n{failed[seed]}")

    done = [s for s in seeds if s in details]
    table = combined_markdown(measured) if measured else "(no city finished)\n"
    md = [f"## perloc localize on {len(done)} synthetic cities ({bx}x{by} blocks, "
          f"{n} reported queries each)", "",
          "Confidence map fitted on as many tuning photos of the same city (another random "
          "stream); unknown places are photos of another city. Recall intervals: 95% "
          "percentile bootstrap over queries (2000 resamples); AUC-PR intervals from "
          "perloc.evaluate.localization (300 resamples). perloc commit "
          f"{(version['commit'] or '?')[:7]}"
          f"{' with local changes' if version['perloc_modified'] else ''}.", "", table]
    for seed, tb in failed.items():
        md += [f"Seed {seed} failed: `{tb.strip().splitlines()[-1]}` (traceback in the JSON).",
               ""]
    for seed in done:
        d = details[seed]
        md += [f"### Seed {seed}: every method (evaluate_models)", "", d["results_markdown"],
               d["localization_markdown"].replace("### Localization",
                                                  f"#### Seed {seed}: localization"), ""]
    text = "\n".join(md)
    (out / "localize_study.md").write_text(text)
    (out / "localize_study.json").write_text(json.dumps(_clean(
        {"queries": n, "blocks": [bx, by], "seeds": seeds, "targets": TARGETS,
         "code": version, "measured": measured, "details": details,
         "failed": failed}), indent=2,
        allow_nan=False))
    print("\n" + table, flush=True)
    log(f"wrote {out / 'localize_study.md'} and {out / 'localize_study.json'}")
    if failed:
        raise SystemExit(f"localize_study: seed(s) {', '.join(map(str, failed))} failed")


if __name__ == "__main__":
    from perloc.errors import PerlocError

    try:
        main()
    except PerlocError as exc:
        raise SystemExit(f"localize_study: {exc}") from None
