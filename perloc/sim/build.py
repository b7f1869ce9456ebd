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
from collections import deque
from pathlib import Path

import numpy as np
from tqdm import tqdm

from perloc.errors import PerlocError
from perloc.io import atomic_write_json, atomic_write_text, write_image
from perloc.layout import STREETS_FILE
from perloc.sim.city import City, CityConfig
from perloc.sim.pool import city_pool, run_in_worker

CITY_FILE = "city.json"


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
               query_pano_width: int = 4096, progress: bool = True, workers: int = 1) -> City:
    out = Path(out)
    city = City(config)
    atomic_write_json(out / CITY_FILE, config.to_json())
    atomic_write_text(out / "panoramas.csv", _csv(panorama_table(city)))
    atomic_write_json(out / STREETS_FILE, streets_geojson(city))
    first = min(city.nodes, key=lambda p: (city.nodes[p].capture, p))
    write_image(out / "preview.png", city.render(first, 2))
    if n_queries:
        write_queries(city, out, n_queries, query_pano_width=query_pano_width,
                      progress=progress, workers=workers)
    return city


def write_queries(city: City, out: str | Path, n: int, folder: str = "queries",
                  stream: int = 5, query_pano_width: int = 4096, size: tuple[int, int] = (640, 480),
                  progress: bool = True, workers: int = 1) -> Path:
    """Render ``n`` query photos of ``city`` into ``out/folder/`` and their truth into
    ``out/folder.csv`` (file, position, yaw, pitch, roll, fov, condition); its path.

    ``stream`` 5 gives the reported queries; other streams give other photos of the same
    city, e.g. tuning queries for settings and confidence maps. Photos already there are
    kept (a photo is deterministic in the city, its stream and number), so an interrupted
    run resumes; ``workers`` > 1 renders in that many processes.
    """
    out = Path(out)
    prefix = "query" if folder == "queries" else folder.rstrip("s")
    specs = city.query_specs(n, stream=stream, prefix=prefix)
    todo = [q for q in specs if not (out / folder / f"{q.name}.jpg").is_file()]
    bar = tqdm(total=n, initial=n - len(todo), desc=f"{prefix} photos", disable=not progress)
    with bar:
        if workers > 1 and len(todo) > 1:
            window = deque()  # a few photos ahead of the writer: memory stays bounded
            with city_pool(city.config, workers) as pool:
                for i, q in enumerate(todo):
                    window.append((q, pool.submit(run_in_worker, _render_query, q, size,
                                                  query_pano_width)))
                    while window and (len(window) > 2 * workers or i == len(todo) - 1):
                        done, future = window.popleft()
                        write_image(out / folder / f"{done.name}.jpg", future.result())
                        bar.update(1)
        else:
            for q in todo:
                write_image(out / folder / f"{q.name}.jpg",
                            _render_query(city, q, size, query_pano_width))
                bar.update(1)
    rows = [{"file": f"{folder}/{q.name}.jpg", "lat": f"{q.lat:.8f}",
             "lng": f"{q.lng:.8f}", "x": f"{q.x:.3f}", "y": f"{q.y:.3f}",
             "height": f"{q.height:.2f}", "yaw": f"{q.yaw:.2f}",
             "pitch": f"{q.pitch:.2f}", "roll": f"{q.roll:.2f}",
             "fov": f"{q.fov:.2f}", "condition": q.condition, "date": q.date,
             "occluded": int(q.occluded)} for q in specs]
    return atomic_write_text(out / f"{folder}.csv", _csv(rows))


def _render_query(city: City, spec, size: tuple[int, int], pano_width: int) -> np.ndarray:
    return city.render_query(spec, size, pano_width).image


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
