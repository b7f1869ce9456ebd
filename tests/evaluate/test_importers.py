"""Importers on small files in the real layouts."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from scipy.io import savemat

from perloc.cli import main
from perloc.evaluate import importers


def _jpeg(path):
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.zeros((8, 8, 3), np.uint8))


def test_standard_layout(tmp_path):
    names = {"database": ["@0584550.30@4477230.10@17@T@040.44183@-080.00204@a1@00@000@004@@@@@.jpg",
                          "@0584560.00@4477240.00@17@T@040.44192@-080.00192@a2@01@030@004@@@@@.jpg"],
             "queries": ["@0584551.00@4477231.00@17@T@040.44184@-080.00203@@@@@@@@@.jpg"]}
    for sub, files in names.items():
        for f in files:
            _jpeg(tmp_path / "pitt" / sub / f)
    db, q = importers.standard_layout(tmp_path / "pitt")
    assert [r[1:] for r in db] == [(584550.30, 4477230.10), (584560.0, 4477240.0)]
    assert q[0][1:] == (584551.0, 4477231.0)
    assert main(["import-positions", "layout", str(tmp_path / "pitt"), "-o",
                 str(tmp_path / "out")]) == 0
    with open(tmp_path / "out" / "queries.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows == [{"file": names["queries"][0], "x": "584551.000", "y": "4477231.000"}]
    _jpeg(tmp_path / "bad" / "database" / "plain.jpg")
    _jpeg(tmp_path / "bad" / "queries" / "plain.jpg")
    assert main(["import-positions", "layout", str(tmp_path / "bad"), "-o",
                 str(tmp_path / "o2")]) == 2


def test_dbstruct_mat_in_netvlad_layout(tmp_path):
    """The fields and cell layout of NetVLAD's pitts30k_test.mat, at toy size."""
    db_names = np.empty((3, 1), dtype=object)
    for i, n in enumerate(["000/000000_pitch1_yaw1.jpg", "000/000000_pitch1_yaw2.jpg",
                           "000/000001_pitch1_yaw1.jpg"]):
        db_names[i, 0] = np.array([n])
    q_names = np.empty((1, 1), dtype=object)
    q_names[0, 0] = np.array(["queries/000_000.jpg"])
    struct = {"whichSet": "test", "dbImage": db_names,
              "utmDb": np.array([[584550.3, 584550.3, 584570.0], [4477230.1, 4477230.1, 4477250]]),
              "qImage": q_names, "utmQ": np.array([[584551.0], [4477231.0]]),
              "numImages": 3, "numQueries": 1, "posDistThr": 25, "posDistSqThr": 625,
              "nonTrivPosDistSqThr": 100}
    savemat(tmp_path / "pitts.mat", {"dbStruct": struct})
    db, q = importers.dbstruct(tmp_path / "pitts.mat")
    assert [r[0] for r in db] == ["000/000000_pitch1_yaw1.jpg", "000/000000_pitch1_yaw2.jpg",
                                  "000/000001_pitch1_yaw1.jpg"]
    assert db[2][1:] == (584570.0, 4477250.0) and q == [("queries/000_000.jpg", 584551.0,
                                                          4477231.0)]
    savemat(tmp_path / "other.mat", {"x": np.zeros(3)})
    with pytest.raises(importers.BenchmarkFormatError, match="no dbStruct"):
        importers.dbstruct(tmp_path / "other.mat")


@pytest.mark.shared
def test_nordland_frames_are_places(shared):
    folder = shared / "data/nordland_seqslam_64x32/datasets/nordland_trimmed/winter"
    rows = importers.sequence(folder)
    assert len(rows) == 2400
    assert rows[0] == ("images-00010.png", 1.0, 0.0) and rows[-1][1] == 2400.0
