"""Corrupt inputs to every step: refused with one line naming the file; nothing changed.

Each case copies what the step reads, damages one file, runs the step through the
command line and checks the exit code, the message and that the folders it could
write are byte for byte as they were."""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest

from perloc.cli import main
from perloc.io import file_digest, write_npz
from perloc.layout import LOCK_FILE
from tests.learn.conftest import SMALL_TRAIN

TRAIN = ["--negatives", str(SMALL_TRAIN.negatives.count), "--negative-radius",
         str(SMALL_TRAIN.negatives.radius), "--pvalue-k", str(SMALL_TRAIN.pvalue_k)]


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != LOCK_FILE}


@pytest.fixture(scope="module")
def work(city_dataset, tmp_path_factory) -> Path:
    """A copy of the city's dataset (features, encodings) with a trained FV model."""
    root = tmp_path_factory.mktemp("corrupt")
    dataset = root / "dataset"
    shutil.copytree(city_dataset, dataset, ignore=shutil.ignore_patterns("models"))
    shutil.copytree(city_dataset.parent / "city", root / "city")
    assert main(["train", str(dataset), "--encoding", "fv128", *TRAIN]) == 0
    return root


def _refused(args: list[str], names: str, watched: list[Path], capsys) -> str:
    before = {w: _digest(w) for w in watched}
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("perloc: error: ") and "\n" not in err and "Traceback" not in err
    assert names in err, err
    for w in watched:
        assert _digest(w) == before[w], f"{w} changed"
    return err


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _foreign_h5(path: Path) -> None:
    path.unlink()
    with h5py.File(path, "w") as f:
        f.create_dataset("images", data=np.zeros((4, 4)))


def _wrong_shapes_h5(path: Path) -> None:
    with h5py.File(path, "a") as f:
        key = sorted(f.keys())[0]
        del f[key]["descriptors"]
        f[key].create_dataset("descriptors", data=np.zeros((5, 64), np.float16))


def _not_h5(path: Path) -> None:
    path.write_text("name,x,y\n")


@pytest.mark.parametrize("damage", [_truncate, _foreign_h5, _wrong_shapes_h5, _not_h5],
                         ids=["truncated", "foreign", "wrong-shapes", "not-hdf5"])
def test_encode_refuses_bad_features(damage: Callable[[Path], None], work, tmp_path, capsys):
    dataset = tmp_path / "dataset"
    shutil.copytree(work / "dataset", dataset, ignore=shutil.ignore_patterns("models"))
    damage(dataset / "features.h5")
    _refused(["encode", str(dataset), "--method", "fv128"], "features.h5",
             [dataset / "encodings"], capsys)


def _encoding_copy(work: Path, tmp_path: Path) -> Path:
    dataset = tmp_path / "dataset"
    dataset.mkdir()
    for name in ("views.csv", "panoramas.csv", "dataset.json"):
        if (work / "dataset" / name).is_file():
            shutil.copy(work / "dataset" / name, dataset / name)
    shutil.copytree(work / "dataset" / "encodings" / "fv128", dataset / "encodings" / "fv128")
    return dataset


def test_train_refuses_a_matrix_that_does_not_match_its_names(work, tmp_path, capsys):
    dataset = _encoding_copy(work, tmp_path)
    names = dataset / "encodings" / "fv128" / "names.txt"
    names.write_text("".join(names.read_text().splitlines(keepends=True)[:-3]))
    _refused(["train", str(dataset), "--encoding", "fv128", *TRAIN], "names.txt",
             [dataset], capsys)


def test_train_refuses_a_truncated_matrix(work, tmp_path, capsys):
    dataset = _encoding_copy(work, tmp_path)
    _truncate(dataset / "encodings" / "fv128" / "database.npy")
    _refused(["train", str(dataset), "--encoding", "fv128", *TRAIN], "database.npy",
             [dataset], capsys)


def _model_copy(work: Path, tmp_path: Path) -> Path:
    model = tmp_path / "model"
    shutil.copytree(work / "dataset" / "models" / "fv128", model)
    return model


def _resign(model: Path, name: str) -> None:
    """Record ``name``'s new checksum: the file is consistent with the manifest but wrong."""
    manifest = json.loads((model / "manifest.json").read_text())
    manifest["files"][name] = file_digest(model / name)
    (model / "manifest.json").write_text(json.dumps(manifest))


def _query(work: Path) -> str:
    return str(sorted((work / "city" / "queries").glob("*.jpg"))[0])


def test_query_refuses_a_changed_file(work, tmp_path, capsys):
    model = _model_copy(work, tmp_path)
    biases = np.load(model / "biases.npy")
    np.save(model / "biases.npy", biases + 1)
    _refused(["query", str(model), _query(work)], "biases.npy: missing or changed", [model],
             capsys)


@pytest.mark.parametrize("table", ["rows", "columns", "counts", "nan"])
def test_query_refuses_a_pvalue_table_of_the_wrong_shape(table, work, tmp_path, capsys):
    model = _model_copy(work, tmp_path)
    with np.load(model / "pvalue.npz") as z:
        t, counts = z["table"], z["counts"]
    if table == "rows":
        t, counts = t[:-2], counts[:-2]
    elif table == "columns":
        t = t[:, None, :]
    elif table == "counts":
        counts = counts[:-1]
    else:
        t = t.copy()
        t[0, 0] = np.nan
    write_npz(model / "pvalue.npz", table=t, counts=counts)
    _resign(model, "pvalue.npz")
    _refused(["query", str(model), _query(work), "--calibration", "pvalue"], "pvalue.npz",
             [model], capsys)


@pytest.mark.parametrize("name", ["norms.npy", "classifiers.npy"])
def test_query_refuses_classifiers_of_the_wrong_shape(name, work, tmp_path, capsys):
    model = _model_copy(work, tmp_path)
    array = np.load(model / name)
    np.save(model / name, array[:-1] if name == "norms.npy" else array[:, :-1])
    _resign(model, name)
    _refused(["query", str(model), _query(work)], name, [model], capsys)


@pytest.mark.parametrize("edit", ["no-files", "not-object", "bad-checksum-type"])
def test_query_refuses_a_broken_manifest(edit, work, tmp_path, capsys):
    model = _model_copy(work, tmp_path)
    manifest = json.loads((model / "manifest.json").read_text())
    if edit == "no-files":
        del manifest["files"]
    elif edit == "not-object":
        manifest = [manifest]
    else:
        manifest["files"]["biases.npy"] = 7
    (model / "manifest.json").write_text(json.dumps(manifest))
    _refused(["query", str(model), _query(work)], "manifest.json", [model], capsys)


def test_evaluate_refuses_queries_that_do_not_match_their_names(work, tmp_path, capsys):
    dataset = tmp_path / "dataset"
    shutil.copytree(work / "dataset", dataset)
    names = dataset / "encodings" / "fv128" / "queries" / "names.txt"
    names.write_text("".join(names.read_text().splitlines(keepends=True)[:-1]))
    out = tmp_path / "evaluation"
    _refused(["evaluate", str(dataset / "models" / "fv128"), "--queries",
              str(work / "city" / "queries.csv"), "-o", str(out)], "names.txt",
             [dataset], capsys)
    assert not out.exists() or not any(p.name != LOCK_FILE for p in out.rglob("*"))
