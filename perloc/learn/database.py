"""The training data of the per-location classifiers: an encoding and the images' positions.

An encoding folder written by ``perloc encode`` (``DATASET/encodings/<name>/``)
gives the database matrix and image names; positions come, in this order, from
the dataset's ``views.csv`` (UTM), from ``@UTM_east@UTM_north@...@`` file names,
or from a CSV of positions. Positions are metric: UTM metres, or local metres
(or frame numbers, for sequences) from a CSV with ``x`` and ``y``.
"""

from __future__ import annotations

import csv
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from perloc.collect.naming import parse_file_name, to_utm
from perloc.errors import PerlocError


class DatabaseError(PerlocError):
    """Encodings or positions that cannot be used for training."""


@dataclass
class Database:
    encoding: Path
    matrix: np.ndarray | sp.csr_matrix
    names: list[str]
    positions: np.ndarray  # (N, 2) metres
    kind: str  # "bow", "fv" or "import"
    checksum: str

    @property
    def dataset(self) -> Path:
        return self.encoding.parent.parent

    @property
    def sparse(self) -> bool:
        return sp.issparse(self.matrix)

    def __len__(self) -> int:
        return len(self.names)


def file_digest(*paths: Path) -> str:
    h = hashlib.sha256()
    for path in paths:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def matrix_file(folder: Path) -> Path:
    for name in ("database.npy", "database.npz"):
        if (folder / name).is_file():
            return folder / name
    raise DatabaseError(f"{folder}: no encodings (database.npy or .npz); run 'perloc encode' "
                        "first")


def read_matrix(folder: Path) -> np.ndarray | sp.csr_matrix:
    path = matrix_file(folder)
    try:
        if path.suffix == ".npy":
            return np.load(path, mmap_mode="r", allow_pickle=False)
        return sp.load_npz(path).tocsr()
    except (OSError, ValueError) as exc:
        raise DatabaseError(f"{path}: unreadable ({exc})") from None


def read_names(folder: Path) -> list[str]:
    path = folder / "names.txt"
    if not path.is_file():
        raise DatabaseError(f"{folder}: no names.txt")
    return [line for line in path.read_text().splitlines() if line]


def positions_from_csv(path: Path) -> dict[str, tuple[float, float]]:
    """name -> metric position from a CSV with ``file`` and utm_east/utm_north, x/y or lat/lng."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise DatabaseError(f"{path}: cannot read ({exc.strerror})") from None
    if not rows:
        return {}
    cols = rows[0].keys()
    key = next((c for c in ("file", "image", "name") if c in cols), None)
    if key is None:
        raise DatabaseError(f"{path}: needs a 'file' column")
    out = {}
    for r in rows:
        try:
            if "utm_east" in cols and r["utm_east"]:
                out[r[key]] = (float(r["utm_east"]), float(r["utm_north"]))
            elif "lat" in cols and r["lat"]:
                utm = to_utm(float(r["lat"]), float(r["lng"]))
                out[r[key]] = (utm.easting, utm.northing)
            elif "x" in cols:
                out[r[key]] = (float(r["x"]), float(r.get("y") or 0.0))
            else:
                raise DatabaseError(f"{path}: needs utm_east/utm_north, lat/lng or x/y columns")
        except (TypeError, ValueError):
            raise DatabaseError(f"{path}: bad position for {r[key]!r}") from None
    return out


def image_positions(root: Path, names: list[str], csv_file: Path | None = None) -> np.ndarray:
    """(N, 2) metric positions of ``names`` (see the module docstring for the sources)."""
    table: dict[str, tuple[float, float]] = {}
    if csv_file is not None:
        table = positions_from_csv(Path(csv_file))
    elif (root / "views.csv").is_file():
        table = positions_from_csv(root / "views.csv")
    out = np.zeros((len(names), 2))
    for i, name in enumerate(names):
        if name in table:
            out[i] = table[name]
            continue
        try:
            f = parse_file_name(Path(name).name)
            out[i] = float(f["utm_east"]), float(f["utm_north"])
        except (ValueError, KeyError):
            raise DatabaseError(f"{name}: no position (not in {csv_file or root / 'views.csv'}"
                                " and not an @UTM@ file name)") from None
    return out


def load_database(encoding: str | Path, positions_csv: str | Path | None = None) -> Database:
    folder = Path(encoding)
    if not folder.is_dir():
        raise DatabaseError(f"{folder}: not an encoding folder")
    manifest = folder / "manifest.json"
    try:
        info = json.loads(manifest.read_text())
    except (OSError, ValueError):
        raise DatabaseError(f"{folder}: no readable manifest.json; run 'perloc encode'") from None
    matrix, names = read_matrix(folder), read_names(folder)
    if matrix.shape[0] != len(names):
        raise DatabaseError(f"{folder}: {matrix.shape[0]} rows but {len(names)} names")
    positions = image_positions(folder.parent.parent, names,
                                Path(positions_csv) if positions_csv else None)
    return Database(folder, matrix, names, positions, info.get("kind", "import"),
                    file_digest(matrix_file(folder), folder / "names.txt"))


def image_latlng(root: Path, names: list[str]) -> np.ndarray:
    """(N, 2) lat/lng of ``names`` where known (views.csv or @UTM@ names), NaN elsewhere."""
    table = {}
    if (root / "views.csv").is_file():
        with open(root / "views.csv", newline="") as f:
            table = {r["file"]: (float(r["lat"]), float(r["lng"])) for r in csv.DictReader(f)}
    out = np.full((len(names), 2), np.nan)
    for i, name in enumerate(names):
        if name in table:
            out[i] = table[name]
            continue
        try:
            f = parse_file_name(Path(name).name)
            out[i] = float(f["lat"]), float(f["lng"])
        except (ValueError, KeyError):
            pass
    return out
