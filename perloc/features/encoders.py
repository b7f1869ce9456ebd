"""Global image encoders behind one interface, and the registry the CLI's choices come from.

An :class:`ImageEncoder` turns the local features of an image into one row of
the database matrix: ``fit_encode`` learns on a dataset (a sample of
descriptors, then every database image) and returns the database matrix,
``encode`` turns the descriptors of new images into rows the same way, and
``encode_images`` starts from pixels with the SIFT settings it was fitted on.
Its fitted state is plain arrays and JSON parameters (``state`` /
``from_state``), never a pickle, so that loading a shared encoding cannot run
code (:mod:`perloc.features.encoding` stores them).

    kind     class                 presets                      matrix
    bow      BowImageEncoder       bow1k, bow10k, bow100k       sparse CSR tf-idf, L2
    fv       FisherImageEncoder    fv128, fv512, fv2048, ...    dense float32, L2
    import   ImportedDescriptors   (perloc encode --import)     dense float32, L2

Adding an encoder: a subclass here with its ``kind`` and ``parse``, and an entry
in :data:`ENCODERS`.
"""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from collections.abc import Iterable
from typing import Any, ClassVar

import cv2
import numpy as np
import scipy.sparse as sp
from tqdm import tqdm

from perloc.errors import PerlocError
from perloc.features.bow import BowEncoder
from perloc.features.fisher import FisherEncoder, FisherProjection
from perloc.features.sift import SiftConfig, extract
from perloc.features.vocabulary import Vocabulary

Matrix = np.ndarray | sp.csr_matrix


class EncodeError(PerlocError):
    """Encodings that cannot be made or loaded."""


class ImageEncoder(ABC):
    """``fit_encode(sample, descriptor lists) -> database matrix``; ``encode(lists) -> rows``."""

    kind: ClassVar[str]
    sparse: ClassVar[bool] = False

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed
        self.sift_: dict | None = None  # the SiftConfig (JSON) of the features it was fit on

    @property
    @abstractmethod
    def name(self) -> str:
        """Folder name of the encoding, e.g. ``bow10k`` or ``fv128``."""

    @classmethod
    def parse(cls, text: str, **options: Any) -> ImageEncoder | None:
        """An unfitted encoder for a ``--method`` text, or None when it is not this kind's."""
        return None

    @abstractmethod
    def fit_encode(self, sample: np.ndarray, descriptor_lists: Iterable[np.ndarray],
                   progress: bool = False) -> Matrix:
        """Learn from ``sample`` (stacked descriptors) and the database images' descriptor
        lists, and return the database matrix (one row per list); ``progress`` shows a bar
        for a long fit (a large vocabulary's k-means)."""

    def fit(self, sample: np.ndarray, descriptor_lists: Iterable[np.ndarray]) -> ImageEncoder:
        self.fit_encode(sample, descriptor_lists)
        return self

    @abstractmethod
    def encode(self, descriptor_lists: list[np.ndarray]) -> Matrix:
        """Rows for new images, given their descriptor lists."""

    def encode_images(self, images: list[np.ndarray]) -> Matrix:
        """Rows for images (BGR or gray arrays): SIFT as fitted, then :meth:`encode`."""
        config = SiftConfig.from_json(self.sift_ or {})
        sift = cv2.SIFT_create()
        return self.encode([extract(im, config, sift)[1] for im in images])

    @abstractmethod
    def state(self) -> tuple[dict, dict[str, np.ndarray]]:
        """(JSON parameters, arrays): everything :meth:`from_state` needs."""

    @classmethod
    @abstractmethod
    def from_state(cls, parameters: dict, arrays: dict[str, np.ndarray]) -> ImageEncoder:
        """The fitted encoder that :meth:`state` described."""


