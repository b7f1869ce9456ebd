"""What every step reads of a dataset: its tables' columns and its views' rows (the write
side, with panoramas and cut-outs, is :mod:`perloc.collect.dataset`)."""

from __future__ import annotations

import csv
from pathlib import Path

from perloc.layout import DATASET_MANIFEST, VIEWS_TABLE

PANO_FIELDS = ["pano_id", "lat", "lng", "utm_east", "utm_north", "utm_zone", "utm_letter",
               "elevation", "heading", "tilt", "roll", "date", "links", "history", "zoom",
               "width", "height", "third_party", "copyright", "image", "depth"]
VIEW_FIELDS = ["file", "pano_id", "index", "lat", "lng", "utm_east", "utm_north", "yaw",
               "pitch", "fov", "width", "height", "date", "depth_file"]


def is_dataset(root: str | Path) -> bool:
    """Whether ``root`` is a folder written by ``perloc collect`` (manifest and views table)."""
    return (Path(root) / VIEWS_TABLE).is_file() and (Path(root) / DATASET_MANIFEST).is_file()


def read_views(root: str | Path) -> list[dict[str, str]] | None:
    """The rows of a dataset's ``views.csv`` (columns :data:`VIEW_FIELDS`), or None without
    one: the one reader of that table."""
    path = Path(root) / VIEWS_TABLE
    if not path.is_file():
        return None
    with open(path, newline="") as f:
        return list(csv.DictReader(f))
