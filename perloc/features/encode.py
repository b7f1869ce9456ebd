"""``perloc encode``: fit a global representation on a dataset's features and encode images.

Methods and presets come from the encoder registry (:mod:`perloc.features.methods`):
``bow`` (``--words N``; presets ``bow1k``, ``bow10k``, ``bow100k``) and ``fv``
(``--dim D``; presets ``fv128``, ``fv512``, ``fv2048``, ``fv4096``), plus imported
descriptors. What is written, and where, is :class:`perloc.features.encoding_folder.Encoding`'s.

The pixel encoders (``densevlad``, ``densefv``: :class:`PixelImageEncoder`) read the
images, not ``features.h5``, and run on Dask (:class:`perloc.parallel.Runner`) in two
passes, each image computed alone so that the result does not depend on the workers:

a. a random sample of the images (at most ``sample_images``, and no more than
   ``local_sample / per_image`` of them: 500 images for DenseVLAD's 500,000 descriptors
   at 1,000 per image) -> a random subset of each one's dense descriptors -> the local
   model (the words; the GMM);
b. every image -> its raw vector (VLAD, Fisher vector), computed on a worker (its dense
   descriptors never leave the worker and are never stored) -> a random sample of the
   raw vectors (``projection_sample``) -> the projection (whitening, PCA) -> every row.

Until the encoding is written, the work done is kept in the encoding folder's
``pixels.parts/``: the settings, the sampled descriptors and the raw vectors in part
files of a few images, each written whole under a temporary name then renamed (by the
worker that computed it), and the fitted local model; a killed run loses at most the
parts in flight, and the same call carries on from the rest.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import shutil
import zipfile
from pathlib import Path

import cv2
import h5py
import numpy as np
from tqdm import tqdm

from perloc.features.dense import DIMENSION, DenseConfig, dense_sift
from perloc.features.encoding_folder import Encoding
from perloc.features.images import list_images
from perloc.features.methods import (
    EncodeError,
    FusedImageEncoder,
    ImageEncoder,
    ImportedDescriptors,
    Matrix,
    PixelImageEncoder,
    one_thread,
    parse_method,
    projection_rows,
)
from perloc.features.store import FeatureStore
from perloc.io import atomic_write_bytes, atomic_write_json, ensure_memory
from perloc.layout import FEATURES, PIXEL_PARTS
from perloc.locks import writing
from perloc.parallel import Runner

__all__ = ["EncodeError", "encode_dataset", "encode_images", "encode_queries",
           "import_descriptors", "import_query_descriptors"]


def _sample_descriptors(store: FeatureStore, names: list[str], n_images: int,
                        per_image: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    chosen = sorted(rng.choice(len(names), size=min(n_images, len(names)), replace=False))
    parts = []
    for i in chosen:
        d = store.descriptors(names[i])
        if len(d) > per_image:
            d = d[np.sort(rng.choice(len(d), per_image, replace=False))]
        parts.append(d)
    return np.concatenate(parts) if parts else np.zeros((0, 128), np.float32)


class _DescriptorLists:
    """The descriptors of ``names``, read lazily: in order with a progress bar, or one by
    index."""

    def __init__(self, store: FeatureStore, names: list[str], bar) -> None:
        self.store, self.names, self.bar = store, names, bar

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, i: int) -> np.ndarray:
        return self.store.descriptors(self.names[i])

    def __iter__(self):
        for name in self.names:
            yield self.store.descriptors(name)
            self.bar.update(1)


# The encoders' training sample: the descriptors of this many images, this many from each.
# One default for every step (perloc encode, perloc build, the benchmark, the demo): the
# benchmark chose its frozen settings on encoders fitted on such a sample, and it bounds the
# fit's time and memory whatever the area's size (5,000 x 1,000 took the FV vocabulary 17
# minutes and 7.7 GB on a 2x2 city, and 19 GB on a 116-panorama area: issue 37)
SAMPLE_IMAGES = 600
PER_IMAGE = 150


def encode_dataset(dataset: str | Path, method: ImageEncoder, features: str | Path | None = None,
                   sample_images: int = SAMPLE_IMAGES, per_image: int = PER_IMAGE, seed: int = 0,
                   progress: bool = True, scheduler: str | None = None,
                   n_workers: int | None = None, dense: DenseConfig | None = None) -> Path:
    """Fit ``method`` (an unfitted encoder, e.g. ``parse_method("fv128")``) on the dataset's
    features and write the database encoding; returns its folder.

    A pixel encoder (``densevlad``, ``densefv``) reads the dataset's images instead of
    ``features``, on Dask: ``scheduler`` or a local cluster of ``n_workers`` (0: in this
    process); see the module's description. ``dense``: its grid (the encoder's own when
    None, :class:`DenseConfig`'s defaults); it is stored with the encoder, so photos are
    encoded on the same grid."""
    if isinstance(method, FusedImageEncoder):
        return _encode_fused(Path(dataset), method, features, sample_images, per_image, seed,
                             progress, scheduler, n_workers, dense)
    if method.pixels and dense is not None:
        method.dense = dense
    if method.pixels:
        return _encode_pixels(Path(dataset), method, sample_images, per_image, seed, progress,
                              scheduler, n_workers)
    dataset = Path(dataset)
    features = Path(features) if features else dataset / FEATURES
    if not features.is_file():
        raise EncodeError(f"{features}: no features; run 'perloc features {dataset}' first")
    _, names = list_images(dataset)
    method.seed = seed
    # the matrix and its copy as it is written
    ensure_memory(f"encode {method.name} of {len(names)} images",
                  2 * method.matrix_bytes(len(names)))
    with writing(Encoding.of(dataset, method.name).folder, "perloc encode"):
        with FeatureStore(features) as store:
            missing = [n for n in names if n not in store]
            names = [n for n in names if n in store]
            if not names:
                raise EncodeError(f"{features}: none of the dataset's images has features")
            sample = _sample_descriptors(store, names, sample_images, per_image, seed)
            with tqdm(total=len(names), desc=f"encode {method.name}", unit="img",
                      disable=not progress) as bar:
                matrix = method.fit_encode(sample, _DescriptorLists(store, names, bar),
                                           progress=progress)
            method.sift_ = store.config
        encoding = Encoding.of(dataset, method.name).write(
            method, matrix, names, missing_features=len(missing),
            sample_descriptors=int(len(sample)))
        return encoding.folder


def encoding_step(dataset: str | Path, name: str, queries: str | Path | None = None, *,
                  sample_images: int = SAMPLE_IMAGES, per_image: int = PER_IMAGE,
                  progress: bool = False, dense: DenseConfig | None = None) -> Encoding:
    """A pipeline's step (hloc's idiom: it skips what is done): the dataset's encoding
    ``name`` and, given a folder of query photos, their rows, each made only when missing
    (or when the encoding is an early perloc's pickled one); the :class:`Encoding`.
    ``dense``: the grid of a pixel encoding (see :func:`encode_dataset`)."""
    method = parse_method(name)
    enc = Encoding.of(dataset, method.name)
    if not (enc.exists and enc.has_encoder):
        encode_dataset(dataset, method, sample_images=sample_images, per_image=per_image,
                       progress=progress, dense=dense)
        enc = Encoding.of(dataset, method.name)
    if queries is not None and not enc.has_queries:
        encode_queries(enc, queries, progress=progress)
    return enc


def _encode_fused(dataset: Path, method: FusedImageEncoder, features: str | Path | None,
                  sample_images: int, per_image: int, seed: int, progress: bool,
                  scheduler: str | None, n_workers: int | None,
                  dense: DenseConfig | None) -> Path:
    """A fusion from its parts' encodings, each made first if missing (with these
    settings)."""
    parts = []
    for name in method.parts:
        enc = Encoding.of(dataset, name)
        if not (enc.exists and enc.has_encoder):
            encode_dataset(dataset, parse_method(name), features, sample_images, per_image,
                           seed, progress, scheduler, n_workers, dense)
        parts.append(Encoding.of(dataset, name))
    names = parts[0].names()
    for enc in parts[1:]:
        if enc.names() != names:
            raise EncodeError(f"{enc.folder}: not the images of {parts[0].folder} in the same "
                              f"order; re-encode both before fusing them")
    method.seed = seed
    with writing(Encoding.of(dataset, method.name).folder, "perloc encode"):
        matrix = method.fit_parts([enc.encoder() for enc in parts],
                                  [enc.matrix() for enc in parts])
        encoding = Encoding.of(dataset, method.name).write(
            method, matrix, names, parts={enc.name: enc.checksum() for enc in parts},
            weights=[float(w) for w in method.weights_])
        return encoding.folder


PIXEL_BATCH = 8  # images per task and per part file


def _read_color(root: str, name: str) -> tuple[np.ndarray | None, str]:
    """(the image as ``encode_queries`` reads it, BGR; "") or (None, the reason)."""
    try:
        data = np.fromfile(os.path.join(root, name), np.uint8)
    except OSError as exc:
        return None, f"cannot read ({exc.strerror})"
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if image is None:
        return None, "not a decodable image (corrupt, truncated or empty)"
    return image, ""


def _save_part(path: str, **arrays: np.ndarray) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def _load_part(path: Path) -> dict[str, np.ndarray] | None:
    """A part's arrays, or None for a part that cannot be read (computed again)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile):
        return None


