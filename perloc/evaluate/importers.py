"""Positions of database and query images from the standard benchmark layouts.

Each importer gives rows ``(file, x, y)`` in metres (UTM) or, for sequences, in
frames; :func:`write_positions` writes them as the CSV that ``perloc train
--positions`` and ``perloc evaluate --queries`` read.

- ``layout``: ``ROOT/database/`` and ``ROOT/queries/`` with positions in
  ``@UTM_east@UTM_north@...@`` file names (Pittsburgh 250k, Tokyo 24/7 style).
- ``dbstruct``: the ``dbStruct`` ``.mat`` files of the Pittsburgh/Tokyo
  benchmarks (NetVLAD's format: image names and 2 x N UTM coordinates).
- ``sequence``: frames of a route (e.g. Nordland), place = frame number; the
  threshold of ``perloc evaluate`` is then in frames.
"""

from __future__ import annotations

import csv
import io
import math
import re
from pathlib import Path

import numpy as np

from perloc.errors import PerlocError
from perloc.evaluate.matcheck import MatFileError, check_mat
from perloc.features.images import list_images
from perloc.geo.exif import read_gps
from perloc.geo.naming import parse_file_name, to_utm
from perloc.geo.positions import positions_from_csv
from perloc.io import atomic_write_csv, atomic_write_text

Rows = list[tuple[str, float, float]]


class BenchmarkFormatError(PerlocError):
    """A benchmark file or folder that does not have the expected layout."""


def _shown(name: str | Path) -> str:
    """A file name for a one-line message (quoted when it holds a newline or the like)."""
    return str(name) if str(name).isprintable() else repr(str(name))


def write_positions(rows: Rows, path: str | Path) -> Path:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["file", "x", "y"])
    w.writerows((f, f"{x:.3f}", f"{y:.3f}") for f, x, y in rows)
    return atomic_write_text(path, buf.getvalue())


def utm_names(folder: Path, prefix: str = "") -> Rows:
    _, names = list_images(folder)
    rows = []
    for n in names:
        try:
            f = parse_file_name(Path(n).name)
            east, north = float(f["utm_east"]), float(f["utm_north"])
            if not (math.isfinite(east) and math.isfinite(north)):
                raise ValueError(f)
            rows.append((prefix + n, east, north))
        except (ValueError, KeyError):
            raise BenchmarkFormatError(
                f"{_shown(folder / n)}: not an @UTM_east@UTM_north@...@ file name") from None
    return rows


def standard_layout(root: str | Path) -> tuple[Rows, Rows]:
    """(database rows, query rows) of ``ROOT/database`` and ``ROOT/queries``."""
    root = Path(root)
    for sub in ("database", "queries"):
        if not (root / sub).is_dir():
            raise BenchmarkFormatError(
                f"{root}: no {sub}/ folder (expected ROOT/database and ROOT/queries)")
    return utm_names(root / "database"), utm_names(root / "queries")


def dbstruct(path: str | Path) -> tuple[Rows, Rows]:
    """(database rows, query rows) of a ``dbStruct`` .mat file."""
    from scipy.io import loadmat


    path = Path(path)
    try:
        check_mat(path)  # a corrupted file can crash scipy's reader (a segfault)
    except MatFileError as exc:
        raise BenchmarkFormatError(str(exc)) from None
    try:
        mat = loadmat(path)
    except (OSError, ValueError, TypeError, NotImplementedError) as exc:
        raise BenchmarkFormatError(f"{path}: not a readable .mat file ({exc})") from None
    if "dbStruct" not in mat:
        raise BenchmarkFormatError(f"{path}: no dbStruct variable")
    if mat["dbStruct"].dtype.names is None or mat["dbStruct"].shape != (1, 1):
        raise BenchmarkFormatError(f"{path}: dbStruct is not a 1x1 struct")
    s = mat["dbStruct"][0, 0]
    fields = s.dtype.names or ()
    need = ("dbImage", "utmDb", "qImage", "utmQ")
    if not all(f in fields for f in need):
        raise BenchmarkFormatError(f"{path}: dbStruct lacks {[f for f in need if f not in fields]}")

    def names(cell) -> list[str]:
        return [str(c[0][0] if c.ndim and c.size and c[0].ndim else c[0]) for c in cell.ravel()]

    def rows(cell, utm) -> Rows:
        try:
            n = names(cell)
        except (IndexError, TypeError, AttributeError):
            raise BenchmarkFormatError(f"{path}: image names that are not a cell of "
                                       "strings") from None
        if not isinstance(utm, np.ndarray) or utm.shape != (2, len(n)):
            raise BenchmarkFormatError(
                f"{path}: {len(n)} images but a UTM array of shape {utm.shape}")
        try:
            out = [(a, float(e), float(b)) for a, e, b in zip(n, utm[0], utm[1], strict=True)]
        except (TypeError, ValueError):
            raise BenchmarkFormatError(f"{path}: UTM coordinates that are not numbers") from None
        if not all(math.isfinite(e) and math.isfinite(b) for _, e, b in out):
            raise BenchmarkFormatError(f"{path}: a UTM coordinate that is not a finite number")
        return out

    return rows(s["dbImage"], s["utmDb"]), rows(s["qImage"], s["utmQ"])


