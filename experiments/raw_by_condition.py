"""Raw recall@1 of encodings (no classifiers) on a set of query photos, by condition, with
95% bootstrap intervals and each encoding's paired difference to the first (exact McNemar).

    python experiments/raw_by_condition.py QUERIES.csv ENCODING_FOLDER... [--fuse A+B]
        [--out FILE.json]

The query photos are encoded here from their pixels (never written into the encodings'
``queries/``), so that two worlds' photos of the same places can be scored on one database:
e.g. the demo city's photos before and after the phone camera.
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import csv
import json
from pathlib import Path

import cv2
import numpy as np
import scipy.sparse as sp
from tqdm import tqdm

from perloc.evaluate.stats import compare, recall_intervals
from perloc.features.encoding_folder import Encoding
from perloc.features.images import list_images
from perloc.geo.naming import to_utm
from perloc.geo.positions import image_positions


def scores_of(folder: Path, images: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(database x queries similarities, database positions) of one encoding."""
    enc = Encoding(folder)
    encoder = enc.encoder()
    root, _ = list_images(folder.parent.parent)
    database = image_positions(root, enc.names())
    bar = tqdm(images, desc=folder.name, leave=False, disable=None)
    rows = [encoder.encode_images([im]) for im in bar]
    q = sp.vstack(rows).tocsr() if sp.issparse(rows[0]) else np.vstack(rows)
    scores = enc.matrix() @ q.T
    scores = scores.toarray() if sp.issparse(scores) else np.asarray(scores)
    return scores, database


def top1_right(scores: np.ndarray, database: np.ndarray, positions: np.ndarray,
               threshold: float) -> np.ndarray:
    top = np.argmax(scores, axis=0)
    return np.hypot(*(database[top] - positions).T) < threshold


def standardised(scores: np.ndarray) -> np.ndarray:
    """Each query's similarities to the database as z-scores (so that encodings whose
    similarities have different ranges add with equal weight: a late fusion)."""
    return (scores - scores.mean(0)) / np.maximum(scores.std(0), 1e-12)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("queries", type=Path)
    ap.add_argument("encodings", type=Path, nargs="+")
    ap.add_argument("--threshold", type=float, default=20.0)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--fuse", action="append", metavar="A+B",
                    help="also the sum of these encodings' per-query z-scored similarities "
                         "(folder names; repeatable)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    rows = list(csv.DictReader(open(args.queries)))
    utm = [to_utm(float(r["lat"]), float(r["lng"])) for r in rows]
    positions = np.array([[u.easting, u.northing] for u in utm])
    conditions = np.array([r["condition"] for r in rows])
    images = [cv2.imread(str(args.queries.parent / r["file"])) for r in rows]
    scored = {f.name: scores_of(f, images) for f in args.encodings}
    hits = {name: top1_right(sc, db, positions, args.threshold)
            for name, (sc, db) in scored.items()}
    for pair in args.fuse or []:
        names = pair.split("+")
        if any(not np.array_equal(scored[n][1], scored[names[0]][1]) for n in names):
            raise SystemExit(f"--fuse {pair}: the encodings list the database differently")
        fused = sum(standardised(scored[n][0]) for n in names)
        hits[pair] = top1_right(fused, scored[names[0]][1], positions, args.threshold)
    first = args.encodings[0].name
    result = {}
    for name, h in hits.items():
        result[name] = {}
        for cond in ["all", *sorted(set(conditions))]:
            sel = np.ones(len(h), bool) if cond == "all" else conditions == cond
            lo, hi = recall_intervals(np.where(h[sel], 1, 0), ks=(1,))[1]
            e = {"n": int(sel.sum()), "recall_at_1": 100 * float(h[sel].mean()),
                 "interval": [100 * lo, 100 * hi]}
            if name != first:
                c = compare(h[sel], hits[first][sel])
                e.update(vs_first=100 * c.difference, vs_first_interval=[100 * c.low,
                                                                          100 * c.high],
                         mcnemar_p=c.test.p_value)
            result[name][cond] = e
        print(name)
        for cond, e in result[name].items():
            line = (f"  {cond:8} {e['recall_at_1']:5.1f} [{e['interval'][0]:.1f}, "
                    f"{e['interval'][1]:.1f}]")
            if "vs_first" in e:
                line += (f"  vs {first}: {e['vs_first']:+.1f} [{e['vs_first_interval'][0]:+.1f},"
                         f" {e['vs_first_interval'][1]:+.1f}], p = {e['mcnemar_p']:.3f}")
            print(line)
    if args.out:
        args.out.write_text(json.dumps({"queries": str(args.queries), "threshold": args.threshold,
                                        "result": result}, indent=1))


if __name__ == "__main__":
    main()
