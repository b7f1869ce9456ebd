from __future__ import annotations

from pathlib import Path

import pytest

from perloc.learn.negatives import NegativeConfig
from perloc.learn.train import TrainConfig

# a city this small spans about 150 m: negatives are the images farther than 40 m
SMALL_TRAIN = TrainConfig(negatives=NegativeConfig(radius=40.0, count=100), pvalue_k=100,
                          chunk=64)


@pytest.fixture(scope="session")
def city_dataset(tmp_path_factory) -> Path:
    """A crawled synthetic city (loopback server) with features, BOW and FV encodings
    and encoded query photos: the input of ``perloc train``."""
    from perloc.collect.dataset import ViewConfig
    from perloc.demo import run_demo
    from perloc.features.encode import encode_dataset, encode_queries, parse_method
    from perloc.features.extract import FEATURES_FILE, extract_features
    from perloc.features.images import list_images
    from perloc.features.sift import SiftConfig
    from perloc.sim.city import DEFAULT_CAPTURES, CityConfig

    out = tmp_path_factory.mktemp("learn-city")
    city = CityConfig(seed=21, blocks=(2, 1), captures=DEFAULT_CAPTURES[:2])
    dataset = run_demo(out, city, zoom=1, n_queries=24,
                       views=ViewConfig(yaws=6, pitches=(8.0,), size=(320, 240)))
    root, names = list_images(dataset)
    extract_features(root, names, dataset / FEATURES_FILE, SiftConfig(max_keypoints=800),
                     n_workers=2, progress=False)
    for method in ("bow1k", "fv128"):
        enc = encode_dataset(dataset, parse_method(method), sample_images=120, per_image=200,
                             progress=False)
        encode_queries(enc, out / "city" / "queries", progress=False)
    return dataset
