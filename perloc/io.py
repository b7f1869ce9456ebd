"""Atomic file writes: a reader never sees a partial file, a crash never leaves one.

Everything perloc writes goes through these helpers: the bytes go to a
temporary file in the same folder, are flushed to disk, then renamed over the
target (``os.replace`` is atomic on POSIX).
"""

from __future__ import annotations

import csv
import errno
import hashlib
import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import psutil
import scipy.sparse as sp

from perloc.errors import PerlocError

TMP_SUFFIX = ".perloc-tmp"


class OutputError(PerlocError):
    """An output path that cannot be written."""


class NotEnoughMemory(PerlocError):
    """A step that would need more memory than the machine has available."""


def ensure_memory(what: str, need: int, available: int | None = None) -> None:
    """Refuse, before it starts, a step that needs ``need`` bytes where the machine has
    fewer available (``available``: psutil's, unless given)."""
    have = psutil.virtual_memory().available if available is None else available
    if need > have:
        raise NotEnoughMemory(f"{what}: needs about {need / 2**30:.1f} GiB, the machine has "
                              f"{have / 2**30:.1f} GiB available; free memory, or split the "
                              "area")


NO_SPACE = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)


def write_error(path: str | Path, exc: OSError) -> OutputError:
    """The one-line error for a failed write; a full disk says how to go on."""
    reason = exc.strerror or str(exc)
    if exc.errno in NO_SPACE:
        return OutputError(f"{path}: cannot write ({reason}); nothing written is lost: free "
                           "some space and run the same command again")
    return OutputError(f"{path}: cannot write ({reason})")


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TMP_SUFFIX)
    except OSError as exc:
        raise write_error(path, exc) from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise write_error(path, exc) from None
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_csv(path: str | Path, rows: list[dict], fields: list[str]) -> Path:
    """Rows as a CSV with a header of ``fields``, written atomically."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return atomic_write_text(path, buf.getvalue())


def atomic_write_json(path: str | Path, obj: Any) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def encode_image(image: np.ndarray, ext: str, quality: int = 95) -> bytes:
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if ext.lower() in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(ext, image, params)
    if not ok:
        raise OutputError(f"cannot encode an image as {ext}")
    return buf.tobytes()


def write_image(path: str | Path, image: np.ndarray, quality: int = 95) -> Path:
    path = Path(path)
    return atomic_write_bytes(path, encode_image(image, path.suffix or ".png", quality))


def write_npy(path: str | Path, array: np.ndarray) -> Path:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return atomic_write_bytes(path, buf.getvalue())


def write_npz(path: str | Path, **arrays: np.ndarray) -> Path:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def write_sparse(path: str | Path, matrix) -> Path:
    buf = io.BytesIO()
    sp.save_npz(buf, matrix, compressed=False)
    return atomic_write_bytes(path, buf.getvalue())


def file_digest(*paths: str | Path) -> str:
    """SHA-256 of the files' bytes, in order (checksums of encodings and models)."""
    h = hashlib.sha256()
    for path in paths:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()
