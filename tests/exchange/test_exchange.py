"""``perloc export`` for VPR-methods-evaluation and hloc: a VME round trip where the
"external model" is perloc's own FV written as VME writes descriptors ranks as perloc
does; the hloc files have hloc's shapes and dtypes; bad imports are one line, exit 2."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from perloc.cli import main
from perloc.features.encode import encode_queries
from perloc.features.encoding_folder import Encoding
from perloc.geo.naming import parse_file_name
from perloc.layout import LOCK_FILE


def _glob_order(folder: Path) -> list[str]:
    """VME's order without its paths file: a sorted recursive glob of the JPEGs."""
    return sorted(str(p) for p in folder.rglob("*.jpg"))


@pytest.fixture(scope="module")
def dataset(city_dataset, tmp_path_factory) -> Path:
    """A copy of the session's crawled city without its models (imports write into it)."""
    out = tmp_path_factory.mktemp("exchange") / "dataset"
    shutil.copytree(city_dataset, out, ignore=shutil.ignore_patterns("models", LOCK_FILE))
    return out


@pytest.fixture(scope="module")
def queries_csv(city_dataset) -> Path:
    return city_dataset.parent / "city" / "queries.csv"


def _ranking(db: np.ndarray, q: np.ndarray) -> np.ndarray:
    return np.argsort(-(np.asarray(q, np.float64) @ np.asarray(db, np.float64).T), axis=1,
                      kind="stable")[:, :10]


def test_vme_round_trip_ranks_as_perloc(dataset, queries_csv, tmp_path, capsys):
    out = tmp_path / "vme"
    assert main(["export", str(dataset), "--format", "vme", str(out),
                 "--queries", str(queries_csv)]) == 0
    assert "--database_folder" in capsys.readouterr().out
    db_files = (out / "database_images_paths.txt").read_text().split()
    q_files = (out / "queries_images_paths.txt").read_text().split()
    # VME's two orders agree: its paths files and its glob
    assert [str(out / "database" / f) for f in db_files] == _glob_order(out / "database")
    assert [str(out / "queries" / f) for f in q_files] == _glob_order(out / "queries")
    with open(queries_csv, newline="") as f:
        rows = {r["file"]: r for r in csv.DictReader(f)}
    assert len(q_files) == len(rows)
    # what VME reads from a name: UTM east and north, here those of the true position
    from perloc.geo.naming import to_utm

    q_names = (out / "perloc_queries_names.txt").read_text().split()
    for vme, name in zip(q_files, q_names, strict=True):
        r = rows[f"queries/{name}"] if f"queries/{name}" in rows else rows[name]
        utm = to_utm(float(r["lat"]), float(r["lng"]))
        e, n = (float(vme.split("@")[i]) for i in (1, 2))
        assert abs(e - utm.easting) < 0.01 and abs(n - utm.northing) < 0.01
    assert all(parse_file_name(f)["utm_east"] for f in db_files)
    assert (out / "database" / db_files[0]).stat().st_nlink >= 2  # a hard link, not a copy

    # the "external model": perloc's FV128, written as VME writes its descriptors
    fv = Encoding.of(dataset, "fv128")
    if not fv.has_queries:
        encode_queries(fv, queries_csv.parent / "queries")
    index = {n: i for i, n in enumerate(fv.names())}
    db_names = (out / "perloc_database_names.txt").read_text().split()
    matrix = np.asarray(fv.matrix(), np.float32)
    np.save(tmp_path / "database_descriptors.npy", matrix[[index[n] for n in db_names]])
    q_matrix, q_own = fv.query_rows()
    q_index = {Path(n).name: i for i, n in enumerate(q_own)}
    np.save(tmp_path / "queries_descriptors.npy",
            np.asarray(q_matrix, np.float32)[[q_index[Path(n).name] for n in q_names]])
    assert main(["encode", str(dataset), "--import", str(tmp_path / "database_descriptors.npy"),
                 "--names", str(out / "perloc_database_names.txt"), "--name", "vme"]) == 0
    assert main(["encode", str(dataset), "--import", str(tmp_path / "queries_descriptors.npy"),
                 "--names", str(out / "perloc_queries_names.txt"), "--name", "vme",
                 "--queries", str(queries_csv.parent / "queries")]) == 0
    imported = Encoding.of(dataset, "vme")
    assert imported.names() == fv.names()
    iq, iq_names = imported.query_rows()
    assert [Path(n).name for n in iq_names] == [Path(n).name for n in q_own]
    np.testing.assert_array_equal(_ranking(imported.matrix(), iq), _ranking(matrix, q_matrix))

    # bad imports: one line, exit 2
    bad = np.load(tmp_path / "database_descriptors.npy")
    for name, array, names in [
        ("short", bad[:-1], out / "perloc_database_names.txt"),
        ("nan", np.where(np.arange(len(bad))[:, None] == 3, np.nan, bad), None),
    ]:
        np.save(tmp_path / f"{name}.npy", array)
        args = ["encode", str(dataset), "--import", str(tmp_path / f"{name}.npy"),
                "--names", str(names or out / "perloc_database_names.txt"), "--name", name]
        assert main(args) == 2, name
        err = capsys.readouterr().err.strip()
        assert err.startswith("perloc: error: ") and "\n" not in err, err
    wrong = tmp_path / "wrong_names.txt"
    wrong.write_text("".join(f"views/nope_{i}.jpg\n" for i in range(len(bad))))
    assert main(["encode", str(dataset), "--import", str(tmp_path / "database_descriptors.npy"),
                 "--names", str(wrong), "--name", "wrong"]) == 2
    assert "perloc: error: " in capsys.readouterr().err


