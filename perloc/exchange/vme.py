"""A perloc dataset as gmberton/VPR-methods-evaluation (VME) reads one, and the way back.

VME takes ``--database_folder`` and ``--queries_folder``: JPEG files whose names carry
UTM east and north as ``@east@north@...@.jpg``; it lists each folder with a sorted
recursive glob, or in the order of ``FOLDER_images_paths.txt`` when that file exists, and
``--save_descriptors`` writes ``database_descriptors.npy`` and ``queries_descriptors.npy``
in that order. The export writes both folders (hard links where the file system allows),
both order files, and beside them the perloc names of the same images in the same order,
so that the descriptors come back with ``perloc encode DATASET --import
database_descriptors.npy --names OUT/perloc_database_names.txt`` and, for the queries,
``--queries FOLDER --import queries_descriptors.npy --names OUT/perloc_queries_names.txt``.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from perloc.errors import PerlocError
from perloc.geo.naming import parse_file_name, view_file_name
from perloc.geo.views import read_views
from perloc.io import atomic_write_json, atomic_write_text
from perloc.layout import (
    VME_DATABASE,
    VME_DATABASE_NAMES,
    VME_MANIFEST,
    VME_QUERIES,
    VME_QUERIES_NAMES,
)
from perloc.localize.batch import read_query_table
from perloc.locks import writing


class ExportError(PerlocError):
    """An export that cannot be written as asked."""


def link(source: Path, target: Path) -> None:
    """``target`` as a hard link to ``source`` (a copy across file systems)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    if target.exists():
        if os.path.samefile(source, target):
            return
        target.unlink()
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


def _carries_utm(name: str) -> bool:
    try:
        fields = parse_file_name(Path(name).name)
        float(fields["utm_east"]), float(fields["utm_north"])
    except (ValueError, KeyError):
        return False
    return True


def database_names(dataset: Path) -> list[tuple[str, str]]:
    """(perloc name, VME file name) of every database view, in VME's order."""
    rows = read_views(dataset)
    if not rows:
        raise ExportError(f"{dataset}: not a perloc dataset (no views)")
    pairs = []
    for r in rows:
        name = r["file"]
        if _carries_utm(name):
            vme = Path(name).name
        else:  # a dataset from your own folder: its name does not carry the position
            vme = view_file_name(float(r["lat"]), float(r["lng"]), r.get("pano_id", ""),
                                 int(r.get("index") or 0), float(r.get("yaw") or 0.0),
                                 float(r.get("pitch") or 0.0), note=Path(name).stem)
        pairs.append((name, vme))
    pairs.sort(key=lambda p: p[1])
    if len({v for _, v in pairs}) != len(pairs):
        raise ExportError(f"{dataset}: two views would share one VME file name")
    return pairs


def query_names(rows: list[dict]) -> list[tuple[str, str]]:
    """(file as in the CSV, VME file name) of each query photo, in VME's order."""
    pairs = []
    for r in rows:
        try:
            lat, lng = float(r["lat"]), float(r["lng"])
        except (KeyError, TypeError, ValueError):
            raise ExportError(f"query {r.get('file')!r}: no position (lat, lng)") from None
        yaw = r.get("yaw")
        note = r["file"].replace("/", "_").replace("@", "_").rsplit(".", 1)[0]
        pairs.append((r["file"], view_file_name(lat, lng, "", 0,
                                                float(yaw) if yaw not in (None, "") else None,
                                                None, note=note)))
    pairs.sort(key=lambda p: p[1])
    return pairs


def export_vme(dataset: str | Path, out: str | Path, queries_csv: str | Path | None = None
               ) -> dict:
    """Write ``out/database/`` (and ``out/queries/`` from ``queries_csv``) as VME reads them;
    the counts."""
    dataset, out = Path(dataset), Path(out)
    db = database_names(dataset)
    queries = query_names(read_query_table(queries_csv)) if queries_csv else []
    with writing(out, "perloc export --format vme"):
        for name, vme in db:
            link(dataset / name, out / VME_DATABASE / vme)
        atomic_write_text(out / f"{VME_DATABASE}_images_paths.txt",
                          "".join(f"{v}\n" for _, v in db))
        atomic_write_text(out / VME_DATABASE_NAMES, "".join(f"{n}\n" for n, _ in db))
        if queries:
            root = Path(queries_csv).parent
            for file, vme in queries:
                link(root / file, out / VME_QUERIES / vme)
            atomic_write_text(out / f"{VME_QUERIES}_images_paths.txt",
                              "".join(f"{v}\n" for _, v in queries))
            # the names import_query_descriptors looks up: relative to the photos' folder
            folder = _common_folder([f for f, _ in queries])
            atomic_write_text(out / VME_QUERIES_NAMES,
                              "".join(f"{Path(f).relative_to(folder)}\n" for f, _ in queries))
        summary = {"format": "perloc-vme-export", "version": 1, "dataset": str(dataset),
                   "database": len(db), "queries": len(queries),
                   "queries_csv": str(queries_csv) if queries_csv else None,
                   "queries_folder": (str(Path(queries_csv).parent /
                                          _common_folder([f for f, _ in queries]))
                                      if queries else None)}
        atomic_write_json(out / VME_MANIFEST, summary)
    return summary


def _common_folder(files: list[str]) -> Path:
    parents = {Path(f).parent for f in files}
    return parents.pop() if len(parents) == 1 else Path(os.path.commonpath([str(p) for p in
                                                                            parents]))