class BowImageEncoder(ImageEncoder):
    """rootSIFT -> visual words (faiss k-means) -> tf-idf -> L2 (:mod:`perloc.features.bow`)."""

    kind = "bow"
    sparse = True

    def __init__(self, words: int = 1000, seed: int = 0) -> None:
        super().__init__(seed)
        self.words = words

    @property
    def name(self) -> str:
        w = self.words
        return f"bow{w // 1000}k" if w % 1000 == 0 else f"bow{w}"

    @classmethod
    def parse(cls, text: str, words: int | None = None, **options: Any) -> ImageEncoder | None:
        m = re.fullmatch(r"bow(\d+)(k?)", text)
        if m:
            return cls(int(m.group(1)) * (1000 if m.group(2) else 1))
        return cls(words or 1000) if text == "bow" else None

    def fit_encode(self, sample: np.ndarray, descriptor_lists: Iterable[np.ndarray],
                   progress: bool = False) -> sp.csr_matrix:
        vocabulary = Vocabulary(self.words, seed=self.seed, progress=progress).fit(sample)
        words = [vocabulary.assign(d) for d in descriptor_lists]
        self.bow_ = BowEncoder(vocabulary).fit(words)
        return self.bow_.transform(words)

    def encode(self, descriptor_lists: list[np.ndarray]) -> sp.csr_matrix:
        return self.bow_.encode_descriptors(descriptor_lists)

    def state(self) -> tuple[dict, dict[str, np.ndarray]]:
        v = self.bow_.vocabulary
        params = {"words": self.words, "seed": self.seed, "n_iter": v.n_iter,
                  "nprobe": v.nprobe, "inertia": v.inertia_}
        return params, {"centroids": v.centroids_, "idf": self.bow_.idf_}

    @classmethod
    def from_state(cls, parameters: dict, arrays: dict[str, np.ndarray]) -> BowImageEncoder:
        enc = cls(int(parameters["words"]), int(parameters["seed"]))
        v = Vocabulary(enc.words, n_iter=int(parameters["n_iter"]), seed=enc.seed,
                       nprobe=int(parameters["nprobe"]))
        v.centroids_, v.inertia_ = arrays["centroids"], float(parameters["inertia"])
        enc.bow_ = BowEncoder(v)
        enc.bow_.idf_ = arrays["idf"]
        return enc


class FisherImageEncoder(ImageEncoder):
    """rootSIFT -> PCA 64 -> GMM 256 -> Fisher vector -> PCA to ``dim`` -> L2
    (:mod:`perloc.features.fisher`)."""

    kind = "fv"

    def __init__(self, dim: int = 128, seed: int = 0, projection_sample: int = 5000) -> None:
        super().__init__(seed)
        self.dim = dim
        # the PCA to ``dim`` is learned on at most this many images' raw Fisher vectors
        # (32,768 floats each): at 25k images all of them take 3.4 GB, twice that in the
        # PCA's centred copy, for a projection that a random fifth learns as well
        self.projection_sample = projection_sample

    @property
    def name(self) -> str:
        return f"fv{self.dim}"

    @classmethod
    def parse(cls, text: str, dim: int | None = None, **options: Any) -> ImageEncoder | None:
        m = re.fullmatch(r"fv(\d+)", text)
        if m:
            return cls(int(m.group(1)))
        return cls(dim or 128) if text == "fv" else None

    def fit_encode(self, sample: np.ndarray, descriptor_lists: Iterable[np.ndarray],
                   progress: bool = False) -> np.ndarray:
        self.fisher_ = FisherEncoder(seed=self.seed).fit(sample)
        fv = self.fisher_.transform_one
        n = len(descriptor_lists) if hasattr(descriptor_lists, "__len__") else None
        if n is None or n <= self.projection_sample or not hasattr(descriptor_lists,
                                                                   "__getitem__"):
            raw = _stack_rows(fv, descriptor_lists)
            self.projection_ = FisherProjection(self.dim, seed=self.seed).fit(raw)
            return self.projection_.transform(raw)
        # first the sample, read at random, then every image in order, projected as it
        # comes: the sample's raw vectors are all that is held, and they are not computed
        # twice
        picked = np.sort(np.random.default_rng(self.seed).choice(
            n, self.projection_sample, replace=False))
        bar = tqdm(total=len(picked), desc=f"{self.name} projection sample", unit="img",
                   disable=not progress, leave=False)
        raw = np.zeros((len(picked), 0), np.float32)
        for row, i in enumerate(picked):
            v = fv(descriptor_lists[int(i)])
            if raw.shape[1] == 0:
                raw = np.zeros((len(picked), v.size), np.float32)
            raw[row] = v
            bar.update(1)
        bar.close()
        self.projection_ = FisherProjection(self.dim, seed=self.seed).fit(raw)
        rows = dict(zip(picked.tolist(), range(len(picked)), strict=True))
        out = np.zeros((n, self.projection_.dim_), np.float32)
        for i, d in enumerate(descriptor_lists):
            # the sample's rows: projected from the kept vectors (the list is still read,
            # for its progress bar)
            out[i] = self.projection_.transform(raw[rows[i]] if i in rows else fv(d))[0]
        return out

    def encode(self, descriptor_lists: list[np.ndarray]) -> np.ndarray:
        return self.projection_.transform(
            np.stack([self.fisher_.transform_one(d) for d in descriptor_lists]))

    def state(self) -> tuple[dict, dict[str, np.ndarray]]:
        f = self.fisher_
        params = {"dim": self.dim, "seed": self.seed, "projection_sample": self.projection_sample,
                  "pca_dim": f.pca_dim,
                  "n_components": f.n_components, "gmm_iter": f.gmm_iter}
        arrays = {**{f"fisher_{k}": v for k, v in f.arrays().items()},
                  **{f"projection_{k}": v for k, v in self.projection_.arrays().items()}}
        return params, arrays

    @classmethod
    def from_state(cls, parameters: dict, arrays: dict[str, np.ndarray]) -> FisherImageEncoder:
        enc = cls(int(parameters["dim"]), int(parameters["seed"]),
                  int(parameters.get("projection_sample", 5000)))
        enc.fisher_ = FisherEncoder(int(parameters["pca_dim"]), int(parameters["n_components"]),
                                    enc.seed, int(parameters["gmm_iter"])).set_arrays(
            arrays["fisher_pca_mean"], arrays["fisher_pca_components"],
            arrays["fisher_weights"], arrays["fisher_means"], arrays["fisher_variances"])
        enc.projection_ = FisherProjection(enc.dim, enc.seed).set_arrays(
            arrays["projection_mean"], arrays["projection_components"])
        return enc


