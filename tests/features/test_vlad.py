"""VLAD and whitening (perloc.features.vlad), and the pixel encoders built on them
(densevlad, densefv): equal to plain numpy, stored without pickle, encoded from pixels on
Dask with the same result for any number of workers, resumed after an interrupt."""

from __future__ import annotations

import json
import shutil
import signal
import warnings

import cv2
import numpy as np
import pytest

from perloc.features.dense import DenseConfig
from perloc.features.encode import PIXEL_PARTS, encode_dataset, encode_queries
from perloc.features.encoding_folder import Encoding, load_encoder
from perloc.features.methods import (
    DenseFisherImageEncoder,
    DenseVladImageEncoder,
    EncodeError,
    parse_method,
)
from perloc.features.vlad import VladEncoder, Whitening
from tests.features.test_dense import texture

SMALL = DenseConfig(max_side=240, step=3)  # 12 views encode in a fraction of a second


def _direct_vlad(x: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """VLAD written out plainly: nearest word, residual sums, L2 per word, L2."""
    x, c = x.astype(np.float64), centroids.astype(np.float64)
    words = np.argmin(((x[:, None, :] - c[None]) ** 2).sum(-1), axis=1)
    v = np.zeros_like(c)
    for k in range(len(c)):
        if (words == k).any():
            v[k] = (x[words == k] - c[k]).sum(axis=0)
            v[k] /= np.linalg.norm(v[k])
    v = v.ravel()
    return v / np.linalg.norm(v)


def test_vlad_equals_a_direct_numpy_implementation():
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(12, 16))
    train = (centres[rng.integers(0, 12, 3000)] + 0.3 * rng.normal(size=(3000, 16)))
    vlad = VladEncoder(8, seed=0).fit(train.astype(np.float32))
    for n in (1, 7, 500):  # one descriptor: one block; few: empty words stay zero
        x = (centres[rng.integers(0, 12, n)] + 0.3 * rng.normal(size=(n, 16))).astype(np.float32)
        ours = vlad.transform_one(x)
        assert ours.shape == (8 * 16,) and ours.dtype == np.float32
        np.testing.assert_allclose(ours, _direct_vlad(x, vlad.centroids_), atol=1e-6)
        # the residual sums add up over chunks (one bin size at a time)
        chunks = sum(vlad.residuals(part) for part in np.array_split(x, 3))
        np.testing.assert_allclose(vlad.normalise(chunks), ours, atol=1e-6)
    assert not vlad.transform_one(np.zeros((0, 16), np.float32)).any()
    np.testing.assert_allclose(vlad.transform([x, x[:3]])[0], ours)


def test_whitening_whitens_caps_its_dimension_and_regularises():
    rng = np.random.default_rng(1)
    scales = np.geomspace(10, 0.01, 20)
    x = rng.normal(size=(400, 20)) * scales  # more vectors than dimensions
    w = Whitening(dim=8, regularisation=0.0).fit(x)
    y = (x - w.mean_) @ w.projection_.T.astype(np.float64)
    np.testing.assert_allclose(np.cov(y.T, bias=True), np.eye(8), atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(w.transform(x), axis=1), 1, atol=1e-5)
    # fewer vectors than dimensions (the Gram matrix route): the same eigenvalues as the
    # covariance's, and at most n - 1 dimensions
    few = rng.normal(size=(15, 20)) * scales
    gram = Whitening(dim=64, regularisation=0.0).fit(few)
    cov = np.linalg.eigvalsh(np.cov(few.T, bias=True))[::-1][:14]
    assert gram.dim_ == 14
    # (float32 products: the smallest within float32 precision of the largest)
    np.testing.assert_allclose(gram.eigenvalues_, cov, rtol=1e-4, atol=1e-7 * cov[0])
    # regularised: each direction's gain is 1 / sqrt(lambda + eps), eps a fraction of the
    # mean eigenvalue, so the smallest directions are no longer blown up
    reg = Whitening(dim=64, regularisation=0.1).fit(few)
    gains = np.linalg.norm(reg.projection_, axis=1)
    eps = 0.1 * reg.eigenvalues_.mean()
    np.testing.assert_allclose(gains, 1 / np.sqrt(reg.eigenvalues_ + eps), rtol=1e-4)
    plain = np.linalg.norm(gram.projection_, axis=1)
    assert plain[-1] / plain[0] > 100 > gains[-1] / gains[0]
    # arrays in, arrays out: the same projection
    again = Whitening(64, 0.1).set_arrays(**reg.arrays())
    assert np.array_equal(again.transform(few), reg.transform(few))


def _pixel_encoder(kind: str):
    if kind == "densevlad":
        return DenseVladImageEncoder(16, words=16, dense=SMALL, local_sample=20_000)
    return DenseFisherImageEncoder(16, dense=SMALL, local_sample=20_000, pca_dim=16,
                                   n_components=16, gmm_iter=20)


