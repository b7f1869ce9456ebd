"""A build's record (``OUT/build.json`` of ``perloc build``) as a Markdown table for the
docs: what was checked, the share right, answered at the threshold, their precision, ECE,
and each step's time.

    python experiments/build_table.py OUT -o OUT/build.md
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import json
import sys
from pathlib import Path


def _row(what: str, c: dict) -> str:
    precision = "-" if c["precision"] is None else f"{100 * c['precision']:.1f}"
    return (f"| {what} | {c['photos']} | {100 * c['right']:.1f} | {100 * c['answered']:.1f} "
            f"| {precision} | {c['ece']:.3f} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("build")
    ap.add_argument("-o", "--output", required=True)
    args = ap.parse_args()
    record = json.loads((Path(args.build) / "build.json").read_text())
    c = record["check"]
    right = f"right within {c['right_radius']:g} {c['units']}"
    lines = [f"| photos | n | {right} | answered at the {100 * c['precision_target']:.0f}% "
             "threshold | their precision | ECE |", "|---|---|---|---|---|---|",
             _row("self-check: made from the images (another seed)", c)]
    if "queries" in c:
        lines.append(_row(f"labelled: {Path(c['queries']['what'].split('(')[-1][:-1]).name}",
                          c["queries"]))
    steps = ", ".join(f"{s['step']} {s['seconds']:.0f} s" for s in record["steps"])
    lines += ["", f"steps: {steps}", f"model: {record['model']} ({record['encoding']})"]
    Path(args.output).write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
