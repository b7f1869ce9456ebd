"""Issue 24's targets read off a finished ``perloc benchmark`` folder: the localization's
recall@1 after verification against raw sparse FV128 of the same queries (ratio, paired
difference, exact McNemar), by condition; the raw dense encoder against FV128; the
answered share and precision at the 95%-precision threshold per city.

    python experiments/benchmark_targets.py BENCHMARK_OUT [-o targets.md]
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("benchmark")
    ap.add_argument("-o", "--output")
    args = ap.parse_args()
    out = Path(args.benchmark)
    lines = []
    for city in sorted(out.glob("city*")):
        eval_dir = city / "evaluation"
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
