"""Local features on disk: one HDF5 file keyed by image name, readable without perloc.

    features.h5
      attrs: perloc_version, config (JSON)
      /<image name>/keypoints    float32 (N, 4): x, y, scale, orientation
      /<image name>/descriptors  float16 (N, 128) rootSIFT (or uint8 raw SIFT)

Image names may contain "/" (sub-folders); they are stored with "/" escaped
as "%2F" so that each image is one group.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from perloc import __version__
from perloc.errors import PerlocError


class FeatureStoreError(PerlocError):
    """A feature file that cannot be used."""


def _key(name: str) -> str:
    return name.replace("%", "%25").replace("/", "%2F")


def _name(key: str) -> str:
    return key.replace("%2F", "/").replace("%25", "%")


class FeatureStore:
    def __init__(self, path: str | Path, mode: str = "r", config: dict | None = None) -> None:
        self.path = Path(path)
        try:
            self.h5 = h5py.File(self.path, mode)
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

    def put(self, name: str, keypoints: np.ndarray, descriptors: np.ndarray) -> None:
        key = _key(name)
        if key in self.h5:
            del self.h5[key]
        group = self.h5.create_group(key)
        group.create_dataset("keypoints", data=keypoints.astype(np.float32))
        dtype = np.uint8 if descriptors.dtype == np.uint8 else np.float16
        group.create_dataset("descriptors", data=descriptors.astype(dtype))

    def get(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        try:
            group = self.h5[_key(name)]
        except KeyError:
            raise FeatureStoreError(f"{self.path}: no features for image {name!r}") from None
        return group["keypoints"][()], group["descriptors"][()].astype(np.float32)

    def descriptors(self, name: str) -> np.ndarray:
        return self.get(name)[1]

    def items(self) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
        for name in self.names():
            yield (name, *self.get(name))

    def flush(self) -> None:
        self.h5.flush()

    def close(self) -> None:
        self.h5.close()

    def __enter__(self) -> FeatureStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