def _sample_batch(root: str, names: list[str], indices: list[int], dense: DenseConfig,
                  per_image: int, seed: int, out: str) -> None:
    """Runs on a worker: a random subset (at most ``per_image``) of each image's dense
    descriptors, drawn by the image's index, into the part file ``out``."""
    picked, errors = [], []
    with one_thread():
        for name, index in zip(names, indices, strict=True):
            image, error = _read_color(root, name)
            errors.append(error)
            if image is None:
                continue
            d = dense_sift(image, dense)[1]
            if len(d) > per_image:
                rng = np.random.default_rng([seed, index])
                d = d[np.sort(rng.choice(len(d), per_image, replace=False))]
            picked.append(d)
    descriptors = np.concatenate(picked) if picked else np.zeros((0, DIMENSION), np.float32)
    _save_part(out, descriptors=descriptors, errors=np.array(errors, dtype=str))


def _raw_batch(root: str, names: list[str], encoder: PixelImageEncoder, out: str) -> None:
    """Runs on a worker: the raw vectors of a few images into the part file ``out`` (rows
    of the readable ones; an error text for each unreadable one)."""
    rows, errors = [], []
    for name in names:
        image, error = _read_color(root, name)
        errors.append(error)
        if image is not None:
            rows.append(encoder.raw_image(image))
    raw = np.stack(rows) if rows else np.zeros((0, 0), np.float32)
    _save_part(out, raw=raw, errors=np.array(errors, dtype=str))


