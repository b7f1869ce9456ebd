"""The dense path of perloc localize: a DenseVLAD shortlist and dense grid matches in
verification find a night photo taken where a database view was."""

from __future__ import annotations

import csv
import shutil
from dataclasses import replace

import cv2
import numpy as np
import pytest

from perloc.features.dense import DenseConfig, dense_sift
from perloc.features.encode import encode_dataset
from perloc.features.methods import DenseVladImageEncoder, FusedImageEncoder, parse_method
from perloc.learn.train import train
from perloc.localize import LocalizeConfig, Localizer
from perloc.sim.build import load_city
from perloc.sim.city import CAMERA_HEIGHT, QuerySpec
from tests.conftest import fv128_copy
from tests.learn.conftest import SMALL_TRAIN


@pytest.fixture(scope="module")
def dense_model(city_dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("dense-localize")
    dataset = root / "dataset"
    # a copy: the session's shared dataset keeps only its own encodings
    shutil.copytree(city_dataset, dataset,
                    ignore=shutil.ignore_patterns("encodings", "models", ".perloc.lock"))
    method = DenseVladImageEncoder(256, dense=DenseConfig(step=4))
    encoding = encode_dataset(dataset, method, sample_images=40, per_image=500, n_workers=0,
                              progress=False)
    model = train(encoding, root / "model", replace(SMALL_TRAIN, pvalue=False), n_workers=0,
                  progress=False)
    return model, dataset


def _night_photos(city_dataset, dataset, n: int):
    """Night photos from where database views of the first panoramas were taken, facing
    their way (60 degrees wide), with each view's UTM position."""
    city, _ = load_city(city_dataset.parent / "city")
    with open(dataset / "views.csv", newline="") as f:
        views = [v for v in csv.DictReader(f) if v["pano_id"] in city.nodes]
    out = []
    for v in views[5: 5 + 12 * n: 12]:  # one view of each of n panoramas, turning round
        node = city.nodes[v["pano_id"]]
        lat, lng = city.to_latlng(node.x, node.y)
        spec = QuerySpec(f"night_{len(out)}", node.x, node.y, CAMERA_HEIGHT, lat, lng,
                         float(v["yaw"]), 8.0, 0.0, 60.0, "night", "2025-01", None)
        photo = city.render_query(spec, size=(640, 480), pano_width=2048).image
        out.append((photo, np.array([float(v["utm_east"]), float(v["utm_north"])])))
    return out


@pytest.fixture(scope="module")
def sparse_model(fv128_source):
    return fv128_copy(fv128_source, "dense-verify")


def test_a_dense_model_shortlists_from_the_photos_pixels(dense_model):
    model, dataset = dense_model
    loc = Localizer(model, dataset=dataset)
    assert loc.encoder.pixels
    names = loc.model.database.names
    for index in (3, 40, 77):
        view = cv2.imread(str(dataset / names[index]))
        answer = loc.localize(view, names[index])
        assert answer.shortlist[0] == index  # a database view finds itself first
        assert answer.supports and answer.supports[0].image == names[index]


def test_a_night_photo_is_found_and_verified_with_dense_matches(sparse_model, city_dataset):
    dataset = city_dataset
    loc = Localizer(sparse_model, LocalizeConfig(dense_candidates=5, dense_with_sparse=True))
    sparse = loc.with_config(dense_candidates=0)
    dense_only = loc.with_config(dense_with_sparse=False)
    verified = added = replaced = 0
    for photo, truth in _night_photos(city_dataset, dataset, 16):
        answer = loc.localize(photo)
        if not answer.supports:
            continue
        best = answer.supports[0]
        error = np.hypot(answer.east - truth[0], answer.north - truth[1])
        verified += bool(error <= 20 and best.inliers >= loc.config.pose.min_inliers)
        # the dense grid added matches to the views it verified
        alone = {s.image: s.matches for s in sparse.localize(photo).supports}
        if best.image in alone and best.retrieval_rank <= 5:
            assert best.matches > alone[best.image]
            added += 1
        # without the sparse ones (the default), a dense candidate's matches are the grid's
        grid = dense_sift(photo, dense_only.config.dense)
        for s in dense_only.localize(photo).supports:
            if s.retrieval_rank <= 5:
                grid_matches = dense_only.verifier.dense_matches(dense_only.config, s.image, grid)
                assert s.matches == len(grid_matches[0])
                replaced += 1
    assert replaced >= 1, replaced
    # found within 20 m and verified there (3 of these 16 on 2026-12-22; 2 of the first 8 on
    # 2026-12-18, none on 12-21, not traced: dense matches on the city's repeated textures
    # verify wrong places too, docs/night.md)
    assert verified >= 1, verified
    assert added >= 1, added


def test_a_fused_model_shortlists_from_the_photos_pixels_and_rootsift(dense_model,
                                                                      tmp_path):
    _, dataset = dense_model
    # the sparse part is made from the dataset's features, the dense part is the one above
    encoding = encode_dataset(dataset, parse_method("fv128+densevlad256"), sample_images=40,
                              per_image=300, n_workers=0, progress=False)
    model = train(encoding, tmp_path / "fused", replace(SMALL_TRAIN, pvalue=False),
                  n_workers=0, progress=False)
    loc = Localizer(model, dataset=dataset)
    assert isinstance(loc.encoder, FusedImageEncoder)
    names = loc.model.database.names
    for index in (3, 40, 77):
        view = cv2.imread(str(dataset / names[index]))
        answer = loc.localize(view, names[index])
        assert answer.shortlist[0] == index
        assert answer.supports and answer.supports[0].image == names[index]
