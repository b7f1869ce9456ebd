"""The perloc dataset format: what ``perloc collect`` writes.

    DIR/
      dataset.json            manifest: perloc version, crawl parameters, counts
      panoramas.csv           one row per panorama (ids, lat/lng, UTM, elevation,
                              heading, date, links, temporal links, zoom, size, files)
      views.csv               one row per perspective view
      panoramas.geojson       the panoramas as GeoJSON points (for maps)
      panoramas/<id>.jpg      stitched equirectangular image
      panoramas/<id>_depth.npz  decoded depth model: labels (uint8 HxW), planes (float32 Nx4)
      views/@...@.jpg         perspective cut-outs, named by the @UTM@ convention
                              (perloc.geo.naming); with depth, @...@depth@.npy
      crawl_state.sqlite      the crawler's state (not part of the dataset)

Tables are sorted by pano id (and view index), so two crawls of the same
area give byte-identical files whatever their order of work.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from perloc import __version__
from perloc.collect.cutouts import (
    DEFAULT_FOV,
    DEFAULT_PITCHES,
    DEFAULT_SIZE,
    DEFAULT_YAW_COUNT,
    CutoutPlan,
    View,
    default_views,
)
from perloc.collect.depth import DepthModel
from perloc.collect.streetview import PanoMetadata
from perloc.geo.naming import to_utm, view_file_name
from perloc.geo.views import PANO_FIELDS, VIEW_FIELDS
from perloc.io import atomic_write_bytes, atomic_write_json, atomic_write_text, write_image
from perloc.layout import (
    DATASET_MANIFEST,
    PANORAMAS_GEOJSON,
    PANORAMAS_TABLE,
    VIEWS_TABLE,
)


@dataclass(frozen=True)
class ViewConfig:
    yaws: int | tuple[float, ...] = DEFAULT_YAW_COUNT  # the thesis' views (perloc.collect.cutouts)
    pitches: tuple[float, ...] = DEFAULT_PITCHES
    fov: float = DEFAULT_FOV
    size: tuple[int, int] = DEFAULT_SIZE
    depth: bool = False
    depth_dtype: str = "float16"
    enabled: bool = True

    def views(self) -> list[View]:
        yaws = self.yaws if isinstance(self.yaws, int) else list(self.yaws)
        return default_views(yaws, self.pitches, self.fov, self.size)


# The views the benchmark's frozen settings were chosen on (perloc/pipeline/tuning100.json):
# 12 yaws at pitch 8, 640x480 at 90 degrees, from zoom 2. The benchmark, the demo, perloc
# scale and perloc build cut them, so that the settings apply to what they were chosen on
# (ViewConfig's own defaults, and perloc collect's, are the thesis': pitches 4 and 28,
# 1024x768, zoom 3)
SETTINGS_VIEWS = ViewConfig(yaws=12, pitches=(8.0,), size=(640, 480))
SETTINGS_ZOOM = 2


def _npz(**arrays: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def timestamp(meta: PanoMetadata) -> str:
    if meta.year is None:
        return ""
    return f"{meta.year:04d}{meta.month:02d}" if meta.month else f"{meta.year:04d}"


def save_panorama(out: Path, meta: PanoMetadata, image: np.ndarray, model: DepthModel | None,
                  views: ViewConfig, plans: dict) -> tuple[list[str], list[dict]]:
    """Write one panorama's files (atomically); return their paths and its view rows."""
    files = [f"panoramas/{meta.pano_id}.jpg"]
    write_image(out / files[0], image)
    if model is not None:
        files.append(f"panoramas/{meta.pano_id}_depth.npz")
        atomic_write_bytes(out / files[-1], _npz(labels=model.labels, planes=model.planes))
    rows: list[dict] = []
    if not views.enabled:
        return files, rows
    key = image.shape[:2]
    plan = plans.setdefault(key, CutoutPlan(image.shape[1], image.shape[0]))
    stamp = timestamp(meta)
    for index, view in enumerate(views.views()):
        name = view_file_name(meta.lat, meta.lng, meta.pano_id, index, view.yaw, view.pitch,
                              timestamp=stamp)
        write_image(out / "views" / name, plan.cut_image(image, meta.heading, view), quality=95)
        files.append(f"views/{name}")
        row = {"file": f"views/{name}", "pano_id": meta.pano_id, "index": index,
               "yaw": view.yaw, "pitch": view.pitch, "fov": view.fov, "width": view.width,
               "height": view.height, "depth_file": ""}
        if views.depth and model is not None:
            depth = plan.cut_depth(model, meta.heading, view).astype(views.depth_dtype)
            dname = view_file_name(meta.lat, meta.lng, meta.pano_id, index, view.yaw,
                                   view.pitch, timestamp=stamp, note="depth", extension=".npy")
            atomic_write_bytes(out / "views" / dname, _npy(depth))
            files.append(f"views/{dname}")
            row["depth_file"] = f"views/{dname}"
        rows.append(row)
    return files, rows


