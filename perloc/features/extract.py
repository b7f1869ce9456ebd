"""``perloc features``: extract local features of every image into one HDF5 file, on Dask:
rootSIFT (:class:`SiftConfig`) or the dense grid of the verification (:class:`DenseConfig`).

The default scheduler is a local cluster sized to the machine; pass the
address of an existing Dask scheduler to run the same job there. Results do
not depend on the number of workers: each image's features are computed
alone and stored under its name. Images already in the file are skipped, so
an interrupted run resumes. Unreadable images are reported and skipped.
"""

from __future__ import annotations

import io
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from perloc.errors import PerlocError
from perloc.features.dense import DenseConfig, dense_sift
from perloc.features.sift import SiftConfig, extract
from perloc.features.store import FeatureStore, FeatureStoreError
from perloc.io import TMP_SUFFIX, atomic_write_bytes
from perloc.locks import writing
from perloc.parallel import close_client, make_client

BATCH = 8

Describer = SiftConfig | DenseConfig


def describer_from_json(d: dict) -> Describer:
    """The settings a feature file was made with: a dense grid's have a window size."""
    return DenseConfig.from_json(d) if "window_size" in d else SiftConfig.from_json(d)


def describe(image: np.ndarray, config: Describer, sift=None) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) keypoints (x, y, size, orientation) and (N, 128) descriptors of a gray image."""
    if isinstance(config, DenseConfig):
        kps, desc = dense_sift(image, config)
        return np.column_stack([kps, np.zeros(len(kps), np.float32)]), desc
    return extract(image, config, sift)


@dataclass
class ExtractSummary:
    path: Path
    extracted: int
    skipped_done: int
    failed: list[tuple[str, str]] = field(default_factory=list)

    def __str__(self) -> str:
        text = (f"{self.path}: {self.extracted} images extracted, {self.skipped_done} already "
                f"done, {len(self.failed)} unreadable")
        for name, reason in self.failed[:10]:
            text += f"\n  skipped {name}: {reason}"
        return text


def _extract_batch(root: str, names: list[str], config: Describer) -> list[tuple]:
    """Runs on a worker: read and describe a few images (errors are returned, not raised)."""
    cv2.setNumThreads(1)
    sift = cv2.SIFT_create() if isinstance(config, SiftConfig) else None
    out = []
    for name in names:
        path = os.path.join(root, name)
        try:
            data = np.fromfile(path, np.uint8)
        except OSError as exc:
            out.append((name, None, None, f"cannot read ({exc.strerror})"))
            continue
        image = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE) if data.size else None
        if image is None:
            out.append((name, None, None, "not a decodable image (corrupt, truncated or empty)"))
            continue
        kp, desc = describe(image, config, sift)
        out.append((name, kp, desc, None))
    return out


PART_IMAGES = 64  # images per part file: what a kill can cost to extract again


def parts_folder(out: Path) -> Path:
    """Where an unfinished run keeps what it extracted: ``features.h5.parts/``."""
    return out.with_name(out.name + ".parts")


class _PartWriter:
    """New features go to small part files, each built in memory and written atomically
    (a temporary name, renamed when complete) so that a kill at any moment loses at most
    one part and never damages what is stored; :func:`_merge` folds them into the feature
    file at the end. In memory, because HDF5 crashes the process (a segmentation fault)
    when a full disk fails one of its metadata writes; a failed write of ours is one line."""

    def __init__(self, folder: Path, config: dict, size: int) -> None:
        self.folder, self.config, self.size = folder, config, size
        self.store: FeatureStore | None = None
        self.count = 0
        self.index = max((int(p.stem.split("-")[1]) for p in self.folder.glob("part-*.h5")),
                         default=0)

    def put(self, name: str, keypoints: np.ndarray, descriptors: np.ndarray) -> None:
        if self.store is None:
            self.index += 1
            self.buffer = io.BytesIO()
            self.store = FeatureStore(self.folder / f"part-{self.index:06d}.h5", "w",
                                      config=self.config, file=self.buffer)
        self.store.put(name, keypoints, descriptors)
        self.count += 1
        if self.count == self.size:
            self.commit()

    def commit(self) -> None:
        if self.store is not None:
            self.store.close()
            atomic_write_bytes(self.store.path, self.buffer.getvalue())
            self.store, self.buffer, self.count = None, None, 0

    def discard(self) -> None:
        if self.store is not None:
            try:
                self.store.close()
            except PerlocError:
                pass  # dropped anyway
            self.store, self.buffer = None, None


def _stored_names(out: Path, parts: Path, config: dict | None) -> tuple[set[str], dict | None]:
    """The images already extracted (in ``out`` and in complete parts) and their settings."""
    done: set[str] = set()
    for path in ([out] if out.is_file() else []) + sorted(parts.glob("part-*.h5")):
        with FeatureStore(path) as store:
            if config is None:
                config = store.config
            elif store.config != config:
                raise FeatureStoreError(f"{path}: holds features made with other settings; "
                                        "delete it or use the same settings")
            done.update(store.names())
    return done, config


def _merge(out: Path, parts: Path, config: dict) -> None:
    """``out`` and the parts, image by image in name order, into a new file renamed over
    ``out``: the file's bytes depend on its images only, not on how the runs went."""
    sources = ([out] if out.is_file() else []) + sorted(parts.glob("part-*.h5"))
    stores = [FeatureStore(p) for p in sources]
    tmp = out.with_name(f".{out.name}.merge{TMP_SUFFIX}")
    try:
        owner = {name: store for store in stores for name in store.names()}
        with FeatureStore(tmp, "w", config=config) as merged:
            for name in sorted(owner):
                merged.copy_from(owner[name], name)
            merged.fsync()
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        for store in stores:
            store.close()
    os.replace(tmp, out)
    shutil.rmtree(parts, ignore_errors=True)


