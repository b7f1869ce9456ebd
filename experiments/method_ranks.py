"""Do the synthetic and the real worlds rank the methods alike? Spearman's rank correlation
of the methods' recall@1 between the benchmark's pooled synthetic test cities and each real
world of the same run (issue 36, item 5), with the methods where they disagree most.

    python experiments/method_ranks.py BENCHMARK_OUT [-o OUT.md]

Reads ``BENCHMARK_OUT/benchmark.csv`` (``perloc benchmark``); the methods compared are those
both worlds ran (an encoding's name differs between worlds only by its grid, which is
ignored). Writes a Markdown table with the command and commit.
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import csv
import re
import subprocess
import sys
from pathlib import Path

from scipy.stats import spearmanr


def method_key(name: str) -> str:
    """The method without its encoding's size (DENSEVLAD4096 and DENSEVLAD64 are one)."""
    return re.sub(r"(DENSEVLAD|DENSEFV)\d+", r"\1", name)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("benchmark")
    ap.add_argument("-o", "--output")
    args = ap.parse_args()
    with open(Path(args.benchmark) / "benchmark.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    worlds: dict[str, dict[str, float]] = {}
    for r in rows:
        worlds.setdefault(r["city"], {})[method_key(r["method"])] = float(r["recall@1"])
    synthetic = worlds.get("pooled")
    if synthetic is None:
        print(f"{args.benchmark}: no pooled synthetic cities in benchmark.csv", file=sys.stderr)
        return 2
    real = [w for w in worlds if w != "pooled" and not w.isdigit()]
    lines = ["| real world | methods | Spearman rho | p | best on synthetic | best on real | "
             "largest disagreement (synthetic rank, real rank) |", "|---|---|---|---|---|---|---|"]
    for world in real:
        common = sorted(set(synthetic) & set(worlds[world]))
        if len(common) < 3:
            continue
        a = [synthetic[m] for m in common]
        b = [worlds[world][m] for m in common]
        rho = spearmanr(a, b)
        rank_a = {m: i + 1 for i, m in enumerate(sorted(common, key=lambda m: -synthetic[m]))}
        rank_b = {m: i + 1 for i, m in enumerate(sorted(common, key=lambda m: -worlds[world][m]))}
        worst = max(common, key=lambda m: abs(rank_a[m] - rank_b[m]))
        lines.append(f"| {world} | {len(common)} | {rho.statistic:+.2f} | {rho.pvalue:.3f} | "
                     f"{min(common, key=rank_a.get)} | {min(common, key=rank_b.get)} | "
                     f"{worst} ({rank_a[worst]}, {rank_b[worst]}) |")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, cwd=Path(__file__).parent).stdout.strip()
    lines += ["", f"command: `python {' '.join(sys.argv)}`", f"commit: {commit}"]
    text = "\n".join(lines) + "\n"
    if args.output:
        Path(args.output).write_text(text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
