"""Training and querying end to end on a crawled synthetic city."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp

from perloc.cli import main
from perloc.evaluate.recall import recall_at_k
from perloc.evaluate.tune import grid_search
from perloc.features.encoding_folder import Encoding, read_matrix
from perloc.io import write_npy
from perloc.learn.model import ModelError, load_model
from perloc.learn.train import train
from tests.learn.conftest import SMALL_TRAIN


def _queries(dataset, name):
    return Encoding.of(dataset, name).load_queries(dataset.parent / "city" / "queries.csv")


def test_fv_training_is_identical_on_one_or_two_workers(city_dataset, tmp_path):
    enc = city_dataset / "encodings" / "fv128"
    one = train(enc, tmp_path / "one", SMALL_TRAIN, n_workers=1, progress=False)
    two = train(enc, tmp_path / "two", SMALL_TRAIN, n_workers=2, progress=False)
    for name in ("classifiers.npy", "biases.npy", "norms.npy", "pvalue.npz", "negatives.npy"):
        assert (one / name).read_bytes() == (two / name).read_bytes(), name
    model = load_model(two)
    assert model.classifiers.weights.shape == (len(model.database), 128)
    np.testing.assert_allclose(np.linalg.norm(model.classifiers.weights, axis=1), 1, atol=1e-5)
    manifest = json.loads((two / "manifest.json").read_text())
    assert manifest["parameters"]["calibration"] == "wnorm"
    assert manifest["bytes_per_image"] > 128 * 4
    q = _queries(city_dataset, "fv128")
    for cal in ("none", "wnorm", "pvalue"):
        idx, scores = model.query(q.matrix, top=5, calibration=cal)
        assert idx.shape == (len(q.positions), 5)
        assert np.all(np.diff(scores, axis=1) <= 1e-6) or cal == "pvalue"
    # the learned classifiers find places: far better than chance on this city
    idx, _ = model.query(q.matrix, top=10, calibration="wnorm")
    r = recall_at_k(idx, model.database.positions, q.positions, (10,), 20.0)[10]
    assert r > 0.3


def test_bow_training_dual_form_and_verified_positives(city_dataset, tmp_path):
    enc = city_dataset / "encodings" / "bow1k"
    out = train(enc, tmp_path / "bow", SMALL_TRAIN, n_workers=2, progress=False)
    model = load_model(out)
    assert model.coefficients is not None and not (out / "classifiers.npy").exists()
    manifest = json.loads((out / "manifest.json").read_text())
    stats = manifest["positives"]
    assert stats["pairs_verified"] > 0 and 0 < stats["edges"] <= stats["pairs_verified"]
    with np.load(out / "positives.npz") as z:
        assert len(z["pairs"]) == len(z["matches"]) == stats["pairs_verified"]
    # dual scores (q X^T) A equal the primal scores with W = X^T A formed densely
    q = read_matrix(enc / "queries")
    x = model.database.matrix
    w = (x.T @ model.coefficients).toarray()  # (words, N), normalised columns
    np.testing.assert_allclose(np.linalg.norm(w, axis=0), 1, atol=1e-4)
    primal = q.toarray() @ w
    np.testing.assert_allclose(model.similarities(q), primal, atol=1e-5)
    # compact: the coefficient matrix costs far less than dense W would
    assert manifest["bytes_per_image"] < x.shape[1] * 4
    assert manifest["parameters"]["calibration"] == "pvalue"


def test_interrupted_training_resumes_and_gives_the_same_model(city_dataset, tmp_path):
    enc = city_dataset / "encodings" / "fv128"
    out = train(enc, tmp_path / "m", SMALL_TRAIN, n_workers=0, progress=False)
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    parts = sorted((out / "svm").glob("part-*.npz"))
    assert len(parts) >= 2
    kept = parts[0].stat().st_mtime_ns
    # as if killed during the SVM stage: no manifest, the last chunk not written
    (out / "manifest.json").unlink()
    parts[-1].unlink()
    again = train(enc, out, SMALL_TRAIN, n_workers=0, progress=False)
    assert parts[0].stat().st_mtime_ns == kept  # done chunks were not recomputed
    for name, data in before.items():
        if name not in ("manifest.json", "timings.json"):  # wall times differ
            assert (again / name).read_bytes() == data, name
    # other parameters: the chunks of the old ones are not reused
    other = train(enc, out, replace(SMALL_TRAIN, C2=0.5), n_workers=0, progress=False)
    assert (other / "biases.npy").read_bytes() != before["biases.npy"]


def test_tune_picks_the_best_grid_point(city_dataset, tmp_path):
    enc = city_dataset / "encodings" / "fv128"
    q = _queries(city_dataset, "fv128")
    out = train(enc, tmp_path / "t", SMALL_TRAIN, n_workers=0,
                select=grid_search(q, 20.0, ((0.1, 10.0), (0.01, 1.0)), progress=False),
                progress=False)
    tuning = json.loads((out / "manifest.json").read_text())["tuning"]
    assert len(tuning["grid"]) == 4
    best = max(tuning["grid"], key=lambda g: g["recall@1"])
    assert tuning["C1"] == best["C1"] and tuning["C2"] == best["C2"]
    p = json.loads((out / "manifest.json").read_text())["parameters"]
    assert (p["C1"], p["C2"]) == (best["C1"], best["C2"])


def test_cli_train_and_query(city_dataset, tmp_path, capsys):
    model = tmp_path / "cli-model"
    assert main(["train", str(city_dataset), "--encoding", "fv128", "-o", str(model),
                 "--negative-radius", "40", "--negatives", "100", "--pvalue-k", "100",
                 "--workers", "1"]) == 0
    assert "model ->" in capsys.readouterr().out
    image = sorted((city_dataset.parent / "city" / "queries").glob("*.jpg"))[0]
    assert main(["query", str(model), str(image), str(image), "--top", "3", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert len(result) == 2 and [m["rank"] for m in result[0]["matches"]] == [1, 2, 3]
    assert result[0]["matches"] == result[1]["matches"]
    assert all(m["lat"] is not None for m in result[0]["matches"])
    assert main(["query", str(model), str(image), "--top", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3 and lines[1].split()[0] == "1"


def test_bad_inputs_give_one_line_errors(city_dataset, tmp_path, capsys):
    def fails(argv, text):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and text in err, err

    empty = tmp_path / "empty"
    empty.mkdir()
    fails(["train", str(empty)], "no encodings")
    fails(["train", str(city_dataset)], "several encodings")
    fails(["train", str(city_dataset), "--encoding", "fv9"], "no encoding 'fv9'")
    fails(["train", str(city_dataset), "--encoding", "fv128", "--C1", "0"], "positive")
    # a radius wider than the city: some images have nothing to learn from
    fails(["train", str(city_dataset), "--encoding", "fv128", "--negative-radius", "5000",
           "-o", str(tmp_path / "too_wide")], "have no image farther than 5000 m")
    fails(["query", str(empty), "x.jpg"], "not a model folder")
    # a model whose encoding changed after training
    enc = tmp_path / "dataset" / "encodings" / "fv128"
    shutil.copytree(city_dataset / "encodings" / "fv128", enc)
    shutil.copy(city_dataset / "views.csv", tmp_path / "dataset" / "views.csv")
    model = train(enc, tmp_path / "model", replace(SMALL_TRAIN, pvalue=False), n_workers=0,
                  progress=False)
    garbage = tmp_path / "garbage.jpg"
    garbage.write_bytes(b"not a jpeg")
    fails(["query", str(model), str(garbage)], "not a readable image")
    fails(["query", str(model), str(tmp_path / "missing.jpg")], "no such file")
    image = sorted((city_dataset.parent / "city" / "queries").glob("*.jpg"))[0]
    fails(["query", str(model), str(image), "--calibration", "pvalue"], "without p-value")
    x = np.load(enc / "database.npy")
    # re-encoding replaces files atomically, so the model's hard links keep the old matrix
    write_npy(enc / "database.npy", x[::-1].copy())
    # ... still answers photos with what it carries, but is not evaluated against the
    # queries of the changed encoding
    assert load_model(model).database.source is None
    with pytest.raises(ModelError, match="changed since training"):
        (model / "biases.npy").write_bytes(b"changed")
        load_model(model)
    assert not sp.issparse(x)


def test_a_moved_model_folder_loads_and_answers_the_same(city_dataset, tmp_path):
    enc = city_dataset / "encodings" / "bow1k"
    model = train(enc, tmp_path / "m", replace(SMALL_TRAIN, use_positives=False),
                  n_workers=0, progress=False)
    q = _queries(city_dataset, "bow1k")
    before = load_model(model)
    assert before.database.source is not None
    idx, scores = before.query(q.matrix, top=5)
    archived = shutil.make_archive(str(tmp_path / "model"), "zip", model)
    shutil.rmtree(model)
    elsewhere = tmp_path / "elsewhere" / "deep" / "model"
    shutil.unpack_archive(archived, elsewhere)
    moved = load_model(elsewhere)
    assert moved.database.source is None  # its dataset is out of reach from there
    idx2, scores2 = moved.query(q.matrix, top=5)
    assert np.array_equal(idx, idx2) and np.array_equal(scores, scores2)
    image = sorted((city_dataset.parent / "city" / "queries").glob("*.jpg"))[0]
    from perloc.learn.query import query_images

    matches = query_images(moved, [image], top=3)[0]
    assert [m.rank for m in matches] == [1, 2, 3] and not np.isnan(matches[0].lat)
