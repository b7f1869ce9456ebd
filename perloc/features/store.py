"""Local features on disk: one HDF5 file keyed by image name, readable without perloc.

    features.h5
      attrs: perloc_version, config (JSON)
      /<image name>/keypoints    float32 (N, 4): x, y, scale, orientation
      /<image name>/descriptors  float16 (N, 128) rootSIFT (or uint8 raw SIFT)

Image names may contain "/" (sub-folders); they are stored with "/" escaped
as "%2F" so that each image is one group.
"""

from __future__ import annotations

import errno
import json
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import h5py
import numpy as np

from perloc import __version__
from perloc.errors import PerlocError
from perloc.io import write_error


class FeatureStoreError(PerlocError):
    """A feature file that cannot be used."""


def _key(name: str) -> str:
    return name.replace("%", "%25").replace("/", "%2F")


def _name(key: str) -> str:
    return key.replace("%2F", "/").replace("%25", "%")


def _hdf5_errno(exc: Exception) -> int:
    """The errno of a failed HDF5 write (its message says ``errno = 28``), else EIO."""
    found = re.search(r"errno = (\d+)", str(exc))
    return int(found.group(1)) if found else errno.EIO


class FeatureStore:
    def __init__(self, path: str | Path, mode: str = "r", config: dict | None = None,
                 file: BinaryIO | None = None) -> None:
        """The feature file at ``path``, or held in ``file`` (a file object, e.g. a BytesIO:
        ``path`` then only names it in messages)."""
        self.path = Path(path)
        try:
            self.h5 = h5py.File(file if file is not None else self.path, mode)
        except OSError as exc:
            raise FeatureStoreError(f"{self.path}: not a readable feature file ({exc})") from None
        if config is not None and mode != "r":
            stored = self.h5.attrs.get("config")
            if stored is not None and json.loads(stored) != config:
                raise FeatureStoreError(
                    f"{self.path}: holds features made with other settings; delete it or use "
                    "the same settings")
            self.h5.attrs["config"] = json.dumps(config, sort_keys=True)
            self.h5.attrs["perloc_version"] = __version__

    @property
    def config(self) -> dict:
        return json.loads(self.h5.attrs.get("config", "{}"))

    def __contains__(self, name: str) -> bool:
        return _key(name) in self.h5

    def __len__(self) -> int:
        return len(self.h5)

    def names(self) -> list[str]:
        return sorted(_name(k) for k in self.h5.keys())

    def copy_from(self, other: FeatureStore, name: str) -> None:
        """Store ``other``'s features of image ``name`` as they are stored there."""
        self.put(name, *other.stored(name))

    def put(self, name: str, keypoints: np.ndarray, descriptors: np.ndarray) -> None:
        key = _key(name)
        try:
            if key in self.h5:
                del self.h5[key]
            group = self.h5.create_group(key)
            group.create_dataset("keypoints", data=keypoints.astype(np.float32))
            dtype = np.uint8 if descriptors.dtype == np.uint8 else np.float16
            group.create_dataset("descriptors", data=descriptors.astype(dtype))
        except (OSError, RuntimeError) as exc:
            raise self._write_error(exc) from None

    def _write_error(self, exc: Exception) -> PerlocError:
        # h5py's message is HDF5's whole error stack: keep its errno only
        code = _hdf5_errno(exc)
        return write_error(self.path, OSError(code, os.strerror(code)))

    def stored(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(keypoints, descriptors) as stored (descriptors float16 or uint8), checked."""
        try:
            group = self.h5[_key(name)]
            kp, desc = group["keypoints"][()], group["descriptors"][()]
        except KeyError:
            raise FeatureStoreError(f"{self.path}: no features for image {name!r}") from None
        except (OSError, RuntimeError, ValueError, TypeError, AttributeError) as exc:
            raise FeatureStoreError(f"{self.path}: features of image {name!r} unreadable "
                                    f"({exc})") from None
        if (kp.ndim != 2 or kp.shape[1] != 4 or desc.ndim != 2 or desc.shape[1] != 128
                or len(kp) != len(desc)):
            raise FeatureStoreError(
                f"{self.path}: features of image {name!r} have shapes {kp.shape} and "
                f"{desc.shape}, not (N, 4) keypoints and (N, 128) descriptors")
        return kp, desc

    def get(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        kp, desc = self.stored(name)
        return kp, desc.astype(np.float32)

    def descriptors(self, name: str) -> np.ndarray:
        return self.get(name)[1]

    def items(self) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
        for name in self.names():
            yield (name, *self.get(name))

    def flush(self) -> None:
        self.h5.flush()

    def close(self) -> None:
        try:
            self.h5.close()
        except (OSError, RuntimeError) as exc:
            raise self._write_error(exc) from None

    def fsync(self) -> None:
        """Flush and have the OS write the file to disk."""
        self.h5.flush()
        fd = os.open(self.path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def __enter__(self) -> FeatureStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
