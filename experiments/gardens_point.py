"""Gardens Point Walking (real phone frames of one walk, ../shared): perloc localize's
verification settings on real night and viewpoint-change photos.

The database is day_right (200 frames), positions by frame number; a DenseVLAD model
trained on it (negatives farther than 10 frames, 50 of them). Each setting localizes:

- the tuning frames, on which the defaults were chosen: night_right 000-049 and
  day_left 000-198, even frames (the sideways shift of the viewpoint);
- the reported frames, never used to choose: night_right 050-099.

Right within 2 frames (the VPR-Bench and AnyLoc protocol). Writes ``OUT/results.md``
and ``OUT/results.json`` with the command and commit.

    python experiments/gardens_point.py ../shared/data/gardens_point_walking -o gp_out
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from perloc.cli import main as perloc
from perloc.evaluate.answers import bootstrap_interval
from perloc.io import atomic_write_json, atomic_write_text
from perloc.localize import LocalizeConfig, Localizer
from perloc.localize.pose import verify_2d
from perloc.localize.verification import Query

SETTINGS = {
    "rootSIFT verification of 50 views (the old default)": dict(shortlist=50,
                                                                 dense_candidates=0),
    "dense verification of 30 views, all verified": dict(dense_refine=0),
    "dense verification of 30 views, past a view of 60 inliers only its place's":
        dict(dense_sure_inliers=60, dense_refine=0),
    **{f"dense verification of 30 views on a quarter grid, the best {n} on all of it"
       + (" (the default)" if n == LocalizeConfig().dense_refine else ""):
       dict(dense_refine=n) for n in (3, 5, 8)},
    **{f"dense verification of 30 views on quarter grids of photo and view, the best {n} on "
       "all of them": dict(dense_refine=n, dense_coarse_views=True) for n in (3, 5, 8)},
}
SPLITS = {  # name -> (folder, frames, role)
    "night 000-049": ("night_right", range(0, 50), "tuning"),
    "day_left 000-198, even": ("day_left", range(0, 200, 2), "tuning"),
    "night 050-099": ("night_right", range(50, 100), "reported"),
}


def prepare(source: Path, out: Path) -> Path:
    """The day_right database, its features, DenseVLAD and the model (each step skips
    what is done)."""
    db = out / "db"
    db.mkdir(parents=True, exist_ok=True)
    for frame in sorted((source / "day_right").glob("Image*.jpg")):
        if not (db / frame.name).exists():
            (db / frame.name).symlink_to(frame.resolve())
    positions = out / "positions" / "positions.csv"
    if not positions.is_file():
        perloc(["import-positions", "sequence", str(db), "-o", str(positions.parent)])
    perloc(["features", str(db)])
    model = db / "models" / "densevlad4096"
    if not (db / "encodings" / "densevlad4096").is_dir():
        perloc(["encode", str(db), "--method", "densevlad"])
    if not (model / "manifest.json").is_file():
        perloc(["train", str(db), "--encoding", "densevlad4096", "--positions",
                str(positions), "--negative-radius", "10", "--negatives", "50"])
    return model


def run(loc: Localizer, folder: Path, frames) -> dict:
    raw, right, seconds, verifying = [], [], [], []
    for frame in frames:
        photo = folder / f"Image{frame:03d}.jpg"
        image = cv2.imread(str(photo))
        t = time.perf_counter()
        answer = loc.localize(image, str(photo))
        seconds.append(time.perf_counter() - t)
        verifying.append(answer.timings.get("verification", 0.0))
        raw.append(bool(answer.shortlist) and
                   abs(loc.positions[answer.shortlist[0], 0] - frame) <= 2)
        right.append(answer.east is not None and abs(answer.east - frame) <= 2)
    raw, right = np.array(raw, float), np.array(right, float)
    return {"photos": len(frames), "raw_recall1": 100 * raw.mean(),
            "recall1": 100 * right.mean(),
            "recall1_ci": [100 * v for v in bootstrap_interval(np.mean, right)],
            "median_seconds": float(np.median(seconds)),
            "median_verification_seconds": float(np.median(verifying)),
            "right": right.astype(int).tolist()}


def inlier_shares(loc: Localizer, folder: Path, frames, wrong: int = 5, seed: int = 0) -> dict:
    """What decides verification, per kind of match (rootSIFT, dense grid): for the right
    pair (the photo and the database frame of its number) and ``wrong`` pairs with frames
    more than 10 away, the median inlier share (F-matrix inliers over matches) and the
    share of pairs with at least ``min_inliers`` (what verifies a view)."""
    from perloc.features.dense import dense_sift
    from perloc.features.sift import extract

    rng = np.random.default_rng(seed)
    need = loc.config.pose.min_inliers
    out = {kind: {"right": [], "wrong": []} for kind in ("sparse", "dense")}
    names = loc.model.database.names
    for frame in frames:
        image = cv2.imread(str(folder / f"Image{frame:03d}.jpg"))
        kps, desc = extract(image, loc.sift)
        grid = dense_sift(image, loc.config.dense)
        query = Query("photo", kps[:loc.config.query_features, :2],
                      desc[:loc.config.query_features], grid, (image.shape[1], image.shape[0]),
                      (0.0, 0.0, 0.0))
        far = [j for j in range(len(names)) if abs(loc.positions[j, 0] - frame) > 10]
        pairs = [("right", int(np.flatnonzero(loc.positions[:, 0] == frame)[0]))] + \
            [("wrong", int(j)) for j in rng.choice(far, wrong, replace=False)]
        for label, j in pairs:
            for kind in ("sparse", "dense"):
                q, d = (loc.verifier.dense_matches(loc.config, names[j], grid)
                        if kind == "dense" else
                        loc.verifier.sparse_matches(loc.config, names[j], query))
                inl = verify_2d(np.asarray(q, np.float32), np.asarray(d, np.float32),
                                max_error=loc.config.verify_error, min_inliers=need)
                n = 0 if inl is None else int(inl.sum())
                out[kind][label].append((len(q), n))
    table = {}
    for kind, by_label in out.items():
        for label, rows in by_label.items():
            m = np.array(rows, float)
            table[f"{kind} {label}"] = {
                "pairs": len(m), "median_matches": float(np.median(m[:, 0])),
                "median_inlier_share": float(np.median(m[:, 1] / np.maximum(m[:, 0], 1))),
                "verified_share": float(np.mean(m[:, 1] >= need))}
    return table


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("source", type=Path, help="gardens_point_walking/ (day_right, ...)")
    ap.add_argument("-o", "--output", type=Path, required=True)
    ap.add_argument("--settings", nargs="*", default=[],
                    help="run only the settings whose names contain one of these texts")
    ap.add_argument("--roles", nargs="*", default=["tuning", "reported"],
                    help="run only the frames of these roles (tuning, reported)")
    args = ap.parse_args(argv)
    # the commit at the start: the code that runs, whatever lands while it runs
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, cwd=Path(__file__).parent).stdout.strip()
    model = prepare(args.source, args.output)
    base = Localizer(model, LocalizeConfig())
    # every view's dense grid in memory first (the localizers share them), so that every
    # setting's times are warm, not only the ones after the first
    for name in base.model.database.names:
        base.verifier.view_dense(base.config, name)
    results = {}
    for name, changes in SETTINGS.items():
        if args.settings and not any(text in name for text in args.settings):
            continue
        loc = base.with_config(**changes)
        for split, (folder, frames, role) in SPLITS.items():
            if role not in args.roles:
                continue
            print(f"{name}: {split}", file=sys.stderr, flush=True)
            results[f"{name} | {split}"] = {"setting": name, "split": split, "role": role,
                                            **run(loc, args.source / folder, frames)}
    shares = {} if args.settings else {split: inlier_shares(base, args.source / folder, frames)
              for split, (folder, frames, _) in SPLITS.items()}
    command = "python experiments/gardens_point.py " + " ".join(argv or sys.argv[1:])
    lines = [f"Gardens Point Walking, day_right database (200 frames), right within 2 "
             f"frames; `{command}`, commit {commit}, {time.strftime('%Y-%m-%d')}", "",
             "| verification | frames | role | photos | raw DenseVLAD r@1 | localize r@1 "
             "[95% CI] | median s a photo | of which verification |",
             "|---|---|---|---|---|---|---|---|"]
    for r in results.values():
        lo, hi = r["recall1_ci"]
        lines.append(f"| {r['setting']} | {r['split']} | {r['role']} | {r['photos']} | "
                     f"{r['raw_recall1']:.1f} | {r['recall1']:.1f} [{lo:.1f}, {hi:.1f}] | "
                     f"{r['median_seconds']:.2f} | {r['median_verification_seconds']:.2f} |")
    if shares:
        lines += ["", "Inlier shares (F-matrix inliers over matches, median) and the share of "
                  "pairs verified (at least the pose's minimum of inliers): the right pair "
                  "against 5 pairs more than 10 frames away, per photo", "",
                  "| frames | matches | pair | pairs | median matches | median inlier share "
                  "| verified |", "|---|---|---|---|---|---|---|"]
    for split, table in shares.items():
        for key, r in table.items():
            kind, label = key.split()
            lines.append(f"| {split} | {'rootSIFT' if kind == 'sparse' else 'dense grid'} | "
                         f"{label} | {r['pairs']} | {r['median_matches']:.0f} | "
                         f"{r['median_inlier_share']:.2f} | {100 * r['verified_share']:.0f}% |")
    atomic_write_text(args.output / "results.md", "\n".join(lines) + "\n")
    atomic_write_json(args.output / "results.json", {"command": command, "commit": commit,
                                                     "results": results,
                                                     "inlier_shares": shares})
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