def metadata_record(meta: PanoMetadata, zoom: int, size: tuple[int, int]) -> dict:
    d = asdict(meta)
    d.pop("depth_payload")
    d["zoom"], d["size"] = zoom, list(size)
    return d


def _csv(rows: list[dict], fields: list[str]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n", extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def write_tables(out: Path, panoramas: list[tuple[str, dict, list[str]]], params: dict,
                 counts: dict) -> None:
    """panoramas.csv, views.csv, panoramas.geojson and the manifest, from the crawl records."""
    prow, vrows, features = [], [], []
    for pano_id, rec, files in sorted(panoramas):
        utm = to_utm(rec["lat"], rec["lng"])
        date = (f"{rec['year']:04d}-{rec['month']:02d}" if rec.get("month")
                else str(rec["year"]) if rec.get("year") else "")
        row = {
            "pano_id": pano_id, "lat": f"{rec['lat']:.8f}", "lng": f"{rec['lng']:.8f}",
            "utm_east": f"{utm.easting:.2f}", "utm_north": f"{utm.northing:.2f}",
            "utm_zone": utm.zone, "utm_letter": utm.letter,
            "elevation": "" if rec.get("elevation") is None else f"{rec['elevation']:.2f}",
            "heading": f"{rec['heading']:.4f}", "tilt": f"{rec['tilt']:.4f}",
            "roll": f"{rec['roll']:.4f}", "date": date,
            "links": " ".join(lk["pano_id"] for lk in rec["links"]),
            "history": " ".join(h["pano_id"] for h in rec["history"]),
            "zoom": rec["zoom"], "width": rec["size"][0], "height": rec["size"][1],
            "third_party": int(rec.get("third_party", False)),
            "copyright": rec.get("copyright") or "",
            "image": files[0] if files else "",
            "depth": next((f for f in files if f.endswith("_depth.npz")), ""),
        }
        prow.append(row)
        for v in rec.get("views", []):
            vrows.append({**v, "lat": row["lat"], "lng": row["lng"], "utm_east": row["utm_east"],
                          "utm_north": row["utm_north"], "date": date})
        features.append({"type": "Feature",
                         "geometry": {"type": "Point", "coordinates": [rec["lng"], rec["lat"]]},
                         "properties": {"pano_id": pano_id, "date": date,
                                        "heading": rec["heading"]}})
    atomic_write_text(out / PANORAMAS_TABLE, _csv(prow, PANO_FIELDS))
    atomic_write_text(out / VIEWS_TABLE, _csv(vrows, VIEW_FIELDS))
    atomic_write_text(out / PANORAMAS_GEOJSON, json.dumps(
        {"type": "FeatureCollection", "features": features}, sort_keys=True) + "\n")
    atomic_write_json(out / DATASET_MANIFEST, {"format": "perloc-dataset", "version": 1,
                                       "perloc_version": __version__, "parameters": params,
                                       "counts": {**counts, "views": len(vrows)}})
