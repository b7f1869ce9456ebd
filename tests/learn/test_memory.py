"""Bounded memory: what ``encode`` and ``train`` hold grows with the images only by the
matrices they must hold (rows of the encoding, negatives, one block of scores), never by
all descriptors at once or by an N x N matrix. Measured with tracemalloc (numpy's arrays
included), in process, at N and 4N images."""

from __future__ import annotations

import csv
import tracemalloc
from pathlib import Path

import h5py
import numpy as np

from perloc.features.encode import encode_dataset, import_descriptors
from perloc.features.methods import parse_method
from perloc.learn import NegativeConfig, TrainConfig
from perloc.learn.train import train


def _dataset(folder: Path, n: int, rng: np.random.Generator) -> list[str]:
    """A dataset of ``n`` views on a 10 m grid (views.csv only: the images are not read)."""
    folder.mkdir(parents=True)
    names = [f"views/v{i:05d}.jpg" for i in range(n)]
    with open(folder / "views.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["file", "utm_east", "utm_north"])
        for i, name in enumerate(names):
            w.writerow([name, 10.0 * (i % 40), 10.0 * (i // 40)])
    (folder / "dataset.json").write_text("{}")
    return names


def _peak(fn) -> int:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_encode_holds_one_image_at_a_time(tmp_path):
    rng = np.random.default_rng(0)
    per_image = 1000  # descriptors per image: 0.5 MB of float32 each

    def run(n: int) -> int:
        dataset = tmp_path / f"d{n}"
        names = _dataset(dataset, n, rng)
        with h5py.File(dataset / "features.h5", "w") as f:
            f.attrs["config"] = "{}"
            for name in names:
                g = f.create_group(name.replace("/", "%2F"))
                g["keypoints"] = np.zeros((per_image, 4), np.float32)
                g["descriptors"] = rng.random((per_image, 128), np.float32).astype(np.float16)
        return _peak(lambda: encode_dataset(dataset, parse_method("bow1k"), sample_images=20,
                                            per_image=200, progress=False))

    small, large = run(60), run(240)
    # all descriptors of the 180 extra images would be 90 MB; their BOW rows are ~2 MB
    assert large - small < 12 * 2**20, (small, large)


def test_train_memory_grows_linearly_with_the_images(tmp_path):
    rng = np.random.default_rng(1)
    config = TrainConfig(negatives=NegativeConfig(radius=50.0, count=50, block=64),
                         pvalue_k=50, chunk=64)

    def run(n: int) -> int:
        dataset = tmp_path / f"d{n}"
        names = _dataset(dataset, n, rng)
        x = rng.standard_normal((n, 64)).astype(np.float32)
        np.save(dataset / "x.npy", x / np.linalg.norm(x, axis=1, keepdims=True))
        (dataset / "names.txt").write_text("\n".join(names) + "\n")
        encoding = import_descriptors(dataset, dataset / "x.npy", dataset / "names.txt")
        return _peak(lambda: train(encoding, dataset / "model", config, n_workers=0,
                                   progress=False))

    small, large = run(400), run(1600)
    # linear: about 4x; an N x N matrix of scores would make it 16x (160 MB at 1600 images)
    assert large < 6 * small, (small, large)