class _Parts:
    """The ``pixels.parts/`` folder of an unfinished pass: ``settings.json`` (what the parts
    were computed for; parts of other settings are cleared), ``sample-N.npz``,
    ``local.npz`` (the fitted local model), ``raw-N.npz``."""

    def __init__(self, folder: Path, settings: dict) -> None:
        self.folder = folder
        stored = None
        try:
            stored = json.loads((folder / "settings.json").read_text())
        except (OSError, ValueError):
            pass
        if stored != settings:
            shutil.rmtree(folder, ignore_errors=True)
            atomic_write_json(folder / "settings.json", settings)

    def path(self, stage: str, batch: int) -> Path:
        return self.folder / f"{stage}-{batch:06d}.npz"

    def run(self, runner: Runner, stage: str, fn, batches: list[list[str]], args, bar,
            keep: bool = True) -> list[dict[str, np.ndarray]]:
        """``fn(*args(b), out)`` for the batches without a readable part; then every part's
        arrays (with ``keep=False`` only their ``errors``: the rest is read again when
        needed, so that a large dataset's raw vectors are not all held)."""
        done: dict[int, dict[str, np.ndarray]] = {}
        for b in range(len(batches)):
            part = _load_part(self.path(stage, b)) if self.path(stage, b).is_file() else None
            if part is not None:
                done[b] = part if keep else {"errors": part["errors"]}
                bar.update(len(batches[b]))
        todo = [b for b in range(len(batches)) if b not in done]
        runner.map(fn, [(*args(b), str(self.path(stage, b))) for b in todo],
                   on_result=lambda i, _: bar.update(len(batches[todo[i]])))
        for b in todo:
            part = _load_part(self.path(stage, b))
            if part is None:
                raise EncodeError(f"{self.path(stage, b)}: a part written just now cannot be "
                                  "read back")
            done[b] = part if keep else {"errors": part["errors"]}
        return [done[b] for b in range(len(batches))]

    def rows(self, stage: str, n_batches: int):
        """The rows of every part of ``stage``, part by part."""
        for b in range(n_batches):
            part = _load_part(self.path(stage, b))
            if part is None:
                raise EncodeError(f"{self.path(stage, b)}: unreadable; run the same command "
                                  "again")
            if len(part["raw"]):
                yield part["raw"]


