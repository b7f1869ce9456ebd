"""What decides matching at night, measured on day/night pairs of the same place: the real
night (Gardens Point Walking: day_right frame i against night_right frame i) beside the
synthetic one (the simulator's photo at "night", and at "morning" from a second walk past the
same place, both through the phone camera model).

    python experiments/night_statistics.py ../shared/data/gardens_point_walking \\
        --frames 0:50 --sim-seed 100 --sim-pairs 30 -o OUT

The statistics are perloc.evaluate.night's. Medians and quartiles over
pairs, written to OUT/results.md and results.json with the command and commit (the
tolerances of perloc.evaluate.night, met or not, also to OUT/tolerances.md); each
pair's statistics are kept in OUT/real/ and OUT/cityN/, so that a rerun skips them.

The synthetic city's tuning seed (100) is the one the benchmark's settings are chosen
on: calibrating its night against these statistics chooses nothing on reported frames.
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import json
import subprocess
import sys
from pathlib import Path

import cv2

from perloc.evaluate.night import (
    TOLERANCES,
    against_tolerances,
    image_statistics,
    pair_statistics,
    quartiles,
)


def real_pairs(source: Path, frames: range) -> list:
    """One maker per frame of its day and night photos."""
    def make(i: int):
        return (cv2.imread(str(source / "day_right" / f"Image{i:03d}.jpg")),
                cv2.imread(str(source / "night_right" / f"Image{i:03d}.jpg")))
    return [(f"frame{i:03d}", lambda i=i: make(i)) for i in frames]


def synthetic_pairs(seed: int, n: int, size=(640, 480)) -> list:
    """One maker per query of ``seed``'s city: its day/night pair
    (``perloc.sim.queries.QueryPhotos.day_night_pair``)."""
    from perloc.sim.city import City, CityConfig

    city = City(CityConfig(seed=seed, blocks=(1, 1)))
    return [(spec.name, lambda spec=spec: city.day_night_pair(spec, size))
            for spec in city.query_specs(n)]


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
    return {"pairs": len(pair_rows), "day": quartiles(day_rows),
            "night": quartiles(night_rows), "pair": quartiles(pair_rows)}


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
    real, synthetic = (worlds[n] for n in names)
    tolerances = ["| tolerance | real | synthetic | bounds | met |", "|---|---|---|---|---|"]
    measured = against_tolerances(synthetic["day"], synthetic["night"], synthetic["pair"])
    for key, (value, met) in measured.items():
        kind, low, high = TOLERANCES[key]
        truth = against_tolerances(real["day"], real["night"], real["pair"])[key][0]
        tolerances.append(f"| {key} ({kind}) | {truth:.3g} | {value:.3g} | {low:g}-{high:g} "
                          f"| {'yes' if met else 'no'} |")
    footer = ["", f"command: `{command}`", f"commit: {commit}"]
    (out / "tolerances.md").write_text("\n".join(tolerances + footer) + "\n")
    lines += [""] + tolerances
    lines += ["", "Medians [quartiles] over pairs: " + ", ".join(
        f"{n} {worlds[n]['pairs']}" for n in names) + ".", "",
        f"command: `{command}`", f"commit: {commit}"]
    (out / "results.md").write_text("\n".join(lines) + "\n")
    (out / "results.json").write_text(json.dumps({"command": command, "commit": commit,
                                                  "worlds": worlds}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
