"""Cross-season place recognition on real Nordland images (README: "Nordland results").

Winter frames are the queries, summer frames the database; the same frame
number is the same place (positions in frames, a match is correct within
``--threshold`` frames). Dense rootSIFT on the 64x32 images (upscaled to
128x64), Fisher vectors (PCA 64, GMM 256, then PCA to 128), per-location
classifiers with negatives farther than ``--negative-radius`` frames; the
results table compares raw FV, FV w-norm and FV p-value (and the other
baselines). The images stay in ../shared: the workspace holds symbolic links.

    python experiments/nordland.py [--out experiments/.work/nordland] [--frames 2400]
"""

from __future__ import annotations

import argparse
from pathlib import Path

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
SOURCE = SHARED / "data/nordland_seqslam_64x32/datasets/nordland_trimmed"


def link_frames(season: str, dest: Path, frames: int) -> list[str]:
    dest.mkdir(parents=True, exist_ok=True)
    names = sorted(p.name for p in (SOURCE / season).glob("images-*.png"))[:frames]
    for n in names:
        link = dest / n
        if not link.exists():
            link.symlink_to(SOURCE / season / n)
    return names


def main() -> None:
    from perloc.evaluate import importers
    from perloc.evaluate.evaluate import EvaluateOptions, evaluate_models
    from perloc.evaluate.recall import results_markdown
    from perloc.features.encode import encode_dataset, encode_queries
    from perloc.features.encoders import parse_method
    from perloc.features.extract import extract_features
    from perloc.features.images import list_images
    from perloc.features.sift import SiftConfig
    from perloc.layout import FEATURES
    from perloc.learn.negatives import NegativeConfig
    from perloc.learn.train import TrainConfig, train

    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(Path(__file__).parent / ".work" / "nordland"))
    ap.add_argument("--frames", type=int, default=2400)
    ap.add_argument("--threshold", type=float, default=2.0, help="frames")
    ap.add_argument("--negative-radius", type=float, default=50.0, help="frames")
    args = ap.parse_args()
    if not SOURCE.is_dir():
        raise SystemExit(f"{SOURCE}: the shared Nordland images are needed")
    out = Path(args.out)
    db, queries = out / "database", out / "queries"
    link_frames("summer", db, args.frames)
    link_frames("winter", queries, args.frames)
    importers.write_positions(importers.sequence(db), out / "database.csv")
    importers.write_positions(importers.sequence(queries), out / "queries.csv")
    root, names = list_images(db)
    config = SiftConfig(dense=True, dense_step=4, upscale_small=128)
    print(extract_features(root, names, db / FEATURES, config))
    enc = db / "encodings" / "fv128"
    if not (enc / "manifest.json").is_file():
        enc = encode_dataset(db, parse_method("fv128"), sample_images=800, per_image=200)
    if not (enc / "queries" / "manifest.json").is_file():
        encode_queries(enc, queries)
    model = db / "models" / "fv128"
    if not (model / "manifest.json").is_file():
        train(enc, model, TrainConfig(negatives=NegativeConfig(radius=args.negative_radius)),
              positions_csv=out / "database.csv")
    results = evaluate_models([model], out / "queries.csv", out / "evaluation",
                              EvaluateOptions(threshold=args.threshold))
    print(results_markdown(results), end="")
    print(f"report: {out / 'evaluation' / 'report.html'}")


if __name__ == "__main__":
    main()
