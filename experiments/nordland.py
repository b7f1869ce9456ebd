"""Cross-season place recognition on real Nordland images (README: "Nordland results").

Winter frames are the queries, summer frames the database; the same frame number is
the same place (positions in frames, right within 2 frames). The world is laid out by
:func:`perloc.evaluate.worlds.prepare_nordland` (dense rootSIFT on the 64x32 images
upscaled to 128x64, FV128, negatives farther than 50 frames); this script trains with
C1 = 1, C2 = 0.1 (not tuned) and evaluates every method. ``perloc benchmark --nordland``
runs the same world with the settings frozen on the tuning city. The images stay in
../shared: the workspace holds symbolic links.

    python experiments/nordland.py [--out experiments/.work/nordland] [--frames 2400]
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
from pathlib import Path

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
SOURCE = SHARED / "data/nordland_seqslam_64x32/datasets/nordland_trimmed"


def main() -> None:
    from perloc.evaluate.evaluate import EvaluateOptions, evaluate_models
    from perloc.evaluate.recall import results_markdown
    from perloc.evaluate.worlds import prepare_nordland
    from perloc.features.encode import encode_dataset, encode_queries
    from perloc.features.extract import extract_features
    from perloc.features.images import list_images
    from perloc.features.methods import parse_method
    from perloc.features.sift import SiftConfig
    from perloc.layout import FEATURES
    from perloc.learn.negatives import NegativeConfig
    from perloc.learn.train import TrainConfig, train

    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(Path(__file__).parent / ".work" / "nordland"))
    ap.add_argument("--frames", type=int, default=2400)
    args = ap.parse_args()
    if not SOURCE.is_dir():
        raise SystemExit(f"{SOURCE}: the shared Nordland images are needed")
    world = prepare_nordland(SOURCE, args.out, args.frames)
    db = world.database
    root, names = list_images(db)
    print(extract_features(root, names, db / FEATURES, SiftConfig.from_json(world.sift)))
    enc = db / "encodings" / "fv128"
    if not (enc / "manifest.json").is_file():
        enc = encode_dataset(db, parse_method("fv128"), sample_images=world.sample_images,
                             per_image=world.per_image)
    if not (enc / "queries" / "manifest.json").is_file():
        encode_queries(enc, world.folder / "queries")
    model = db / "models" / "fv128"
    if not (model / "manifest.json").is_file():
        train(enc, model, TrainConfig(negatives=NegativeConfig(radius=world.negative_radius)),
              positions_csv=world.folder / "database.csv")
    results = evaluate_models([model], world.queries_csv, world.folder / "evaluation",
                              EvaluateOptions(threshold=world.threshold))
    print(results_markdown(results), end="")
    print(f"report: {world.folder / 'evaluation' / 'report.html'}")


if __name__ == "__main__":
    main()