def _pick_rows(parts, wanted: np.ndarray) -> np.ndarray:
    """Rows ``wanted`` (sorted indices) of the parts' rows stacked, copied out part by part
    (only they are held)."""
    out: np.ndarray | None = None
    at, start = 0, 0
    for rows in parts:
        if out is None:
            out = np.zeros((len(wanted), rows.shape[1]), np.float32)
        while at < len(wanted) and wanted[at] < start + len(rows):
            out[at] = rows[wanted[at] - start]
            at += 1
        start += len(rows)
    return out if out is not None else np.zeros((0, 0), np.float32)


def _batches(items: list, size: int = PIXEL_BATCH) -> list[list]:
    return [items[i:i + size] for i in range(0, len(items), size)]


def _encode_pixels(dataset: Path, method: PixelImageEncoder, sample_images: int,
                   per_image: int, seed: int, progress: bool, scheduler: str | None,
                   n_workers: int | None) -> Path:
    root, names = list_images(dataset)
    method.seed = seed
    encoding = Encoding.of(dataset, method.name)
    ensure_memory(f"encode {method.name} of {len(names)} images",
                  2 * method.matrix_bytes(len(names)))
    with writing(encoding.folder, "perloc encode"):
        rng = np.random.default_rng(seed)
        # as few images as give local_sample descriptors at per_image each (500 at the
        # defaults): each one sampled costs its whole dense grid
        wanted = min(sample_images, len(names), math.ceil(method.local_sample / per_image))
        chosen = sorted(int(i) for i in rng.choice(len(names), max(1, wanted), replace=False))
        per = max(1, min(per_image, math.ceil(method.local_sample / len(chosen))))
        settings = {"kind": method.kind, "parameters": method.parameters(),
                    "sample_images": sample_images, "per_image": per,
                    "names": hashlib.sha256("\n".join(names).encode()).hexdigest()}
        parts = _Parts(encoding.folder / PIXEL_PARTS, settings)
        with Runner(scheduler, n_workers) as runner:
            local = parts.folder / "local.npz"
            stored = _load_part(local) if local.is_file() else None
            if stored is not None:
                sample_size = int(stored.pop("sample_descriptors"))
                method.set_local_arrays(stored)
            else:
                sample_names = [names[i] for i in chosen]
                name_batches, index_batches = _batches(sample_names), _batches(chosen)
                with tqdm(total=len(chosen), desc=f"{method.name} sample", unit="img",
                          disable=not progress) as bar:
                    got = parts.run(runner, "sample", _sample_batch, name_batches,
                                    lambda b: (str(root), name_batches[b], index_batches[b],
                                               method.dense, per, seed), bar)
                sample = np.concatenate([p["descriptors"] for p in got])
                sample_size = len(sample)
                method.fit_local(sample)
                del sample, got
                _save_part(str(local), sample_descriptors=np.array(sample_size),
                           **method.local_arrays())
                for p in parts.folder.glob("sample-*.npz"):
                    p.unlink()
            batches = _batches(names)
            shared = runner.scatter(method)
            with tqdm(total=len(names), desc=f"{method.name} images", unit="img",
                      disable=not progress) as bar:
                got = parts.run(runner, "raw", _raw_batch, batches,
                                lambda b: (str(root), batches[b], shared), bar, keep=False)
        kept, unreadable = [], []
        for batch, part in zip(batches, got, strict=True):
            for name, error in zip(batch, part["errors"].tolist(), strict=True):
                if error:
                    unreadable.append((name, error))
                else:
                    kept.append(name)
        if not kept:
            raise EncodeError(f"{dataset}: none of the dataset's images is readable")
        picked = projection_rows(len(kept), method.projection_sample, seed)
        method.fit_projection(_pick_rows(parts.rows("raw", len(batches)), picked))
        matrix = np.zeros((len(kept), method.dim_), np.float32)
        start = 0
        for r in parts.rows("raw", len(batches)):
            matrix[start:start + len(r)] = method.project(r)
            start += len(r)
        extra = {"source": "pixels", "sample_images": len(chosen),
                 "sample_descriptors": sample_size, "projection_sample": len(picked),
                 "unreadable": len(unreadable),
                 "unreadable_images": [f"{n}: {e}" for n, e in unreadable[:20]]}
        if method.dim_ < method.dim:
            # the folder's name keeps the dimension asked for; the matrix has what the
            # sample supports (n images span n - 1 dimensions around their mean)
            extra["dimension_capped"] = (
                f"{method.dim_} of the {method.dim} dimensions asked: the projection is "
                f"learned on {len(picked)} database images, which support no more")
        out = encoding.write(method, matrix, kept, **extra)
        shutil.rmtree(parts.folder, ignore_errors=True)
        return out.folder


