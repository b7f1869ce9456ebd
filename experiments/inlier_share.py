"""Inlier share of sparse DoG rootSIFT and dense grid rootSIFT matches, by query condition.

For each query photo of a city, the database view that sees the same thing (the nearest
view within 15 m whose yaw is within 30 degrees of the photo's) is matched to the photo
with each local feature: faiss nearest neighbours, ratio 0.85 and mutual check, then a
fundamental matrix (RANSAC, 3 px). The inlier share (inliers / tentative matches) and the
inlier count are reported by condition, as Torii et al. (CVPR 2015, Fig. 2) report them for
a day-night pair: 0.05 with sparse DoG keypoints, 0.31 with dense SIFT.

    python experiments/inlier_share.py DATASET QUERIES.csv [--step 8] [--sizes 8]
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import csv
import json
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np

from perloc.features.dense import DenseConfig, dense_sift
from perloc.features.matching import MatchConfig, fundamental_inliers, match_descriptors
from perloc.features.sift import SiftConfig, extract
from perloc.features.store import FeatureStore
from perloc.geo.naming import to_utm


def pair_views(dataset: Path, queries: Path, radius: float = 15.0, max_yaw: float = 30.0):
    views = list(csv.DictReader(open(dataset / "views.csv")))
    east = np.array([float(v["utm_east"]) for v in views])
    north = np.array([float(v["utm_north"]) for v in views])
    yaw = np.array([float(v["yaw"]) for v in views])
    rows = list(csv.DictReader(open(queries)))
    out = []
    for row in rows:
        utm = to_utm(float(row["lat"]), float(row["lng"]))
        qe, qn = utm.easting, utm.northing
        d = np.hypot(east - qe, north - qn)
        dyaw = np.abs((yaw - float(row["yaw"]) + 180) % 360 - 180)
        ok = np.flatnonzero((d < radius) & (dyaw < max_yaw))
        if len(ok):
            j = ok[np.argmin(d[ok])]
            out.append((row, views[j]["file"]))
    return out


def match_share(q_xy, q_desc, d_xy, d_desc) -> tuple[int, int]:
    pairs = match_descriptors(q_desc, d_desc, MatchConfig())
    if len(pairs) <= 8:
        return len(pairs), 0
    inl = fundamental_inliers(q_xy[pairs[:, 0]], d_xy[pairs[:, 1]], 3.0, seed=0)
    return len(pairs), 0 if inl is None else int(inl.sum())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset", type=Path)
    ap.add_argument("queries", type=Path)
    ap.add_argument("--step", type=int, default=8)
    ap.add_argument("--sizes", default="8")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    dense = DenseConfig(sizes=tuple(int(s) for s in args.sizes.split(",")), step=args.step)
    sift = SiftConfig()
    stats = defaultdict(lambda: defaultdict(list))
    with FeatureStore(args.dataset / "features.h5") as store:
        for row, view in pair_views(args.dataset, args.queries):
            photo = cv2.imread(str(args.queries.parent / row["file"]))
            db = cv2.imread(str(args.dataset / view))
            cond = row["condition"]
            kq, dq = extract(photo, sift)
            kd, dd = store.get(view)
            stats[cond]["sparse"].append(match_share(kq[:2000, :2], dq[:2000], kd[:, :2], dd))
            kq, dq = dense_sift(photo, dense)
            kd, dd = dense_sift(db, dense)
            stats[cond]["dense"].append(match_share(kq[:, :2], dq, kd[:, :2], dd))
    result = {}
    print(f"{'condition':10} {'feature':7} pairs  share(median) share(pooled) inliers(median)")
    for cond in sorted(stats):
        for kind, vals in stats[cond].items():
            v = np.array(vals, float)
            share = np.where(v[:, 0] > 0, v[:, 1] / np.maximum(v[:, 0], 1), 0)
            pooled = float(v[:, 1].sum() / max(v[:, 0].sum(), 1))
            result[f"{cond}/{kind}"] = {"pairs": len(v), "median_share": float(np.median(share)),
                                        "pooled_share": pooled,
                                        "median_inliers": float(np.median(v[:, 1]))}
            r = result[f"{cond}/{kind}"]
            print(f"{cond:10} {kind:7} {len(v):5}  {r['median_share']:.3f}         "
                  f"{r['pooled_share']:.3f}         {r['median_inliers']:.0f}")
    if args.out:
        args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                                        "dense": dense.to_json(), "result": result}, indent=1))


if __name__ == "__main__":
    main()
