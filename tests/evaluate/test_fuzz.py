"""Fuzz tests of the evaluate parsers: streets GeoJSON and the benchmark importers (dbStruct
.mat files, @UTM file names, frame sequences). Each may only return well-formed rows or raise
its documented error (see tests/fuzzing.py)."""

from __future__ import annotations

import io
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from scipy.io import savemat

from perloc.evaluate.importers import BenchmarkFormatError, dbstruct, sequence, standard_layout
from perloc.evaluate.streets import StreetsError, read_streets
from perloc.features.images import ImageSourceError
from tests import fuzzing as fz

pytestmark = pytest.mark.fuzz


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz-evaluate")


def _finite(*values) -> bool:
    return all(isinstance(v, float) and math.isfinite(v) for v in values)


# --- streets GeoJSON --------------------------------------------------------------------------

STREETS = {"type": "FeatureCollection", "features": [
    {"type": "Feature", "properties": {"name": "Forbes Ave"}, "geometry": {
        "type": "LineString", "coordinates": [[-80.0, 40.44], [-79.99, 40.441, 250.0]]}},
    {"type": "Feature", "geometry": {"type": "MultiLineString", "coordinates": [
        [[-80.01, 40.44], [-80.0, 40.45]], [[-80.02, 40.43], [-80.02, 40.44]]]}},
    {"type": "Feature", "geometry": {"type": "GeometryCollection", "geometries": [
        {"type": "LineString", "coordinates": [[-80.0, 40.43], [-80.01, 40.43]]},
        {"type": "Point", "coordinates": [-80.0, 40.43]}]}},
    {"type": "Feature", "geometry": None}]}


@given(st.one_of(fz.mutated_json(STREETS, 5).map(json.dumps),
                 fz.mutated_text(json.dumps(STREETS)), fz.json_values().map(json.dumps),
                 fz.nesting_bombs(), st.binary(max_size=40)))
@example('{"type": "LineString", "coordinates": [[1e400, 40], [0, 40]]}')  # OverflowError
@example('{"type": "LineString", "coordinates": [[0, 100], [0, 40]]}')  # inf metres
@example('{"type": "GeometryCollection", "geometries": ' * 2000 + "[]" + "}" * 2000)
@example("[" * 100_000)  # RecursionError
@example('{"type": "LineString", "coordinates": [[1' + "0" * 400 + ', 40], [0, 40]]}')  # 10k run
@example('{"type": "Feature", "geometry": {"type": "LineString", "coordinates": 5}}')
def test_streets(scratch, text):
    path = scratch / "streets.geojson"
    path.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8", "surrogatepass"))
    out = fz.outcome(StreetsError, read_streets, path)
    if not isinstance(out, StreetsError):
        for line in out:
            assert line.ndim == 2 and line.shape[1] == 2 and len(line) >= 2
            assert np.isfinite(line).all()


# --- dbStruct .mat files ------------------------------------------------------------------------


def _cells(names: list) -> np.ndarray:
    cell = np.empty((len(names), 1), dtype=object)
    for i, n in enumerate(names):
        cell[i, 0] = np.array([n]) if isinstance(n, str) else n
    return cell


def _mat(struct: dict, compress: bool) -> bytes:
    buf = io.BytesIO()
    savemat(buf, {"dbStruct": struct}, do_compression=compress)
    return buf.getvalue()


DB = {"whichSet": "test", "dbImage": _cells(["000/a.jpg", "000/b.jpg", "000/c.jpg"]),
      "utmDb": np.array([[584550.3, 584560.0, 584570.0], [4477230.1, 4477240.0, 4477250.0]]),
      "qImage": _cells(["queries/q.jpg"]), "utmQ": np.array([[584551.0], [4477231.0]]),
      "numImages": 3, "numQueries": 1, "posDistThr": 25}
VALID_MATS = (_mat(DB, False), _mat(DB, True))

FIELD_VALUES = st.one_of(
    st.just(DB["dbImage"]), st.just(DB["utmDb"]), st.text(max_size=5),
    st.lists(st.text(max_size=5), max_size=3).map(lambda n: _cells(n) if n else np.zeros((0, 1))),
    st.lists(st.one_of(st.integers(-5, 5), st.floats(), st.text(max_size=3)), min_size=1,
             max_size=3).map(lambda v: _cells(v)),
    st.tuples(st.integers(0, 3), st.integers(0, 4)).map(lambda s: np.ones(s)),
    st.just(np.array([[np.nan, np.inf], [1.0, 2.0]])), st.integers(), st.floats(),
    st.just({"a": 1}), st.just(np.array([1 + 2j])), st.just(np.array([True])))


