"""The benchmark's targets read off a finished ``perloc benchmark`` folder. First the
headline (issue 38): per test city and pooled over them, the localization's recall@1
after verification against raw sparse FV128 and the best raw descriptor of the same
queries (ratio, paired difference, exact McNemar), the share answered at the
95%-precision threshold and its precision; then the real worlds' rows of
``benchmark.csv``. Then per city (issue 24): the methods by condition.

    python experiments/benchmark_targets.py BENCHMARK_OUT [-o targets.md]
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from perloc.evaluate.recall import query_order, results_with_conditions
from perloc.evaluate.stats import compare, recall_intervals
from perloc.io import atomic_write_text
from perloc.pipeline.benchmark import verified_result


def _row(label: str, ranks: np.ndarray, base: np.ndarray | None, cond: np.ndarray) -> str:
    r1 = float(np.mean(ranks == 1))
    lo, hi = recall_intervals(ranks, (1,))[1]
    cells = [f"{100 * r1:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"]
    for c in ("night", "dusk", "morning"):
        m = cond == c
        cells.append(f"{100 * np.mean(ranks[m] == 1):.1f}" if m.any() else "-")
    if base is None:
        cells += ["", ""]
    else:
        cmp = compare(ranks == 1, base == 1)
        ratio = r1 / max(float(np.mean(base == 1)), 1e-9)
        cells += [f"{100 * cmp.difference:+.1f} [{100 * cmp.low:+.1f}, {100 * cmp.high:+.1f}], "
                  f"p = {cmp.test.p_value:.2g}", f"{ratio:.2f}x"]
    return f"| {label} | " + " | ".join(cells) + " |"


def _city(city: Path):
    """(ranks by method, conditions, the localization's ranks and summary) of a test city."""
    eval_dir = city / "evaluation"
    results, conditions = results_with_conditions(eval_dir, city / "city" / "queries.csv")
    summary = json.loads((eval_dir / "localization" / "summary.json").read_text())
    verified = verified_result(summary, query_order(eval_dir, results))
    return {r.method: r.first_rank for r in results}, np.asarray(conditions), \
        verified.first_rank, summary


def _headline_row(label: str, ranks: dict, localized: np.ndarray, answered: tuple) -> str:
    raw = {m: r for m, r in ranks.items() if m.endswith(" raw")}
    best = max(raw, key=lambda m: (np.mean(raw[m] == 1), m))
    fv = ranks["FV128 raw"]
    r1 = float(np.mean(localized == 1))
    lo, hi = recall_intervals(localized, (1,))[1]
    cells = [label, str(len(localized)), f"{100 * np.mean(fv == 1):.1f}",
             f"{best[:-4]} {100 * np.mean(raw[best] == 1):.1f}",
             f"{100 * r1:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"]
    for base in (fv, raw[best]):
        cmp = compare(localized == 1, base == 1)
        cells.append(f"{r1 / max(float(np.mean(base == 1)), 1e-9):.2f}x "
                     f"(p = {cmp.test.p_value:.2g})")
    share, precision, rejected = answered
    cells += [f"{100 * share:.1f}%", "-" if precision is None else f"{100 * precision:.1f}%",
              "-" if rejected is None else f"{100 * rejected:.1f}%"]
    return "| " + " | ".join(cells) + " |"


def headline(out: Path) -> list[str]:
    """The localization against raw FV128 and the best raw descriptor, per test city and
    pooled; the real worlds' rows of benchmark.csv."""
    cities = [c for c in sorted(out.glob("city*"))
              if (c / "evaluation" / "localization" / "summary.json").is_file()]
    lines = ["| world | queries | FV128 raw r@1 | best raw r@1 | localize r@1 [95% CI] | "
             "vs FV128 raw | vs best raw | answered at 95% | their precision | "
             "unknown places rejected |", "|---|---|---|---|---|---|---|---|---|---|"]
    pooled: dict[str, list] = {}
    localized_all, answered_n, right_n, unknown_n, rejected_n = [], 0.0, 0.0, 0.0, 0.0
    for city in cities:
        ranks, _, localized, summary = _city(city)
        a, u = summary["answered"], summary.get("unknown_places") or {}
        lines.append(_headline_row(city.name.replace("city", "city "), ranks, localized,
                                   (a["share"], a["precision"], u.get("answered_unknown"))))
        for m, r in ranks.items():
            pooled.setdefault(m, []).append(r)
        localized_all.append(localized)
        answered_n += a["share"] * len(localized)
        right_n += (a["precision"] or 0.0) * a["share"] * len(localized)
        unknown_n += u.get("count", 0)
        rejected_n += (u.get("answered_unknown") or 0.0) * u.get("count", 0)
    if len(cities) > 1:
        n = sum(len(x) for x in localized_all)
        lines.append(_headline_row(f"**pooled ({len(cities)} cities)**",
                                   {m: np.concatenate(r) for m, r in pooled.items()},
                                   np.concatenate(localized_all),
                                   (answered_n / n, right_n / answered_n if answered_n else None,
                                    rejected_n / unknown_n if unknown_n else None)))
    worlds = []
    csv_path = out / "benchmark.csv"
    if csv_path.is_file():
        with open(csv_path, newline="") as f:
            rows = [r for r in csv.DictReader(f)
                    if not r["city"].isdigit() and r["city"] != "pooled"]
        if rows:
            worlds = ["", "The real worlds (recall@1 [95% CI], `benchmark.csv`):", "",
                      "| world | method | recall@1 [95% CI] | vs its raw (McNemar p) |",
                      "|---|---|---|---|"]
            for r in rows:
                if r["method"].endswith(" raw") or "verification" in r["method"] \
                        or "w-norm" in r["method"] or "p-value" in r["method"]:
                    diff = "-"
                    if r.get("vs_raw_difference"):
                        diff = (f"{100 * float(r['vs_raw_difference']):+.1f} "
                                f"(p = {float(r['mcnemar_p']):.2g})")
                    worlds.append(f"| {r['city']} | {r['method']} | "
                                  f"{100 * float(r['recall@1']):.1f} "
                                  f"[{100 * float(r['recall@1_low']):.1f}, "
                                  f"{100 * float(r['recall@1_high']):.1f}] | {diff} |")
    return lines + worlds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("benchmark")
    ap.add_argument("-o", "--output")
    args = ap.parse_args()
    out = Path(args.benchmark)
    lines = headline(out) + [""]
    for city in sorted(out.glob("city*")):
        eval_dir = city / "evaluation"
        if not (eval_dir / "localization" / "summary.json").is_file():
            continue  # not run yet
        results, conditions = results_with_conditions(eval_dir, city / "city" / "queries.csv")
        cond = np.asarray(conditions)
        by = {r.method: r for r in results}
        base = by["FV128 raw"].first_rank
        lines += [f"## {city.name} ({len(base)} queries; right within 20 m)", "",
                  "| method | recall@1 [95% CI] | night | dusk | morning | vs FV128 raw "
                  "(McNemar) | ratio |", "|---|---|---|---|---|---|---|"]
        for name, r in by.items():
            if name.endswith(" raw") or "w-norm" in name:
                lines.append(_row(name, r.first_rank, None if name == "FV128 raw" else base,
                                  cond))
        summary = json.loads((eval_dir / "localization" / "summary.json").read_text())
        verified = verified_result(summary, query_order(eval_dir, results))
        lines.append(_row(f"{summary['method']} (localize)", verified.first_rank, base, cond))
        a, u = summary["answered"], summary.get("unknown_places") or {}
        prec = "-" if a["precision"] is None else f"{100 * a['precision']:.1f}%"
        rejected = u.get("answered_unknown")
        lines += ["", f"At the {100 * summary['precision_target']:.0f}%-precision threshold "
                  f"(map of the tuning city): {100 * a['share']:.1f}% of the queries answered, "
                  f"{prec} of them right; ECE {summary.get('ece', float('nan')):.3f}; "
                  f"unknown places rejected "
                  f"{'-' if rejected is None else f'{100 * rejected:.1f}%'}; right with a pose "
                  f"{100 * summary['pose']['share_of_queries']:.1f}%.", ""]
    text = "\n".join(lines) + "\n"
    if args.output:
        atomic_write_text(Path(args.output), text)
    print(text)


if __name__ == "__main__":
    main()