def _stack_rows(fn, descriptor_lists: Iterable[np.ndarray]) -> np.ndarray:
    """float32 rows ``fn(d)``; with a sized input, written into one preallocated matrix (the
    raw Fisher vectors of 25k images take 3 GB: no second copy)."""
    if not hasattr(descriptor_lists, "__len__"):
        return np.stack([fn(d) for d in descriptor_lists]).astype(np.float32, copy=False)
    out = None
    for i, d in enumerate(descriptor_lists):
        row = fn(d)
        if out is None:
            out = np.zeros((len(descriptor_lists), row.size), np.float32)
        out[i] = row
    return out if out is not None else np.zeros((0, 0), np.float32)


class ImportedDescriptors(ImageEncoder):
    """Global descriptors computed outside perloc (``perloc encode --import``): nothing to
    fit, and no way to encode new photos (import their descriptors too)."""

    kind = "import"

    def __init__(self, label: str = "imported", source: str = "") -> None:
        super().__init__(0)
        self.label, self.source = label, source

    @property
    def name(self) -> str:
        return self.label

    def fit_encode(self, sample, descriptor_lists, progress: bool = False) -> np.ndarray:
        raise EncodeError(f"{self.label}: imported descriptors are not fitted; import them with "
                          "'perloc encode DATASET --import FILE'")

    def encode(self, descriptor_lists) -> np.ndarray:
        raise EncodeError(f"{self.label}: imported descriptors have no encoder for new photos; "
                          "import the queries' descriptors ('perloc encode DATASET --import "
                          "FILE --queries FOLDER') and score them with Model.query")

    def state(self) -> tuple[dict, dict[str, np.ndarray]]:
        return {"label": self.label, "source": self.source}, {}

    @classmethod
    def from_state(cls, parameters: dict, arrays: dict[str, np.ndarray]) -> ImportedDescriptors:
        return cls(str(parameters.get("label", "imported")), str(parameters.get("source", "")))


ENCODERS: dict[str, type[ImageEncoder]] = {
    cls.kind: cls for cls in (BowImageEncoder, FisherImageEncoder, ImportedDescriptors)}


def parse_method(text: str, words: int | None = None, dim: int | None = None) -> ImageEncoder:
    """An unfitted encoder for ``--method`` (``bow``, ``fv`` or a preset like ``bow100k``)."""
    for cls in ENCODERS.values():
        encoder = cls.parse(text, words=words, dim=dim)
        if encoder is not None:
            return encoder
    raise EncodeError(f"--method {text!r}: use bow, fv or a preset like bow100k, fv128, fv512")
