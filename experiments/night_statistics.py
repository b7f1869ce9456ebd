"""What decides matching at night, measured on day/night pairs of the same place: the real
night (Gardens Point Walking: day_right frame i against night_right frame i) beside the
synthetic one (the simulator's photo rendered at "morning" and at "night" from the same
camera, through the phone camera model).

    python experiments/night_statistics.py ../shared/data/gardens_point_walking \\
        --frames 0:50 --sim-seed 100 --sim-pairs 30 -o OUT

Per image: the luminance (Rec. 601 Y, 0-255: mean, 10th, 50th, 90th percentile), the
colour saturation (HSV S of pixels with V > 25, 0-1), the noise (Immerkaer's estimate of
a Gaussian noise's sigma from the Laplacian) against the signal (Y's standard deviation),
and DoG keypoints (OpenCV SIFT). Per pair: the share of rootSIFT matches (ratio 0.85,
mutual) that one fundamental matrix (USAC MAGSAC++, 3 px) keeps, and the same of the dense
grid matches (perloc's dense verification); the DoG repeatability (the share of the day
photo's keypoints that, moved by the homography of the sparse inliers, land within 3 px of
a night keypoint; pairs with fewer than 15 inliers left out). Medians and quartiles over
pairs, written to OUT/results.md and results.json with the command and commit; each
pair's statistics are kept in OUT/real/ and OUT/cityN/, so that a rerun skips them.

The synthetic city's tuning seed (100) is the one the benchmark's settings are chosen
on: calibrating its night against these statistics chooses nothing on reported frames.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np


def image_statistics(bgr: np.ndarray, sift: cv2.SIFT) -> dict:
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    y = gray.astype(np.float64)
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    lit = hsv[..., 2] > 25
    laplacian = cv2.filter2D(y, -1, np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], float))
    h, w = y.shape
    noise = np.sqrt(np.pi / 2) / (6 * (w - 2) * (h - 2)) * np.abs(laplacian[1:-1, 1:-1]).sum()
    return {"luminance_mean": y.mean(), "luminance_p10": np.percentile(y, 10),
            "luminance_p50": np.percentile(y, 50), "luminance_p90": np.percentile(y, 90),
            "saturation": float(hsv[..., 1][lit].mean() / 255.0) if lit.any() else 0.0,
            "noise_sigma": noise, "signal_std": y.std(),
            "snr": y.std() / noise if noise > 0 else np.inf,
            "dog_keypoints": len(sift.detect(gray, None))}


def pair_statistics(day: np.ndarray, night: np.ndarray, sift: cv2.SIFT) -> dict:
    from perloc.features.dense import dense_sift
    from perloc.features.matching import MatchConfig, match_descriptors
    from perloc.features.sift import SiftConfig, extract
    from perloc.localize import LocalizeConfig
    from perloc.localize.pose import verify_2d

    out = {}
    kd, dd = extract(day, SiftConfig())
    kn, dn = extract(night, SiftConfig())
    pairs = match_descriptors(dn, dd, MatchConfig())
    inliers = verify_2d(kn[pairs[:, 0], :2], kd[pairs[:, 1], :2], 3.0, 8) \
        if len(pairs) > 8 else None
    out["sparse_matches"] = len(pairs)
    out["sparse_inlier_share"] = float(inliers.mean()) if inliers is not None else 0.0
    config = LocalizeConfig().dense  # the dense verification's grid
    xd, ed = dense_sift(day, config)
    xn, en = dense_sift(night, config)
    dense = match_descriptors(en, ed, MatchConfig())
    dense_inliers = verify_2d(xn[dense[:, 0], :2], xd[dense[:, 1], :2], 3.0, 8) \
        if len(dense) > 8 else None
    out["dense_matches"] = len(dense)
    out["dense_inlier_share"] = float(dense_inliers.mean()) if dense_inliers is not None \
        else 0.0
    out["repeatability"] = None
    if inliers is not None and inliers.sum() >= 15:
        src = kd[pairs[inliers, 1], :2].astype(np.float32)
        dst = kn[pairs[inliers, 0], :2].astype(np.float32)
        homography, _ = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, 3.0)
        if homography is not None:
            g_day = cv2.cvtColor(day, cv2.COLOR_BGR2GRAY)
            g_night = cv2.cvtColor(night, cv2.COLOR_BGR2GRAY)
            p_day = np.array([k.pt for k in sift.detect(g_day, None)], np.float32)
            p_night = np.array([k.pt for k in sift.detect(g_night, None)], np.float32)
            if len(p_day) and len(p_night):
                moved = cv2.perspectiveTransform(p_day[None], homography)[0]
                h, w = g_night.shape
                inside = (moved[:, 0] >= 0) & (moved[:, 0] < w) & (moved[:, 1] >= 0) & \
                    (moved[:, 1] < h)
                if inside.sum():
                    import faiss

                    d, _ = faiss.knn(np.ascontiguousarray(moved[inside]), p_night, 1)
                    out["repeatability"] = float((np.sqrt(d[:, 0]) <= 3.0).mean())
    return out


def real_pairs(source: Path, frames: range) -> list:
    """One maker per frame of its day and night photos."""
    def make(i: int):
        return (cv2.imread(str(source / "day_right" / f"Image{i:03d}.jpg")),
                cv2.imread(str(source / "night_right" / f"Image{i:03d}.jpg")))
    return [(f"frame{i:03d}", lambda i=i: make(i)) for i in frames]


def synthetic_pairs(seed: int, n: int, size=(640, 480)) -> list:
    """One maker per query of ``seed``'s city: its photo at "morning" and at "night", the
    same camera (position, direction, lens, occluder) for both."""
    from dataclasses import replace

    from perloc.sim.camera import expose
    from perloc.sim.city import City, CityConfig

    city = City(CityConfig(seed=seed, blocks=(1, 1)))

    def make(spec):
        key = [seed, 4000, *spec.name.encode()]
        return tuple(expose(city.query_light(replace(spec, condition=c), size), c, key)[0]
                     for c in ("morning", "night"))
    return [(spec.name, lambda spec=spec: make(spec)) for spec in city.query_specs(n)]


def summarise(rows: list[dict]) -> dict:
    out = {}
    for key in rows[0]:
        values = np.array([r[key] for r in rows if r[key] is not None], float)
        if len(values):
            out[key] = [float(np.percentile(values, q)) for q in (25, 50, 75)]
    return out


def measure(pairs: list, folder: Path) -> dict:
    """The statistics of each pair (kept in ``folder``, one file per pair: a rerun skips
    the pairs done) and their quartiles."""
    sift = cv2.SIFT_create()
    folder.mkdir(parents=True, exist_ok=True)
    day_rows, night_rows, pair_rows = [], [], []
    for name, make in pairs:
        done = folder / f"{name}.json"
        if done.is_file():
            row = json.loads(done.read_text())
        else:
            day, night = make()
            if day is None or night is None:
                continue
            row = {"day": image_statistics(day, sift), "night": image_statistics(night, sift),
                   "pair": pair_statistics(day, night, sift)}
            done.write_text(json.dumps(row, default=float))
            print(f"{name}: {row['pair']}", flush=True)
        day_rows.append(row["day"])
        night_rows.append(row["night"])
        pair_rows.append(row["pair"])
    return {"pairs": len(pair_rows), "day": summarise(day_rows),
            "night": summarise(night_rows), "pair": summarise(pair_rows)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("gardens_point")
    ap.add_argument("--frames", default="0:50", help="A:B, the day/night frames (tuning)")
    ap.add_argument("--sim-seed", type=int, default=100)
    ap.add_argument("--sim-pairs", type=int, default=30)
    ap.add_argument("-o", "--output", required=True)
    args = ap.parse_args()
    a, b = (int(v) for v in args.frames.split(":"))
    out = Path(args.output)
    worlds = {"real (Gardens Point)": measure(real_pairs(Path(args.gardens_point), range(a, b)),
                                              out / "real"),
              f"synthetic (city {args.sim_seed})": measure(
                  synthetic_pairs(args.sim_seed, args.sim_pairs), out / f"city{args.sim_seed}")}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, cwd=Path(__file__).parent).stdout.strip()
    command = "python " + " ".join(sys.argv)
    names = list(worlds)
    lines = ["| statistic | " + " | ".join(f"{n}: day | {n}: night" for n in names) + " |",
             "|---|" + "---|---|" * len(names)]
    for key in worlds[names[0]]["day"]:
        cells = []
        for n in names:
            for part in ("day", "night"):
                q = worlds[n][part].get(key)
                cells.append("-" if q is None else f"{q[1]:.3g} [{q[0]:.3g}, {q[2]:.3g}]")
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    for key in worlds[names[0]]["pair"]:
        cells = []
        for n in names:
            q = worlds[n]["pair"].get(key)
            cells += ["", "-" if q is None else f"{q[1]:.3g} [{q[0]:.3g}, {q[2]:.3g}]"]
        lines.append(f"| pair: {key} | " + " | ".join(cells) + " |")
    lines += ["", "Medians [quartiles] over pairs: " + ", ".join(
        f"{n} {worlds[n]['pairs']}" for n in names) + ".", "",
        f"command: `{command}`", f"commit: {commit}"]
    (out / "results.md").write_text("\n".join(lines) + "\n")
    (out / "results.json").write_text(json.dumps({"command": command, "commit": commit,
                                                  "worlds": worlds}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