def encode_images(encoder: ImageEncoder, images: list[np.ndarray]) -> Matrix:
    """Encode images (BGR or gray arrays) with a fitted encoder."""
    return encoder.encode_images(images)


def encode_queries(encoding: str | Path | Encoding, folder: str | Path,
                   progress: bool = True) -> Path:
    """Encode a folder of query images with a fitted encoding; write its ``queries/``."""
    encoding = encoding if isinstance(encoding, Encoding) else Encoding(Path(encoding))
    with writing(encoding.folder, "perloc encode --queries"):
        encoder = encoding.encoder()
        if isinstance(encoder, FusedImageEncoder):
            combined = _fused_queries(encoding, encoder, folder)
            if combined is not None:  # the parts encoded these photos already
                matrix, kept, failed = combined
                return encoding.write_queries(matrix, kept, folder=str(folder),
                                              unreadable=failed, from_parts=True)
        root, names = list_images(folder)
        images, kept, failed = [], [], []
        with tqdm(names, desc="queries", unit="img", disable=not progress) as bar:
            for name in bar:
                image = cv2.imread(str(Path(root) / name), cv2.IMREAD_COLOR)
                if image is None:
                    failed.append(name)
                    continue
                images.append(image)
                kept.append(name)
        if not images:
            raise EncodeError(f"{folder}: no readable query image")
        matrix = encoder.encode_images(images)
        return encoding.write_queries(matrix, kept, folder=str(folder), unreadable=failed)


def _fused_queries(encoding: Encoding, encoder: FusedImageEncoder, folder: str | Path
                   ) -> tuple[np.ndarray, list[str], list[str]] | None:
    """The fused rows of a query folder from its parts' encoded queries, when every part
    (the very encoding the fusion was built from) holds that folder's; else None."""
    recorded = encoding.manifest.get("parts", {})
    rows, names, failed = [], None, None
    for name in encoder.parts:
        part = Encoding.of(encoding.dataset, name)
        if not (part.exists and part.has_queries and recorded.get(name) == part.checksum()):
            return None
        info = part.query_manifest()
        if info.get("folder") != str(folder):
            return None
        matrix, part_names = part.query_rows()
        if names is not None and part_names != names:
            return None
        rows.append(matrix)
        names, failed = part_names, info.get("unreadable", [])
    return encoder.combine(rows), names, failed


