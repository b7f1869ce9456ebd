"""Street lines to draw under score maps: a GeoJSON file of (Multi)LineStrings in lat/lng.

The synthetic city writes its streets as ``streets.geojson`` beside its query
photos; for a real city any GeoJSON export of the streets (e.g. from
OpenStreetMap) will do. Coordinates are projected to UTM, the frame of the
database positions.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from perloc.errors import PerlocError
from perloc.geo.naming import to_utm
from perloc.layout import STREETS_FILE


class StreetsError(PerlocError):
    """A streets file that cannot be read."""


def _lines(geometry: dict) -> list[list]:
    kind = geometry.get("type")
    if kind == "LineString":
        return [geometry["coordinates"]]
    if kind == "MultiLineString":
        return list(geometry["coordinates"])
    if kind == "GeometryCollection":
        return [line for g in geometry.get("geometries", []) for line in _lines(g)]
    return []  # points and polygons are not streets


def read_streets(path: str | Path) -> list[np.ndarray]:
    """Polylines, each (n, 2) UTM east/north, of every LineString in a GeoJSON file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        features = data["features"] if data.get("type") == "FeatureCollection" else [data]
        lines = []
        for f in features:
            geometry = f.get("geometry") if f.get("type") == "Feature" else f
            lines += _lines(geometry or {})
        out = []
        for line in lines:
            utm = [to_utm(float(lat), float(lng)) for lng, lat, *_ in line]
            if len(utm) >= 2:
                out.append(np.array([(u.easting, u.northing) for u in utm]))
    except OSError as exc:
        raise StreetsError(f"{path}: cannot read ({exc.strerror})") from None
    except (ValueError, KeyError, TypeError, AttributeError, OverflowError, RecursionError):
        raise StreetsError(f"{path}: not a GeoJSON file of LineStrings") from None
    return out


def default_streets(queries_csv: Path) -> Path | None:
    """The synthetic city's streets beside its query list, when they are there."""
    path = Path(queries_csv).parent / STREETS_FILE
    return path if path.is_file() else None
