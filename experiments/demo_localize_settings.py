"""``perloc localize`` settings on a ``make demo`` city, each with its own confidence map.

For each setting (``KEY=VALUE`` changes of LocalizeConfig, comma-separated; ``default``:
none) the demo's FV128 model is copied to ``OUT/<setting>/model``, its confidence map is
fitted on the demo's tuning photos with that setting, and the demo's queries and
unknown-place photos are localized (``OUT/<setting>/localization/``). Reported per
setting: recall@1 before and after verification (by condition too), the answered share
and its precision at the map's 95% threshold, ECE, unknown places rejected, the CPU
seconds of the fit and the localization (in one process), and the
verified recall@1's paired difference to the first setting (exact McNemar).

    python experiments/demo_localize_settings.py DEMO_DIR default dense_refine=3 -o OUT
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from perloc.evaluate.localization import evaluate_localization
from perloc.evaluate.stats import compare
from perloc.io import atomic_write_json, atomic_write_text
from perloc.localize import LocalizeConfig, Localizer
from perloc.localize.batch import fit_confidence, read_query_table
from perloc.localize.confidence import CONFIDENCE_FILE


def changes_of(setting: str) -> dict:
    if setting == "default":
        return {}
    return {k: int(v) for k, v in (part.split("=") for part in setting.split(","))}


def run_setting(demo: Path, setting: str, out: Path) -> dict:
    model = out / "model"
    if not model.is_dir():
        shutil.copytree(demo / "dataset" / "models" / "fv128", model)
        (model / CONFIDENCE_FILE).unlink(missing_ok=True)
    config = LocalizeConfig(**changes_of(setting))
    t = time.process_time()
    fit_confidence(Localizer(model, config, dataset=demo / "dataset", confidence=False),
                   demo / "city" / "tuning.csv", n_workers=0)
    fit_seconds = time.process_time() - t
    t = time.process_time()
    summary = evaluate_localization(Localizer(model, config, dataset=demo / "dataset"),
                                    demo / "city" / "queries.csv", out,
                                    unknown_csv=demo / "city" / "unknown.csv", n_workers=0,
                                    progress=False, examples=0)
    return {"summary": summary, "fit_cpu_seconds": fit_seconds,
            "localize_cpu_seconds": time.process_time() - t}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("demo", type=Path, help="a make demo folder (city/, dataset/)")
    ap.add_argument("settings", nargs="+", help="'default' or KEY=VALUE[,KEY=VALUE]")
    ap.add_argument("-o", "--output", type=Path, required=True)
    args = ap.parse_args(argv)
    # the commit at the start: the code that runs, whatever lands while it runs
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, cwd=Path(__file__).parent).stdout.strip()
    conditions = np.array([r.get("condition", "") for r in
                           read_query_table(args.demo / "city" / "queries.csv")])
    results, rights = {}, {}
    for setting in args.settings:
        print(f"setting {setting}", file=sys.stderr, flush=True)
        results[setting] = run_setting(args.demo, setting, args.output / setting.replace(
            ",", "_").replace("=", "-"))
        rights[setting] = np.array(results[setting]["summary"]["first_rank_after"]) == 1
    command = "python experiments/demo_localize_settings.py " + " ".join(argv or sys.argv[1:])
    names = sorted(set(conditions))
    lines = [f"The demo city's localization by setting, each with its map fitted on the "
             f"demo's tuning photos; `{command}`, commit {commit}, {time.strftime('%Y-%m-%d')}",
             "", "| setting | r@1 before | r@1 after | " + " | ".join(f"{c} after" for c in names)
             + " | answered at 95% | its precision | ECE | unknown rejected | CPU s (fit, "
             "localize) | vs first [95% CI], McNemar p |",
             "|---" * (9 + len(names)) + "|"]
    first = args.settings[0]
    for setting, r in results.items():
        s, right = r["summary"], rights[setting]
        by = " | ".join(f"{100 * right[conditions == c].mean():.1f}" for c in names)
        vs = "–"
        if setting != first:
            c = compare(right, rights[first])
            vs = (f"{100 * c.difference:+.1f} [{100 * c.low:+.1f}, {100 * c.high:+.1f}], "
                  f"{c.test.p_value:.3f}")
        lines.append(f"| {setting} | {100 * s['recall_before'][1]:.1f} | "
                     f"{100 * right.mean():.1f} | {by} | {100 * s['answered']['share']:.1f}% | "
                     f"{100 * s['answered']['precision']:.1f}% | {s['ece']:.3f} | "
                     f"{100 * s['unknown_places']['answered_unknown']:.1f}% | "
                     f"{r['fit_cpu_seconds']:.0f}, {r['localize_cpu_seconds']:.0f} | {vs} |")
    atomic_write_text(args.output / "results.md", "\n".join(lines) + "\n")
    atomic_write_json(args.output / "results.json", {"command": command, "commit": commit,
                                                     "results": results})
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