def extract_features(root: str | Path, names: list[str], out: str | Path,
                     config: Describer | None = None, scheduler: str | None = None,
                     n_workers: int | None = None, progress: bool = True,
                     part_images: int = PART_IMAGES) -> ExtractSummary:
    """Extract what ``out`` lacks; ``config=None`` keeps the settings of an existing file
(rootSIFT's defaults for a new one).

    Interrupted (Ctrl-C, ``kill -9``, a full disk), the same call resumes: what was
    extracted is kept in ``out``'s part folder until the run completes."""
    out = Path(out)
    with writing(out.parent, "perloc features"):
        parts = parts_folder(out)
        wanted = config.to_json() if config is not None else None
        done, stored = _stored_names(out, parts, wanted)
        config = describer_from_json(stored) if config is None and stored else \
            (config or SiftConfig())
        todo = [n for n in names if n not in done]
        summary = ExtractSummary(out, 0, len(names) - len(todo))
        if todo:
            writer = _PartWriter(parts, config.to_json(), part_images)
            try:
                _extract_into(writer, root, todo, config, scheduler, n_workers, progress,
                              summary)
                writer.commit()
            finally:
                writer.discard()
        if todo or parts.is_dir() or not out.is_file():
            _merge(out, parts, config.to_json())
        summary.failed.sort()
        return summary


def _extract_into(writer: _PartWriter, root: str | Path, todo: list[str], config: Describer,
                  scheduler: str | None, n_workers: int | None, progress: bool,
                  summary: ExtractSummary) -> None:
    from dask.distributed import as_completed

    client, cluster = make_client(scheduler, n_workers)
    try:
        batches = [todo[i:i + BATCH] for i in range(0, len(todo), BATCH)]
        futures = client.map(_extract_batch, [str(root)] * len(batches), batches,
                             [config] * len(batches), pure=False)
        desc = "dense grids" if isinstance(config, DenseConfig) else "features"
        with tqdm(total=len(todo), desc=desc, unit="img", disable=not progress) as bar:
            for future in as_completed(futures):
                for name, kp, desc, error in future.result():
                    if error:
                        summary.failed.append((name, error))
                    else:
                        writer.put(name, kp, desc)
                        summary.extracted += 1
                    bar.update(1)
                future.release()
    finally:
        close_client(client, cluster)
