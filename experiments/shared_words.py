"""How much of an image the city's shared visual words hold, dense grid against sparse DoG.

    python experiments/shared_words.py DATASET DENSE_ENCODING [--images 60] [--step 4]

A random sample of database views is described twice: dense rootSIFT (the encoding's own
grid at ``--step``, assigned to its 128 VLAD words) and the dataset's sparse DoG rootSIFT
(assigned to 128 words fitted on the same views' descriptors). A word is *shared* when at
least 0.2% of the descriptors of more than 90% of the views fall in it; the output is the
number of shared words and the median share of a view's descriptors they hold. Where most
of every view lies in shared words, a descriptor aggregated over the whole image describes
what all places have in common.
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from perloc.features.dense import DenseConfig, dense_sift
from perloc.features.encoding_folder import Encoding
from perloc.features.store import FeatureStore
from perloc.features.vocabulary import Vocabulary
from perloc.layout import FEATURES


def shared(histograms: np.ndarray) -> tuple[int, float]:
    present = (histograms > 0.002).mean(axis=0)
    words = present > 0.9
    return int(words.sum()), float(np.median(histograms[:, words].sum(axis=1)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset", type=Path)
    ap.add_argument("encoding", type=Path)
    ap.add_argument("--images", type=int, default=60)
    ap.add_argument("--step", type=int, default=4)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    enc = Encoding(args.encoding)
    encoder, names = enc.encoder(), enc.names()
    dense_words = Vocabulary(len(encoder.local_.centroids_))
    dense_words.centroids_ = np.ascontiguousarray(encoder.local_.centroids_, np.float32)
    pick = np.random.default_rng(0).choice(len(names), args.images, replace=False)
    config = DenseConfig(step=args.step)
    with FeatureStore(args.dataset / FEATURES) as store:
        sparse = [store.descriptors(names[i]) for i in pick]
    sparse_words = Vocabulary(len(dense_words.centroids_), seed=0).fit(
        np.concatenate([d[:300] for d in sparse]))
    k = len(dense_words.centroids_)
    dense_h, sparse_h = [], []
    for i, d in zip(pick, sparse, strict=True):
        _, desc = dense_sift(cv2.imread(str(args.dataset / names[i])), config)
        dense_h.append(np.bincount(dense_words.assign(desc), minlength=k) / max(len(desc), 1))
        sparse_h.append(np.bincount(sparse_words.assign(d), minlength=k) / max(len(d), 1))
    result = {}
    for label, h in (("dense", dense_h), ("sparse", sparse_h)):
        n, share = shared(np.array(h))
        result[label] = {"shared_words": n, "of": k, "median_share": share}
        print(f"{label:6}: {n} of {k} words shared by >90% of {args.images} views; they hold "
              f"a median {100 * share:.0f}% of a view's descriptors")
    if args.out:
        args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
