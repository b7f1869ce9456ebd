"""An encoding folder: the one owner of its files (names, database matrix, encoder, queries).

    DATASET/encodings/<name>/
      manifest.json      kind, method, image count, dimension, perloc version
      names.txt          the image names, one per line, in row order
      database.npz       BOW: sparse CSR (images x words), tf-idf, L2-normalised
      database.npy       FV and imported descriptors: dense float32 (images x d), memory-mappable
      encoder.json       the encoder's kind and parameters, the SIFT settings, perloc's version
      encoder.npz        the encoder's fitted arrays (vocabulary, idf, PCA, GMM, projection)
      queries/           manifest.json (where the photos were read from), names.txt and
                         the matrix of encoded query photos

Encoders are stored as arrays and JSON and loaded with ``allow_pickle=False``:
opening an encoding someone shared cannot run code. Encodings written by
early perloc versions (a pickled ``model.pkl``) are refused with a message that says
how to re-encode; the pickle is never opened.
"""

from __future__ import annotations

import io
import json
import shutil
import zipfile
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from perloc import __version__
from perloc.features.methods import ENCODERS, EncodeError, ImageEncoder, Matrix
from perloc.geo.positions import positions_from_csv
from perloc.io import atomic_write_bytes, atomic_write_json, atomic_write_text, file_digest
from perloc.layout import (
    DENSE_MATRIX,
    ENCODER_ARRAYS,
    ENCODER_PARAMETERS,
    ENCODINGS,
    LEGACY_ENCODER,
    MANIFEST,
    NAMES,
    QUERIES,
    SPARSE_MATRIX,
)


def write_matrix(folder: Path, matrix: Matrix, names: list[str],
                 dtype: str = "float32") -> None:
    """The matrix (``database.npz`` sparse or ``database.npy`` dense, stored as ``dtype``)
    and ``names.txt``."""
    buf = io.BytesIO()
    if sp.issparse(matrix):
        sp.save_npz(buf, sp.csr_matrix(matrix), compressed=False)
        atomic_write_bytes(folder / SPARSE_MATRIX, buf.getvalue())
        (folder / DENSE_MATRIX).unlink(missing_ok=True)
    else:
        np.save(buf, np.ascontiguousarray(matrix, dtype=np.dtype(dtype)), allow_pickle=False)
        atomic_write_bytes(folder / DENSE_MATRIX, buf.getvalue())
        (folder / SPARSE_MATRIX).unlink(missing_ok=True)
    atomic_write_text(folder / NAMES, "".join(f"{n}\n" for n in names))


def matrix_file(folder: Path) -> Path:
    for name in (DENSE_MATRIX, SPARSE_MATRIX):
        if (folder / name).is_file():
            return folder / name
    raise EncodeError(f"{folder}: no encodings ({DENSE_MATRIX} or {SPARSE_MATRIX}); run "
                      "'perloc encode' first")


def read_matrix(folder: Path) -> Matrix:
    path = matrix_file(folder)
    try:
        if path.suffix == ".npy":
            matrix = np.load(path, mmap_mode="r", allow_pickle=False)
            # rows stored at half precision are computed with at full
            return np.asarray(matrix, np.float32) if matrix.dtype == np.float16 else matrix
        return sp.load_npz(path).tocsr()
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise EncodeError(f"{path}: unreadable ({exc})") from None


def read_names(folder: Path) -> list[str]:
    path = folder / NAMES
    if not path.is_file():
        raise EncodeError(f"{folder}: no {NAMES}")
    return [line for line in path.read_text().splitlines() if line]


def read_rows(folder: Path) -> tuple[Matrix, list[str]]:
    """The matrix and its names (one per row), checked against each other."""
    matrix, names = read_matrix(folder), read_names(folder)
    rows = matrix.shape[0] if matrix.ndim == 2 else 0
    if matrix.ndim != 2 or rows != len(names):
        raise EncodeError(f"{folder / NAMES}: {len(names)} names for the {rows} rows of "
                          f"{matrix_file(folder).name}: damaged; run 'perloc encode' again")
    return matrix, names


