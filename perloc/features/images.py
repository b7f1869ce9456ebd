"""Where the images are: a perloc dataset, a folder, or a folder plus a CSV of positions.

Every source gives image names relative to a root folder, sorted, so that
every later step indexes images the same way.
"""

from __future__ import annotations

import csv
from pathlib import Path

from perloc.errors import PerlocError
from perloc.geo.views import is_dataset, read_views
from perloc.layout import ENCODINGS, MODELS

# what perloc writes beside a folder's images (a model's tuning photos, an encoding's
# queries) is not one of them
_WRITTEN = {ENCODINGS, MODELS}

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


class ImageSourceError(PerlocError):
    """A folder or dataset without usable images."""


def list_images(source: str | Path, csv_file: str | Path | None = None) -> tuple[Path, list[str]]:
    """(root, sorted image names relative to root) of a dataset, folder or CSV list."""
    root = Path(source)
    if not root.is_dir():
        raise ImageSourceError(f"{root}: not a folder")
    if csv_file is not None:
        try:
            with open(csv_file, newline="") as f:
                rows = list(csv.DictReader(f))
        except OSError as exc:
            raise ImageSourceError(f"{csv_file}: cannot read ({exc.strerror})") from None
        column = next((c for c in ("file", "image", "name") if rows and c in rows[0]), None)
        if column is None:
            raise ImageSourceError(f"{csv_file}: needs a 'file' column")
        names = sorted({r[column] for r in rows})
    elif is_dataset(root):
        names = sorted(r["file"] for r in read_views(root) or [])
    else:
        names = sorted(str(p.relative_to(root)) for p in root.rglob("*")
                       if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
                       and "_depth" not in p.stem and not p.name.endswith("depth@.npy")
                       and p.relative_to(root).parts[0] not in _WRITTEN)
    if not names:
        raise ImageSourceError(f"{root}: no images found")
    return root, names
