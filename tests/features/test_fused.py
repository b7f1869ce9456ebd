"""A fusion of encodings (fv128+densevlad64): one vector whose dot product is the sum of
its parts' similarities in units of their spread; built from the parts, stored without
pickle, and encoding a photo as the database encoded it."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from perloc.features.dense import DenseConfig
from perloc.features.encode import encode_dataset, encode_queries
from perloc.features.encoding_folder import Encoding
from perloc.features.methods import EncodeError, FusedImageEncoder, parse_method
from perloc.features.sift import SiftConfig, extract


def test_parse_method_knows_a_fusion_and_refuses_bad_ones():
    fused = parse_method("fv128+densevlad4096")
    assert type(fused) is FusedImageEncoder and fused.parts == ("fv128", "densevlad4096")
    with pytest.raises(EncodeError, match="cannot be fused"):
        parse_method("bow1k+fv128")  # sparse
    with pytest.raises(EncodeError, match="two or more different"):
        parse_method("fv128+fv128")
    with pytest.raises(EncodeError, match="--method 'fv128\\+vlad'"):
        parse_method("fv128+vlad")


@pytest.fixture(scope="module")
def fused_data(city_dataset, tmp_path_factory):
    """A copy of the dataset with the fusion of FV128 and DenseVLAD64 (its dense part made
    by the fusion: it was missing), and no dense query rows yet: made once, as it is the
    dearest encoding of these tests."""
    data = tmp_path_factory.mktemp("fused") / "data"
    shutil.copytree(city_dataset, data, symlinks=True)
    shutil.rmtree(data / "encodings" / "bow1k")
    assert not (data / "encodings" / "densevlad64").exists()
    # a 4-pixel grid (a quarter of the points) passed through the fusion to its dense part
    folder = encode_dataset(data, parse_method("fv128+densevlad64"), sample_images=60,
                            per_image=200, progress=False, n_workers=0,
                            dense=DenseConfig(step=4))
    assert Encoding.of(data, "densevlad64").encoder().dense == DenseConfig(step=4)
    return data, folder


def test_a_fusion_adds_its_parts_similarities_in_units_of_their_spread(fused_data):
    data, folder = fused_data
    enc = Encoding(folder)
    info = enc.manifest
    assert info["kind"] == "fused" and set(info["parts"]) == {"fv128", "densevlad64"}
    assert info["storage"] == "float16"
    fv = np.asarray(Encoding.of(data, "fv128").matrix(), np.float64)
    dv = np.asarray(Encoding.of(data, "densevlad64").matrix(), np.float64)
    fused = np.asarray(enc.matrix(), np.float64)
    assert fused.shape == (len(fv), fv.shape[1] + dv.shape[1])
    encoder = enc.encoder()
    w2 = np.asarray(encoder.weights_) ** 2
    # a part weighs 1 / (spread of its database similarities)
    rows = np.sort(np.random.default_rng(0).choice(len(fv), min(500, len(fv)), replace=False))
    spreads = [np.std(m[rows] @ m.T) for m in (fv, dv)]
    np.testing.assert_allclose(w2, 1 / np.asarray(spreads), rtol=1e-3)
    expected = (w2[0] * fv @ fv.T + w2[1] * dv @ dv.T) / w2.sum()
    np.testing.assert_allclose(fused @ fused.T, expected, atol=3e-3)  # float16 rows
    # a database image, encoded again as a photo, gets its own row
    names = enc.names()
    image = cv2.imread(str(data / names[3]))
    row = encoder.encode_images([image])
    np.testing.assert_allclose(row[0], fused[3], atol=2e-3)
    assert int(np.argmax(fused @ row[0])) == 3
    # as localization encodes it: from the photo and its rootSIFT, the same row
    _, desc = extract(image, SiftConfig.from_json(encoder.encoders_[0].sift_))
    np.testing.assert_allclose(encoder.encode_photo(image, desc), row, atol=1e-6)


def test_a_fusion_encodes_queries_from_its_parts_queries(city_dataset, fused_data):
    data, folder = fused_data
    queries = city_dataset.parent / "city" / "queries"  # the folder fv128's queries came from
    fused = Encoding(folder)
    # the dense part has no queries yet: the fusion encodes the photos itself
    encode_queries(fused, queries, progress=False)
    direct, names = fused.query_rows()
    assert not fused.query_manifest().get("from_parts")
    encode_queries(Encoding.of(data, "densevlad64"), queries, progress=False)
    encode_queries(fused, queries, progress=False)
    combined, again = fused.query_rows()
    assert fused.query_manifest()["from_parts"] and again == names
    np.testing.assert_allclose(combined, direct, atol=1e-6)