def save_encoder(folder: Path, encoder: ImageEncoder) -> None:
    """``encoder.json`` (kind, parameters, SIFT settings) and ``encoder.npz`` (arrays)."""
    parameters, arrays = encoder.state()
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(folder / ENCODER_ARRAYS, buf.getvalue())
    atomic_write_json(folder / ENCODER_PARAMETERS, {
        "format": "perloc-encoder", "kind": encoder.kind, "parameters": parameters,
        "sift": encoder.sift_, "perloc_version": __version__})
    (folder / LEGACY_ENCODER).unlink(missing_ok=True)


def load_encoder(folder: str | Path) -> ImageEncoder:
    """The fitted encoder of an encoding folder; never unpickles anything."""
    folder = Path(folder)
    params_file, arrays_file = folder / ENCODER_PARAMETERS, folder / ENCODER_ARRAYS
    if not params_file.is_file():
        if (folder / LEGACY_ENCODER).is_file():
            raise EncodeError(
                f"{folder}: the encoder is a pickle ({LEGACY_ENCODER}, an early perloc's), which "
                "perloc no longer opens because loading a pickle can run code; re-encode with "
                f"'perloc encode {folder.parent.parent} --method {folder.name}'")
        raise EncodeError(f"{folder}: no {ENCODER_PARAMETERS}; run 'perloc encode' first")
    try:
        info = json.loads(params_file.read_text())
        kind = info["kind"]
    except (OSError, ValueError, KeyError, TypeError):
        raise EncodeError(f"{params_file}: not a perloc encoder description") from None
    if kind not in ENCODERS:
        raise EncodeError(f"{params_file}: unknown encoder kind {kind!r} (known: "
                          f"{', '.join(ENCODERS)})")
    try:
        with np.load(arrays_file, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        arrays = {}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        # ValueError: an object array, which would need pickle; refused
        raise EncodeError(f"{arrays_file}: not a plain array file ({exc})") from None
    try:
        encoder = ENCODERS[kind].from_state(info.get("parameters") or {}, arrays)
    except (KeyError, TypeError, ValueError) as exc:
        raise EncodeError(f"{folder}: incomplete {kind} encoder ({exc})") from None
    encoder.sift_ = info.get("sift")
    return encoder


@dataclass(frozen=True)
class QuerySet:
    """Encoded query photos with their true positions (metres), in the encoding's order."""

    matrix: Matrix
    names: list[str]
    positions: np.ndarray
    folder: Path | None  # where the photos were read from (None: not recorded)

    def __len__(self) -> int:
        return len(self.names)


@dataclass(frozen=True)
class Encoding:
    """An encoding folder (``DATASET/encodings/<name>/``) and everything in it."""

    folder: Path

    @classmethod
    def of(cls, dataset: str | Path, name: str) -> Encoding:
        return cls(Path(dataset) / ENCODINGS / name)

    @classmethod
    def resolve(cls, path: str | Path, name: str | None = None) -> Encoding:
        """An encoding given as its folder, or as a dataset and ``name`` (which may be
        omitted when the dataset has exactly one encoding)."""
        folder = Path(path)
        if (folder / MANIFEST).is_file() and (folder / NAMES).is_file() and name is None:
            return cls(folder)
        root = folder / ENCODINGS
        found = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
        if name:
            if name not in found:
                raise EncodeError(f"{folder}: no encoding {name!r} (found: "
                                  f"{', '.join(found) or 'none'})")
            return cls(root / name)
        if len(found) == 1:
            return cls(root / found[0])
        if not found:
            raise EncodeError(f"{folder}: no encodings; run 'perloc encode {folder}' first")
        raise EncodeError(f"{folder}: several encodings ({', '.join(found)}); pick one with "
                          "--encoding")

    @property
    def name(self) -> str:
        return self.folder.name

    @property
    def dataset(self) -> Path:
        return self.folder.parent.parent

    @property
    def exists(self) -> bool:
        return (self.folder / MANIFEST).is_file()

    @cached_property
    def manifest(self) -> dict:
        if not self.folder.is_dir():
            raise EncodeError(f"{self.folder}: not an encoding folder")
        try:
            return json.loads((self.folder / MANIFEST).read_text())
        except (OSError, ValueError):
            raise EncodeError(f"{self.folder}: no readable {MANIFEST}; run 'perloc encode'"
                              ) from None

    @property
    def kind(self) -> str:
        return self.manifest.get("kind", "import")

    @property
    def has_encoder(self) -> bool:
        return (self.folder / ENCODER_PARAMETERS).is_file()

    def names(self) -> list[str]:
        return read_names(self.folder)

    def matrix(self) -> Matrix:
        return read_matrix(self.folder)

    def files(self) -> list[Path]:
        """The files that define the database: the matrix and the names."""
        return [matrix_file(self.folder), self.folder / NAMES]

    def checksum(self) -> str:
        return file_digest(*self.files())

    def encoder(self) -> ImageEncoder:
        return load_encoder(self.folder)

    def write(self, encoder: ImageEncoder, matrix: Matrix, names: list[str],
              **manifest) -> Encoding:
        """Store a fitted encoder and its database matrix; the manifest goes last. Encoded
        queries of an earlier encoder no longer match: they are removed."""
        shutil.rmtree(self.queries_folder, ignore_errors=True)
        save_encoder(self.folder, encoder)
        write_matrix(self.folder, matrix, names, encoder.storage_dtype)
        atomic_write_json(self.folder / MANIFEST, {
            "method": encoder.name, "kind": encoder.kind, "images": len(names),
            "dimension": int(matrix.shape[1]), "storage": encoder.storage_dtype,
            "perloc_version": __version__, **manifest})
        self.__dict__.pop("manifest", None)
        return self

    # ---- the queries ----

    @property
    def queries_folder(self) -> Path:
        return self.folder / QUERIES

    @property
    def has_queries(self) -> bool:
        return (self.queries_folder / MANIFEST).is_file()

    def write_queries(self, matrix: Matrix, names: list[str], **manifest) -> Path:
        out = self.queries_folder
        write_matrix(out, matrix, names)
        atomic_write_json(out / MANIFEST, {"images": len(names), **manifest})
        return out

    def query_names(self) -> list[str]:
        return read_names(self.queries_folder)

    def query_manifest(self) -> dict:
        """What ``queries/`` holds: the folder the photos came from, counts."""
        try:
            return json.loads((self.queries_folder / MANIFEST).read_text())
        except (OSError, ValueError):
            return {}

    def query_rows(self) -> tuple[Matrix, list[str]]:
        return read_rows(self.queries_folder)

    def load_queries(self, positions_csv: str | Path) -> QuerySet:
        """The encoded query photos (``perloc encode --queries``) and their positions from
        ``positions_csv`` (matched by name, or by file name alone)."""
        folder = self.queries_folder
        if not folder.is_dir():
            raise EncodeError(f"{folder}: no encoded queries; run 'perloc encode "
                              f"{self.dataset} --queries FOLDER' first")
        matrix, names = read_rows(folder)
        table = positions_from_csv(positions_csv)
        by_base = {Path(k).name: v for k, v in table.items()}
        try:
            pos = np.array([table.get(n) or by_base[Path(n).name] for n in names], np.float64)
        except KeyError as exc:
            raise EncodeError(f"{positions_csv}: no position for query {exc.args[0]!r}"
                              ) from None
        try:
            info = json.loads((folder / MANIFEST).read_text())
        except (OSError, ValueError):
            info = {}
        source = info.get("folder")
        return QuerySet(matrix, names, pos.reshape(len(names), 2),
                        Path(source) if source else None)