def test_hloc_files_have_hlocs_layout(dataset, queries_csv, tmp_path, capsys):
    out = tmp_path / "hloc"
    model = tmp_path / "fv128"
    assert main(["train", str(dataset), "--encoding", "fv128", "-o", str(model), "--negatives",
                 "40", "--negative-radius", "40", "--pvalue-k", "100"]) == 0
    assert main(["export", str(dataset), "--format", "hloc", str(out), "--queries",
                 str(queries_csv), "--shortlist", str(model), "--top", "5"]) == 0
    assert "pairs" in capsys.readouterr().out
    n_queries = sum(1 for _ in open(queries_csv)) - 1
    with h5py.File(out / "features.h5", "r") as h5:
        names = []
        h5.visititems(lambda k, v: names.append(k) if isinstance(v, h5py.Group)
                      and "keypoints" in v else None)
        assert len(names) == len(Encoding.of(dataset, "fv128").names()) + n_queries
        for name in names[:5] + names[-5:]:
            g = h5[name]
            kp, desc, scores = g["keypoints"], g["descriptors"], g["scores"]
            assert kp.dtype == np.float32 and kp.ndim == 2 and kp.shape[1] == 2
            assert desc.dtype == np.float32 and desc.shape == (128, kp.shape[0])
            assert scores.shape == (kp.shape[0],)
            w, h = g["image_size"][()]
            assert (out / "images" / name).is_file()
            if len(kp):
                assert (kp[()] >= -0.5).all() and (kp[:, 0] < w).all() and (kp[:, 1] < h).all()
    pairs = [line.split() for line in (out / "pairs.txt").read_text().splitlines()]
    assert len(pairs) == 5 * n_queries
    assert all((out / "images" / a).is_file() and (out / "images" / b).is_file()
               for a, b in pairs)
    # the pairs are perloc's shortlist: the model's own top 5 for the first query
    from perloc.learn.query import query_images

    first = pairs[0][0]
    top = query_images(model, [queries_csv.parent / first], top=5)[0]
    assert [b for a, b in pairs if a == first] == [m.image for m in top]
    # a shortlist without query photos, and a dataset without features: one line, exit 2
    assert main(["export", str(dataset), "--format", "hloc", str(tmp_path / "x"),
                 "--shortlist", str(model)]) == 2
    assert "needs the query photos" in capsys.readouterr().err