@st.composite
def dbstructs(draw) -> dict:
    """A dbStruct with fields left out, renamed or given values of other types."""
    struct = dict(DB)
    for key in draw(st.lists(st.sampled_from(sorted(DB)), max_size=3)):
        op = draw(st.sampled_from(["drop", "replace", "replace"]))
        if op == "drop":
            struct.pop(key, None)
        else:
            struct[key] = draw(FIELD_VALUES)
    return struct


def _write_struct(value) -> bytes:
    try:
        return _mat(value, False)
    except Exception:  # savemat cannot write it: write the plain dbStruct
        return VALID_MATS[0]


def check_rows(out) -> None:
    if isinstance(out, Exception):
        return
    for rows in out:
        for name, x, y in rows:
            assert isinstance(name, str) and _finite(x, y), (name, x, y)


@given(st.sampled_from(VALID_MATS).flatmap(lambda m: fz.mutated_bytes(m, 4)))
@example(VALID_MATS[0][:300])
def test_dbstruct_mutated_bytes(scratch, data):
    path = scratch / "pitts.mat"
    path.write_bytes(data)
    check_rows(fz.outcome(BenchmarkFormatError, dbstruct, path))


@given(st.one_of(dbstructs().map(_write_struct),
                 st.builds(lambda v: _write_struct({"x": v}), FIELD_VALUES),
                 st.builds(lambda v: _write_struct(v), FIELD_VALUES)))
@example(_write_struct({**DB, "utmDb": np.array([[np.nan, 1, 2], [3, 4, 5]])}))
@example(_write_struct({**DB, "dbImage": _cells([1, 2, 3])}))
def test_dbstruct_contents(scratch, data):
    path = scratch / "pitts.mat"
    path.write_bytes(data)
    check_rows(fz.outcome(BenchmarkFormatError, dbstruct, path))


# --- @UTM file names and frame sequences --------------------------------------------------------

NAME = "@0584550.30@4477230.10@17@T@040.44183@-080.00204@a1@00@000@004@@@@@.jpg"
SAFE = st.text(alphabet="abcXYZ0123456789@.-_+e ", min_size=1, max_size=40)


def _folder(root: Path, names: list[str]) -> Path:
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    for n in names:
        (root / n).write_bytes(b"")
    return root


def _names(strategy) -> st.SearchStrategy[list[str]]:
    return st.lists(strategy.filter(lambda n: n not in (".", "..") and "/" not in n
                                    and "\x00" not in n),
                    min_size=1, max_size=4, unique=True)


@given(_names(st.one_of(fz.mutated_text(NAME[:-4]), SAFE).map(lambda n: n + ".jpg")))
@example(["@nan@nan@17@T@040.44183@-080.00204@@@@@@@@@.jpg"])  # NaN metres
@example(["@1e999@0@17@T@040.44183@-080.00204@@@@@@@@@.jpg"])  # inf metres
@example(["\n.jpg"])  # a message of two lines (10k run)
def test_utm_names(scratch, names):
    for sub in ("database", "queries"):
        _folder(scratch / "layout" / sub, names)
    check_rows(fz.outcome((BenchmarkFormatError, ImageSourceError), standard_layout,
                          scratch / "layout"))


STEPS = st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True),
                  st.sampled_from([0.0, -1.0, 1e-320]))


@given(_names(st.one_of(SAFE, st.builds("images-{:05d}".format, st.integers(0, 10 ** 6)),
                        st.just("9" * 200))
              .map(lambda n: n + ".png")), STEPS)
@example(["images-00010.png"], 0.0)  # ZeroDivisionError
@example(["1.png", "2.png"], 1e-320)  # positions of 1e320: inf
@example(["1.png", "2.png"], float("nan"))
@example(["a\nb.png"], None)  # a message of two lines
def test_sequence(scratch, names, step):
    folder = _folder(scratch / "sequence", names)
    out = fz.outcome((BenchmarkFormatError, ImageSourceError), sequence, folder, step=step)
    if not isinstance(out, Exception):
        assert all(isinstance(n, str) and _finite(x, y) for n, x, y in out), out