def _read_descriptors(file: Path, names_file: str | Path | None, names: list[str]
                      ) -> np.ndarray:
    """Rows of ``file`` (``.npy`` + names, or HDF5 by image name) in the order of ``names``,
    L2-normalised."""
    if file.suffix in (".h5", ".hdf5"):
        try:
            with h5py.File(file, "r") as h5:
                # "views/x.jpg" is the path of a nested dataset: look names up as paths
                absent = [n for n in names if not isinstance(h5.get(n), h5py.Dataset)]
                if absent:
                    raise EncodeError(f"{file}: no descriptor for {len(absent)} of the "
                                      f"{len(names)} images (e.g. {absent[0]!r})")
                matrix = np.stack([np.asarray(h5[n][()], np.float32).ravel() for n in names])
        except OSError as exc:
            raise EncodeError(f"{file}: not a readable HDF5 file ({exc})") from None
    else:
        try:
            matrix = np.load(file, allow_pickle=False).astype(np.float32)
        except (OSError, ValueError) as exc:
            raise EncodeError(f"{file}: not a readable .npy array ({exc})") from None
        if names_file is None:
            raise EncodeError(f"{file}: a .npy import needs --names FILE (one image per row)")
        given = [line.strip() for line in Path(names_file).read_text().splitlines()
                 if line.strip()]
        if matrix.ndim != 2 or len(given) != matrix.shape[0]:
            raise EncodeError(f"{file}: {matrix.shape[0] if matrix.ndim else 0} rows but "
                              f"{len(given)} names in {names_file}")
        if sorted(given) != sorted(names):
            extra = sorted(set(given) - set(names))[:1]
            absent = sorted(set(names) - set(given))[:1]
            raise EncodeError(f"{names_file}: names do not match the images "
                              f"(unknown {extra}, missing {absent})")
        order = {n: i for i, n in enumerate(given)}
        matrix = matrix[[order[n] for n in names]]
    if not np.isfinite(matrix).all():
        raise EncodeError(f"{file}: descriptors contain NaN or infinity")
    matrix /= np.maximum(np.linalg.norm(matrix, axis=1, keepdims=True), 1e-12)
    return matrix


def import_descriptors(dataset: str | Path, file: str | Path,
                       names_file: str | Path | None = None, name: str = "imported") -> Path:
    """Store global descriptors computed elsewhere (``.npy`` + names, or HDF5 by image name)."""
    dataset, file = Path(dataset), Path(file)
    _, names = list_images(dataset)
    with writing(Encoding.of(dataset, name).folder, "perloc encode --import"):
        matrix = _read_descriptors(file, names_file, names)
        encoding = Encoding.of(dataset, name).write(ImportedDescriptors(name, str(file)), matrix,
                                                    names)
        return encoding.folder


def import_query_descriptors(encoding: str | Path | Encoding, folder: str | Path,
                             file: str | Path, names_file: str | Path | None = None) -> Path:
    """The query photos in ``folder`` described elsewhere, beside an imported encoding (the
    way ``encode_queries`` is for perloc's own encodings); writes ``queries/``."""
    encoding = encoding if isinstance(encoding, Encoding) else Encoding(Path(encoding))
    file = Path(file)
    if not encoding.exists:
        raise EncodeError(f"{encoding.folder}: no imported encoding; import the database first")
    info = encoding.manifest
    if info.get("kind") != "import":
        raise EncodeError(f"{encoding.folder}: a {info.get('method')} encoding encodes its "
                          "queries itself ('perloc encode DATASET --queries FOLDER')")
    with writing(encoding.folder, "perloc encode --import --queries"):
        root, names = list_images(folder)
        matrix = _read_descriptors(file, names_file, names)
        dimension = int(info["dimension"])
        if matrix.shape[1] != dimension:
            raise EncodeError(f"{file}: {matrix.shape[1]}-dimensional descriptors for a "
                              f"{dimension}-dimensional encoding ({encoding.folder})")
        return encoding.write_queries(matrix, names, folder=str(root), unreadable=[],
                                      source=str(file))
