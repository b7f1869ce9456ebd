"""``perloc sim build``: write a city's definition, ground truth and query photos to a folder.

The folder is what ``perloc sim serve DIR`` serves: the definition is small and
everything else is derived from it (images are rendered on request and cached
under ``DIR/cache``).

    city.json         the configuration (seed, size, captures)
    panoramas.csv     every panorama: id, capture date, position, heading, links
    queries.csv       query photos: file, true position, yaw, pitch, roll, fov, condition
    queries/*.jpg     the query photos
    streets.geojson   the street centre lines (LineStrings), drawn under score maps
    preview.png       one rendered panorama, to look at
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from tqdm import tqdm

from perloc.errors import PerlocError
from perloc.io import atomic_write_json, atomic_write_text, write_image
from perloc.sim.city import City, CityConfig

CITY_FILE = "city.json"
STREETS_FILE = "streets.geojson"


class CityError(PerlocError):
    """A city folder or seed that cannot be used."""


def _csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def panorama_table(city: City) -> list[dict]:
    rows = []
    for pid, node in sorted(city.nodes.items(), key=lambda kv: (kv[1].capture, kv[0])):
        lat, lng = city.to_latlng(node.x, node.y)
        cap = city.config.captures[node.capture]
        rows.append({"pano_id": pid, "date": cap.date, "capture": node.capture,
                     "x": f"{node.x:.3f}", "y": f"{node.y:.3f}", "lat": f"{lat:.8f}",
                     "lng": f"{lng:.8f}", "heading": f"{node.heading:.2f}",
                     "links": " ".join(node.links), "history": " ".join(node.history)})
    return rows


def streets_geojson(city: City) -> dict:
    """The city's street centre lines as a GeoJSON FeatureCollection of LineStrings."""
    features = []
    for a, b in city.streets():
        coords = [[round(lng, 8), round(lat, 8)] for lat, lng in
                  (city.to_latlng(*a), city.to_latlng(*b))]
        features.append({"type": "Feature", "properties": {},
                         "geometry": {"type": "LineString", "coordinates": coords}})
    return {"type": "FeatureCollection", "features": features}


def build_city(config: CityConfig, out: str | Path, n_queries: int = 0,
               query_pano_width: int = 4096, progress: bool = True) -> City:
    out = Path(out)
    city = City(config)
    atomic_write_json(out / CITY_FILE, config.to_json())
    atomic_write_text(out / "panoramas.csv", _csv(panorama_table(city)))
    atomic_write_json(out / STREETS_FILE, streets_geojson(city))
    first = min(city.nodes, key=lambda p: (city.nodes[p].capture, p))
    write_image(out / "preview.png", city.render(first, 2))
    if n_queries:
        write_queries(city, out, n_queries, query_pano_width=query_pano_width,
                      progress=progress)
    return city


def write_queries(city: City, out: str | Path, n: int, folder: str = "queries",
                  stream: int = 5, query_pano_width: int = 4096, size: tuple[int, int] = (640, 480),
                  progress: bool = True) -> Path:
    """Render ``n`` query photos of ``city`` into ``out/folder/`` and their truth into
    ``out/folder.csv`` (file, position, yaw, pitch, roll, fov, condition); its path.

    ``stream`` 5 gives the reported queries; other streams give other photos of the same
    city, e.g. tuning queries for settings and confidence maps.
    """
    out = Path(out)
    rows = []
    prefix = "query" if folder == "queries" else folder.rstrip("s")
    photos = city.queries(n, size=size, pano_width=query_pano_width, stream=stream,
                          prefix=prefix)
    for q in tqdm(photos, total=n, desc=f"{prefix} photos", disable=not progress):
        write_image(out / folder / f"{q.name}.jpg", q.image)
        rows.append({"file": f"{folder}/{q.name}.jpg", "lat": f"{q.lat:.8f}",
                     "lng": f"{q.lng:.8f}", "x": f"{q.x:.3f}", "y": f"{q.y:.3f}",
                     "height": f"{q.height:.2f}", "yaw": f"{q.yaw:.2f}",
                     "pitch": f"{q.pitch:.2f}", "roll": f"{q.roll:.2f}",
                     "fov": f"{q.fov:.2f}", "condition": q.condition, "date": q.date,
                     "occluded": int(q.occluded)})
    return atomic_write_text(out / f"{folder}.csv", _csv(rows))


def load_city(source: str | Path) -> tuple[City, Path | None]:
    """A city from a folder written by :func:`build_city`, or from a seed number."""
    text = str(source)
    if text.lstrip("-").isdigit():
        return City(CityConfig(seed=int(text))), None
    folder = Path(source)
    path = folder / CITY_FILE
    if not path.is_file():
        raise CityError(f"{folder}: not a city folder (no {CITY_FILE}) and not a seed number")
    try:
        config = CityConfig.from_json(json.loads(path.read_text()))
    except (ValueError, TypeError, KeyError) as exc:
        raise CityError(f"{path}: not a valid city definition ({exc})") from None
    return City(config), folder
