"""Where each image was taken, in metres: from a dataset, a CSV of positions, or file names.

Positions are metric: UTM metres, or local metres (or frame numbers, for
sequences) from a CSV with ``x`` and ``y``. For a list of image names they
come, in this order, from a CSV the user gives, from the dataset's
``views.csv`` (UTM), or from ``@UTM_east@UTM_north@...@`` file names.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from perloc.errors import PerlocError
from perloc.geo.naming import parse_file_name, to_utm
from perloc.geo.views import read_views
from perloc.layout import VIEWS_TABLE


class PositionsError(PerlocError):
    """Positions that are missing or cannot be read."""


def _positions_of_rows(rows: list[dict], source: Path) -> dict[str, tuple[float, float]]:
    if not rows:
        return {}
    cols = rows[0].keys()
    key = next((c for c in ("file", "image", "name") if c in cols), None)
    if key is None:
        raise PositionsError(f"{source}: needs a 'file' column")
    for pair in (("utm_east", "utm_north"), ("lat", "lng")):
        if (pair[0] in cols) != (pair[1] in cols):
            raise PositionsError(f"{source}: a {pair[0]} column needs a {pair[1]} column, "
                                 "and the other way round")
    out = {}
    for r in rows:
        try:
            if "utm_east" in cols and r["utm_east"]:
                xy = (float(r["utm_east"]), float(r["utm_north"]))
            elif "lat" in cols and r["lat"]:
                utm = to_utm(float(r["lat"]), float(r["lng"]))
                xy = (utm.easting, utm.northing)
            elif "x" in cols:
                xy = (float(r["x"]), float(r.get("y") or 0.0))
            else:
                raise PositionsError(f"{source}: needs utm_east/utm_north, lat/lng or x/y "
                                     "columns")
            if not (math.isfinite(xy[0]) and math.isfinite(xy[1])):
                raise ValueError(xy)
        except (TypeError, ValueError):
            raise PositionsError(f"{source}: bad position for {r[key]!r}") from None
        out[r[key]] = xy
    return out


def row_position(row: dict) -> tuple[float, float]:
    """A table row's metric position: ``utm_east``/``utm_north``, else ``lat``/``lng`` in
    UTM metres, else ``x``/``y`` in the world's own units (frames, local metres; ``y``
    0 when absent). ValueError for a row with none of them, or not numbers."""
    if row.get("utm_east"):
        return float(row["utm_east"]), float(row["utm_north"])
    if row.get("lat"):
        utm = to_utm(float(row["lat"]), float(row["lng"]))
        return utm.easting, utm.northing
    if row.get("x") not in (None, ""):
        return float(row["x"]), float(row.get("y") or 0.0)
    raise ValueError("no utm_east/utm_north, lat/lng or x/y")


POSITION_COLUMNS = (("lat", "lng"), ("utm_east", "utm_north"), ("x",))


def positions_from_csv(path: str | Path) -> dict[str, tuple[float, float]]:
    """name -> metric position from a CSV with ``file`` and utm_east/utm_north, x/y or lat/lng."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise PositionsError(f"{path}: cannot read ({exc.strerror})") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise PositionsError(f"{path}: not a CSV text file ({exc})") from None
    return _positions_of_rows(rows, path)


def image_positions(root: str | Path, names: list[str], csv_file: str | Path | None = None
                    ) -> np.ndarray:
    """(N, 2) metric positions of ``names`` (see the module docstring for the sources)."""
    root = Path(root)
    table: dict[str, tuple[float, float]] = {}
    if csv_file is not None:
        table = positions_from_csv(csv_file)
    else:
        views = read_views(root)
        if views is not None:
            table = _positions_of_rows(views, root / VIEWS_TABLE)
    out = _by_name(names, table, ("utm_east", "utm_north"))
    missing = np.flatnonzero(np.isnan(out[:, 0]))
    if len(missing):
        raise PositionsError(f"{names[missing[0]]}: no position (not in "
                             f"{csv_file or root / VIEWS_TABLE} and not an @UTM@ file name)")
    return out


def _by_name(names: list[str], table: dict[str, tuple[float, float]],
             fields: tuple[str, str]) -> np.ndarray:
    """(N, 2) ``table[name]``, else the two ``fields`` of an @UTM@ file name, else NaN."""
    out = np.full((len(names), 2), np.nan)
    for i, name in enumerate(names):
        if name in table:
            out[i] = table[name]
            continue
        try:
            f = parse_file_name(Path(name).name)
            out[i] = float(f[fields[0]]), float(f[fields[1]])
        except (ValueError, KeyError):
            pass
    return out


def image_latlng(root: str | Path, names: list[str], csv_file: str | Path | None = None
                 ) -> np.ndarray:
    """(N, 2) lat/lng of ``names`` where known (the ``lat``/``lng`` columns of the positions
    CSV, views.csv or @UTM@ names), NaN elsewhere."""
    table = {}
    rows = read_views(root) or []
    if csv_file is not None:
        try:
            with open(csv_file, newline="") as f:
                rows = list(csv.DictReader(f))
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise PositionsError(f"{csv_file}: cannot read ({exc})") from None
    for r in rows:
        r = {**r, "file": r.get("file") or r.get("image") or r.get("name")}
        try:
            table[r["file"]] = (float(r["lat"]), float(r["lng"]))
        except (KeyError, TypeError, ValueError):
            pass  # a hand-made table without lat/lng: unknown, as the docstring says
    return _by_name(names, table, ("lat", "lng"))
