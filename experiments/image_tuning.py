"""Which recipe of tuning photos made from a folder's own images (perloc.localize.image_tuning)
calibrates real photos: each recipe's map fitted on its photos, applied to labelled photos.

    python experiments/image_tuning.py BUILD/dataset/models/densevlad4096 NIGHT.csv \\
        --recipe base '{}' --recipe crop8 '{"crop": [0.8, 1.0]}' -o OUT

For each recipe: the share of its tuning photos right, and on the labelled photos the
share answered at the 95% threshold and the precision of those answers (the labelled
photos' answers are computed once). Writes OUT/results.md and results.json with the
command and commit. Choose on tuning photos (Gardens Point night_right 000-049), report on
others.
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np


def main() -> int:
    from perloc.localize import LocalizeConfig, Localizer
    from perloc.localize.batch import (
        localize_photos,
        panorama_exclusions,
        position_errors,
        read_query_table,
    )
    from perloc.localize.confidence import ConfidenceMap, evidence_vector
    from perloc.localize.image_tuning import ImageTuningConfig, make_image_tuning_photos

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model")
    ap.add_argument("labelled", help="CSV of labelled photos (file, x, y)")
    ap.add_argument("--recipe", nargs=2, action="append", metavar=("NAME", "JSON"),
                    required=True, help="ImageTuningConfig fields")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("-o", "--output", required=True)
    args = ap.parse_args()
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    loc = Localizer(args.model, LocalizeConfig(), confidence=False)

    def answers(table: Path, exclude: bool):
        rows = read_query_table(table)
        found = localize_photos(loc, [r["path"] for r in rows], n_workers=args.workers,
                                exclusions=panorama_exclusions(loc, rows) if exclude else None)
        right = position_errors(found, rows) <= loc.config.correct_radius
        return np.array([evidence_vector(a.evidence) for a in found]), right

    x_real, y_real = answers(Path(args.labelled), False)
    results = []
    for name, fields in args.recipe:
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(fields).items()}
        table = make_image_tuning_photos(loc.dataset, loc.model.database.names, loc.positions,
                                         loc.scale, out / name, ImageTuningConfig(**kw))
        x, y = answers(table, True)
        fitted = ConfidenceMap().fit(x, y)
        threshold = fitted.threshold(0.95)
        given = fitted.predict_proba(x_real) >= threshold
        results.append({"recipe": name, "fields": json.loads(fields), "tuning_right": y.mean(),
                        "answered": given.mean(), "precision": y_real[given].mean()
                        if given.any() else None, "threshold": threshold})
        print(results[-1], flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, cwd=Path(__file__).parent).stdout.strip()
    command = "python " + " ".join(sys.argv)
    lines = [f"Labelled photos: {args.labelled}, {len(y_real)} of them, "
             f"{100 * y_real.mean():.1f}% right (within {loc.config.correct_radius:g} "
             f"{loc.scale.units}).", "",
             "| recipe | fields | tuning photos right | labelled answered at 95% | "
             "their precision |", "|---|---|---|---|---|"]
    for r in results:
        precision = "-" if r["precision"] is None else f"{100 * r['precision']:.1f}"
        lines.append(f"| {r['recipe']} | `{json.dumps(r['fields'])}` | "
                     f"{100 * r['tuning_right']:.1f} | {100 * r['answered']:.1f} | "
                     f"{precision} |")
    lines += ["", f"command: `{command}`", f"commit: {commit}"]
    (out / "results.md").write_text("\n".join(lines) + "\n")
    (out / "results.json").write_text(json.dumps({"command": command, "commit": commit,
                                                  "results": results}, indent=2,
                                                 default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