def sequence(folder: str | Path, pattern: str = r"(\d+)", step: float | None = None) -> Rows:
    """Rows of a frame sequence: x = the frame number in the file name (divided by ``step``,
    by default the smallest gap between numbers, so consecutive frames are 1 apart)."""
    _, names = list_images(folder)
    numbers = []
    for n in names:
        m = re.findall(pattern, Path(n).stem)
        if not m:
            raise BenchmarkFormatError(f"{_shown(n)}: no frame number in the name")
        numbers.append(float(m[-1]))
    if step is None:
        ordered = sorted(set(numbers))
        gaps = [b - a for a, b in zip(ordered, ordered[1:], strict=False)]
        step = min(gaps) if gaps else 1.0
    if not (math.isfinite(step) and step > 0):
        raise BenchmarkFormatError(f"--step {step}: the frame-number step must be a positive "
                                   "number")
    rows = [(n, v / step, 0.0) for n, v in zip(names, numbers, strict=True)]
    if not all(math.isfinite(x) for _, x, _ in rows):
        raise BenchmarkFormatError(f"{folder}: frame numbers / step {step} are too large")
    return rows


def exif_gps(folder: str | Path) -> list[tuple[str, float, float]]:
    """Rows ``(file, lat, lng)`` of a folder of photos from their EXIF GPS fixes (a phone's
    photos); a photo without one is named."""
    root, names = list_images(folder)
    rows = []
    for n in names:
        fix = read_gps(root / n)
        if fix is None:
            raise BenchmarkFormatError(f"{_shown(root / n)}: no EXIF GPS position (give "
                                       "--positions CSV or --sequence)")
        rows.append((n, fix.lat, fix.lng))
    return rows


# where a folder's positions come from (perloc build --images): the first that applies
POSITION_SOURCES = ("csv", "utm-names", "exif", "sequence")


def folder_positions(folder: str | Path, source: str | None = None,
                     csv_file: str | Path | None = None, step: float | None = None
                     ) -> tuple[list[dict], str]:
    """Rows ``{file, x, y, lat, lng}`` of every image in ``folder`` (``lat``/``lng`` "" where
    the world is not geographic) and the source used: ``csv`` (a CSV with ``file`` and
    lat/lng, utm_east/utm_north or x/y), ``utm-names`` (``@UTM_east@UTM_north@`` names, a
    VPR-methods-evaluation folder), ``exif`` or ``sequence`` (frame numbers in the names).
    ``source`` None: the CSV when given, else @UTM@ names, else EXIF when every photo has it;
    a sequence is asked for, never guessed (any name holds a number)."""
    if source is None:
        source = "csv" if csv_file is not None else None
    _, names = list_images(folder)
    if source is None:
        for candidate, reader in (("utm-names", utm_names), ("exif", exif_gps)):
            try:
                reader(Path(folder))
            except BenchmarkFormatError:
                continue
            source = candidate
            break
        else:
            raise BenchmarkFormatError(
                f"{folder}: no positions in the file names (@UTM_east@UTM_north@) nor in EXIF; "
                "give --positions CSV, or --sequence for frames of a route")
    if source not in POSITION_SOURCES:
        raise BenchmarkFormatError(f"{source}: not a position source "
                                   f"({', '.join(POSITION_SOURCES)})")
    if source == "csv":
        if csv_file is None:
            raise BenchmarkFormatError("positions from a CSV need the CSV (--positions)")
        table = positions_from_csv(csv_file)
        with open(csv_file, newline="") as f:
            given = {r.get("file") or r.get("image") or r.get("name"): r
                     for r in csv.DictReader(f)}
        missing = [n for n in names if n not in table]
        if missing:
            raise BenchmarkFormatError(f"{_shown(missing[0])}: in {folder} but not in {csv_file} "
                                       f"({len(missing)} images have no position)")
        out = []
        for n in names:
            r = given[n]
            lat, lng = (r.get("lat") or "", r.get("lng") or "")
            out.append({"file": n, "x": table[n][0], "y": table[n][1], "lat": lat, "lng": lng})
        return out, source
    if source == "exif":
        out = []
        for n, lat, lng in exif_gps(folder):
            utm = to_utm(lat, lng)
            out.append({"file": n, "x": utm.easting, "y": utm.northing, "lat": f"{lat:.8f}",
                        "lng": f"{lng:.8f}"})
        return out, source
    rows = utm_names(Path(folder)) if source == "utm-names" else sequence(folder, step=step)
    return [{"file": n, "x": x, "y": y, "lat": "", "lng": ""} for n, x, y in rows], source


def write_position_table(rows: list[dict], path: str | Path) -> Path:
    """The rows of :func:`folder_positions` as a positions CSV (file, x, y, lat, lng)."""
    return atomic_write_csv(path, [{**r, "x": f"{float(r['x']):.3f}",
                                     "y": f"{float(r['y']):.3f}"} for r in rows],
                            ["file", "x", "y", "lat", "lng"])
