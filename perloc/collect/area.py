"""Areas of interest: a circle, a lat/lng box, or a GeoJSON polygon.

Panoramas outside the area are neither saved nor expanded by the crawler.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from perloc.errors import PerlocError

EARTH_RADIUS = 6_371_008.8  # mean radius, metres


class AreaError(PerlocError):
    """An area of interest that is empty or cannot be read."""


def haversine(lat1: float, lng1: float, lat2: float, lng2: float) -> float:
    """Great-circle distance in metres (good to ~0.5% for the radii crawls use)."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lng2 - lng1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS * math.asin(math.sqrt(min(1.0, a)))


class Area:
    def centre(self) -> tuple[float, float]:
        """A (lat, lng) inside or at the middle of the area: where a crawl of it starts."""
        raise NotImplementedError

    def contains(self, lat: float, lng: float) -> bool:
        raise NotImplementedError

    def to_json(self) -> dict:
        raise NotImplementedError


@dataclass(frozen=True)
class Circle(Area):
    lat: float
    lng: float
    radius: float  # metres

    def __post_init__(self) -> None:
        if not self.radius > 0:
            raise AreaError(f"circle radius {self.radius} m: the area is empty (must be > 0)")
        _check_latlng(self.lat, self.lng, "circle centre")

    def contains(self, lat: float, lng: float) -> bool:
        return haversine(self.lat, self.lng, lat, lng) <= self.radius

    def centre(self) -> tuple[float, float]:
        return self.lat, self.lng

    def to_json(self) -> dict:
        return {"type": "circle", "lat": self.lat, "lng": self.lng, "radius": self.radius}


@dataclass(frozen=True)
class Box(Area):
    south: float
    west: float
    north: float
    east: float

    def __post_init__(self) -> None:
        _check_latlng(self.south, self.west, "box corner")
        _check_latlng(self.north, self.east, "box corner")
        if not (self.south < self.north and self.west < self.east):
            raise AreaError(
                f"box {self.south},{self.west},{self.north},{self.east}: the area is empty "
                "(need south < north and west < east)"
            )

    def contains(self, lat: float, lng: float) -> bool:
        return self.south <= lat <= self.north and self.west <= lng <= self.east

    def centre(self) -> tuple[float, float]:
        return (self.south + self.north) / 2, (self.west + self.east) / 2

    def to_json(self) -> dict:
        return {"type": "box", "south": self.south, "west": self.west, "north": self.north,
                "east": self.east}


@dataclass(frozen=True)
class Polygon(Area):
    """Polygons with holes, as GeoJSON rings of (lng, lat); a point inside any polygon counts."""

    polygons: tuple[tuple[tuple[tuple[float, float], ...], ...], ...]

    def centre(self) -> tuple[float, float]:
        # the mean of the first polygon's outer ring: inside it for the convex areas people
        # draw; a crawl from a position seed finds the nearest panorama anyway
        ring = self.polygons[0][0]
        return (sum(p[1] for p in ring) / len(ring), sum(p[0] for p in ring) / len(ring))

    def contains(self, lat: float, lng: float) -> bool:
        for rings in self.polygons:
            if _in_ring(rings[0], lng, lat) and not any(_in_ring(h, lng, lat) for h in rings[1:]):
                return True
        return False

    def to_json(self) -> dict:
        return {"type": "polygon",
                "coordinates": [[list(map(list, ring)) for ring in p] for p in self.polygons]}

    @classmethod
    def from_geojson(cls, path: str | Path) -> Polygon:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except OSError as exc:
            raise AreaError(f"{path}: cannot read ({exc.strerror})") from None
        except ValueError as exc:
            raise AreaError(f"{path}: not JSON ({str(exc).split(';')[0]})") from None
        except RecursionError:
            raise AreaError(f"{path}: not JSON we can read (nested too deeply)") from None
        polygons = []
        try:
            for geom in _geometries(data):
                coords = geom.get("coordinates")
                parts = [coords] if geom.get("type") == "Polygon" else coords
                for rings in parts or []:
                    polygons.append(tuple(tuple((float(p[0]), float(p[1])) for p in ring)
                                          for ring in rings))
        except (TypeError, ValueError, IndexError, KeyError, OverflowError, RecursionError):
            raise AreaError(f"{path}: a Polygon or MultiPolygon whose coordinates are not "
                            "rings of [lng, lat]") from None
        if not polygons or any(not rings or len(rings[0]) < 4 for rings in polygons):
            raise AreaError(f"{path}: no Polygon or MultiPolygon with at least 3 corners")
        for rings in polygons:
            for lng, lat in (p for ring in rings for p in ring):
                if not (-90 <= lat <= 90 and -180 <= lng <= 180):
                    raise AreaError(f"{path}: corner [{lng}, {lat}] is not a [lng, lat]")
        return cls(tuple(polygons))


def _geometries(data: dict):
    kind = data.get("type") if isinstance(data, dict) else None
    if kind == "FeatureCollection":
        for feature in data.get("features", []):
            yield from _geometries(feature)
    elif kind == "Feature":
        yield from _geometries(data.get("geometry") or {})
    elif kind in ("Polygon", "MultiPolygon"):
        yield data
    elif kind == "GeometryCollection":
        for geom in data.get("geometries", []):
            yield from _geometries(geom)


def _in_ring(ring, x: float, y: float) -> bool:
    inside = False
    n = len(ring)
    for i in range(n):
        x1, y1 = ring[i]
        x2, y2 = ring[(i + 1) % n]
        if (y1 > y) != (y2 > y) and x < (x2 - x1) * (y - y1) / (y2 - y1) + x1:
            inside = not inside
    return inside


def _check_latlng(lat: float, lng: float, what: str) -> None:
    if not (-90 <= lat <= 90 and -180 <= lng <= 180):
        raise AreaError(f"{what} {lat},{lng}: not a latitude,longitude")


def area_from_json(d: dict) -> Area:
    kind = d.get("type")
    if kind == "circle":
        return Circle(d["lat"], d["lng"], d["radius"])
    if kind == "box":
        return Box(d["south"], d["west"], d["north"], d["east"])
    if kind == "polygon":
        return Polygon(tuple(tuple(tuple(map(tuple, ring)) for ring in p)
                             for p in d["coordinates"]))
    raise AreaError(f"unknown area type {kind!r}")