@pytest.mark.parametrize("kind", ["densevlad", "densefv"])
def test_pixel_encoders_round_trip_through_their_files(tmp_path, kind):
    warnings.filterwarnings("ignore")
    images = [texture(180, 240, seed=s) for s in range(10)]
    encoder = _pixel_encoder(kind)
    lists = [np.concatenate(list(encoder.describe(im))) for im in images]
    matrix = encoder.fit_encode(np.concatenate(lists)[::2], lists)
    # 10 images span 9 dimensions: the whitening keeps those, fv's PCA min(n, d) = 10
    dim = 9 if kind == "densevlad" else 10
    assert matrix.shape == (10, dim) and encoder.dim_ == dim
    enc = Encoding(tmp_path / "enc").write(encoder, matrix, [f"{i}.png" for i in range(10)])
    info = json.loads((enc.folder / "encoder.json").read_text())
    assert info["kind"] == kind and info["parameters"]["dense"]["max_side"] == 240
    with np.load(enc.folder / "encoder.npz", allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)
    loaded = load_encoder(enc.folder)
    assert type(loaded) is type(encoder) and loaded.dense == SMALL
    rows = encoder.encode_images(images[:3])
    assert np.array_equal(loaded.encode_images(images[:3]), rows)  # identical after reload
    np.testing.assert_allclose(rows, matrix[:3], atol=1e-5)  # the database's own rows
    np.testing.assert_allclose(loaded.encode(lists[:3]), rows, atol=1e-6)


def test_parse_method_knows_the_dense_encoders():
    assert parse_method("densevlad").name == "densevlad4096"
    assert parse_method("densevlad", dim=256).name == "densevlad256"
    assert parse_method("densevlad1024").dim == 1024
    assert type(parse_method("densefv")) is DenseFisherImageEncoder
    assert parse_method("densefv512").name == "densefv512"
    assert parse_method("fv128").name == "fv128" and parse_method("bow").name == "bow1k"
    for wrong in ("vlad", "densevlad-1", "densevlad4k", "dense"):
        with pytest.raises(EncodeError, match="densevlad") as err:
            parse_method(wrong)
        assert "densefv" in str(err.value)


@pytest.fixture
def pixel_dataset(view_folder, tmp_path):
    """The 12 real views (640 x 480) in a folder of their own, with no features.h5."""
    data = tmp_path / "data"
    data.mkdir()
    for p in sorted(view_folder.glob("view_*.jpg")):
        shutil.copy(p, data / p.name)
    return data


@pytest.mark.shared
def test_dense_vlad_from_pixels_is_the_same_for_any_number_of_workers(pixel_dataset,
                                                                      tmp_path):
    matrices = []
    for workers in (0, 1):
        folder = encode_dataset(pixel_dataset, _pixel_encoder("densevlad"), progress=False,
                                n_workers=workers)
        matrices.append(np.load(folder / "database.npy"))
    assert matrices[0].shape == (12, 11) and np.array_equal(matrices[0], matrices[1])
    enc = Encoding(folder)
    assert not (pixel_dataset / "features.h5").exists() and not (folder / PIXEL_PARTS).exists()
    info = enc.manifest
    assert info["kind"] == "densevlad" and info["source"] == "pixels"
    assert "11 of the 16 dimensions asked" in info["dimension_capped"]
    # DenseVLAD rows are stored at half precision (4096-D in 8 KB) and computed at full
    assert info["storage"] == "float16" and matrices[0].dtype == np.float16
    assert (folder / "database.npy").stat().st_size < 128 + 12 * 11 * 2 + 1
    assert enc.matrix().dtype == np.float32
    # a photo of a place, darker and shifted: its own view first
    queries = tmp_path / "queries"
    queries.mkdir()
    view = cv2.imread(str(pixel_dataset / "view_05.jpg"))
    moved = cv2.warpAffine((view * 0.7).astype(np.uint8), np.float32([[1, 0, 12], [0, 1, 6]]),
                           (640, 480), borderMode=cv2.BORDER_REFLECT)
    cv2.imwrite(str(queries / "moved.jpg"), moved)
    shutil.copy(pixel_dataset / "view_09.jpg", queries / "same.jpg")
    encode_queries(enc, queries, progress=False)
    q = np.load(enc.queries_folder / "database.npy")
    names = enc.names()
    best = np.argmax(q @ matrices[0].T, axis=1)
    assert [names[i] for i in best] == ["view_05.jpg", "view_09.jpg"]


@pytest.mark.shared
def test_dense_encoding_resumes_after_an_interrupt(pixel_dataset):
    encoder = _pixel_encoder("densefv")
    warnings.filterwarnings("ignore")
    reference = np.load(encode_dataset(pixel_dataset, encoder, progress=False, n_workers=0)
                        / "database.npy")
    parts = pixel_dataset / "encodings" / encoder.name / PIXEL_PARTS

    def stop(*_):  # Ctrl-C as soon as the first images' raw vectors are stored
        if parts.is_dir() and any(parts.glob("raw-*.npz")):
            raise KeyboardInterrupt

    previous = signal.signal(signal.SIGALRM, stop)
    signal.setitimer(signal.ITIMER_REAL, 0.005, 0.005)
    try:
        with pytest.raises(KeyboardInterrupt):
            encode_dataset(pixel_dataset, _pixel_encoder("densefv"), progress=False,
                           n_workers=0)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    done = sorted(p.name for p in parts.glob("raw-*.npz"))
    assert (parts / "local.npz").is_file() and 1 <= len(done) < 2  # 2 parts of 8 images
    kept = parts.with_name("kept")
    shutil.copytree(parts, kept)
    again = encode_dataset(pixel_dataset, _pixel_encoder("densefv"), progress=False,
                           n_workers=0)
    assert np.array_equal(np.load(again / "database.npy"), reference)
    assert not parts.exists()
    # the rerun used what was kept: a kept part altered changes the result
    shutil.copytree(kept, parts)
    with np.load(parts / done[0]) as z:
        altered = {k: z[k] for k in z.files}
    altered["raw"] = altered["raw"][::-1].copy()
    np.savez(parts / done[0], **altered)
    other = encode_dataset(pixel_dataset, _pixel_encoder("densefv"), progress=False,
                           n_workers=0)
    assert not np.array_equal(np.load(other / "database.npy"), reference)
