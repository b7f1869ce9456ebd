"""Global image encoders behind one interface, and the registry the CLI's choices come from.

An :class:`ImageEncoder` turns the local features of an image into one row of
the database matrix: ``fit_encode`` learns on a dataset (a sample of
descriptors, then every database image) and returns the database matrix,
``encode`` turns the descriptors of new images into rows the same way, and
``encode_images`` starts from pixels with the SIFT settings it was fitted on.
Its fitted state is plain arrays and JSON parameters (``state`` /
``from_state``), never a pickle, so that loading a shared encoding cannot run
code (:mod:`perloc.features.encoding_folder` stores them).

    kind       class                     presets                        matrix
    bow        BowImageEncoder           bow1k, bow10k, bow100k         sparse CSR tf-idf, L2
    fv         FisherImageEncoder        fv128, fv512, fv2048, ...      dense float32, L2
    densevlad  DenseVladImageEncoder     densevlad (= densevlad4096),   dense float32, L2
                                         densevlad1024, densevlad256...
    densefv    DenseFisherImageEncoder   densefv (= densefv128),        dense float32, L2
                                         densefv512, ...
    import     ImportedDescriptors       (perloc encode --import)       dense float32, L2
    fused      FusedImageEncoder         fv128+densevlad4096 (any dense  dense float32, L2
                                         parts joined by +)

``densevlad`` and ``densefv`` are :class:`PixelImageEncoder` s: they start from the
pixels (dense rootSIFT on a grid, :mod:`perloc.features.dense`, computed as each image
is encoded and never stored) and never read ``features.h5``;
:func:`perloc.features.encode.encode_dataset` runs them on Dask in the steps they
expose (``fit_local``, ``raw_image``, ``fit_projection``, ``project``).

Adding an encoder: a subclass here with its ``kind`` and ``parse``, and an entry
in :data:`ENCODERS`.
"""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from functools import lru_cache
from typing import Any, ClassVar

import cv2
import faiss
import numpy as np
import scipy.sparse as sp
from threadpoolctl import ThreadpoolController
from tqdm import tqdm

from perloc.errors import PerlocError
from perloc.features.bow import BowEncoder
from perloc.features.dense import DenseConfig, dense_sift_scales
from perloc.features.fisher import FisherEncoder, FisherProjection, power_l2
from perloc.features.sift import SiftConfig, extract
from perloc.features.vlad import VladEncoder, Whitening
from perloc.features.vocabulary import Vocabulary

Matrix = np.ndarray | sp.csr_matrix


class EncodeError(PerlocError):
    """Encodings that cannot be made or loaded."""


class ImageEncoder(ABC):
    """``fit_encode(sample, descriptor lists) -> database matrix``; ``encode(lists) -> rows``."""

    kind: ClassVar[str]
    sparse: ClassVar[bool] = False
    pixels: ClassVar[bool] = False  # True: encodes from the pixels, not from features.h5
    # how the database rows are stored ("float16" halves a long dense vector on disk: 4096
    # dimensions in 8 KB; they are read back as float32)
    storage_dtype: ClassVar[str] = "float32"

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed
        self.sift_: dict | None = None  # the SiftConfig (JSON) of the features it was fit on

    def matrix_bytes(self, n: int) -> int:
        """Memory of the database matrix of ``n`` images (0: sparse, or no dense rows), the
        one part of an encoding that grows with the area (the samples are bounded)."""
        dim = getattr(self, "dim", 0)
        return 0 if self.sparse else int(n) * int(dim) * 4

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

    def encode_photo(self, image: np.ndarray, descriptors: np.ndarray) -> Matrix:
        """The row of one photo whose rootSIFT (with the dataset's settings) is already
        extracted, as localization has it: from the descriptors, or from the pixels for an
        encoder of pixels."""
        return self.encode_images([image]) if self.pixels else self.encode([descriptors])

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


def _dim_preset(cls, text: str, prefix: str, dim: int | None, default: int):
    """``cls(D)`` for ``PREFIX<D>``, ``cls(dim or default)`` for ``PREFIX``, else None."""
    m = re.fullmatch(rf"{prefix}(\d+)", text)
    if m:
        return cls(int(m.group(1)))
    return cls(dim or default) if text == prefix else None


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
        return _dim_preset(cls, text, "fv", dim, 128)

    def fit_encode(self, sample: np.ndarray, descriptor_lists: Iterable[np.ndarray],
                   progress: bool = False) -> np.ndarray:
        self.fisher_ = FisherEncoder(seed=self.seed).fit(sample, progress=progress)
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
        raw = np.zeros((len(picked), 0), np.float32)
        with tqdm(total=len(picked), desc=f"{self.name} projection sample", unit="img",
                  disable=not progress, leave=False) as bar:
            for row, i in enumerate(picked):
                v = fv(descriptor_lists[int(i)])
                if raw.shape[1] == 0:
                    raw = np.zeros((len(picked), v.size), np.float32)
                raw[row] = v
                bar.update(1)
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


@lru_cache(maxsize=1)
def _thread_pools():
    """The BLAS and OpenMP pools loaded (found once: a scan costs 5 ms)."""
    return ThreadpoolController()


@contextmanager
def one_thread() -> Iterator[None]:
    """OpenCV, faiss and BLAS on one thread for a while (then as they were): an image's
    encoding then has the same bits wherever it runs (a Dask worker, this process)."""
    cv_threads, faiss_threads = cv2.getNumThreads(), faiss.omp_get_max_threads()
    cv2.setNumThreads(1)
    faiss.omp_set_num_threads(1)
    try:
        with _thread_pools().limit(limits=1):
            yield
    finally:
        cv2.setNumThreads(cv_threads)
        faiss.omp_set_num_threads(faiss_threads)


class PixelImageEncoder(ImageEncoder):
    """An encoder of pixels: dense rootSIFT (:mod:`perloc.features.dense`) -> a local model
    (words, a GMM) -> one raw vector per image -> a projection learned on a sample of
    database vectors -> L2.

    The dataset pass (:func:`perloc.features.encode.encode_dataset`) calls the steps:
    :meth:`fit_local` on a sample of descriptors, :meth:`raw_image` of every image (on
    the workers), :meth:`fit_projection` on a sample of the raw vectors, :meth:`project`.
    ``local_sample`` caps the descriptors the local model learns from (images x per
    image), ``projection_sample`` the raw vectors the projection learns from.
    """

    pixels = True
    prefix: ClassVar[str]  # of the names: densevlad4096
    default_dim: ClassVar[int]
    options: ClassVar[tuple[tuple[str, type], ...]]  # the kind's own constructor arguments
    local_name: ClassVar[str]  # encoder.npz: the local model's arrays are "<local_name>_*"
    projection_name: ClassVar[str]  # and the projection's "<projection_name>_*"

    def __init__(self, dim: int, seed: int = 0, dense: DenseConfig | None = None,
                 local_sample: int = 500_000, projection_sample: int = 5000) -> None:
        super().__init__(seed)
        self.dim = dim
        self.dense = dense or DenseConfig()
        self.local_sample = local_sample
        self.projection_sample = projection_sample

    @property
    def name(self) -> str:
        return f"{self.prefix}{self.dim}"

    @classmethod
    def parse(cls, text: str, dim: int | None = None, **options: Any) -> ImageEncoder | None:
        return _dim_preset(cls, text, cls.prefix, dim, cls.default_dim)

    # ---- the steps ----

    @abstractmethod
    def new_local(self):
        """The unfitted local model (``fit``, ``arrays``, ``set_arrays``)."""

    @abstractmethod
    def new_projection(self):
        """The unfitted projection (``fit``, ``transform``, ``dim_``, ``arrays``,
        ``set_arrays``)."""

    @abstractmethod
    def raw(self, chunks: Iterable[np.ndarray]) -> np.ndarray:
        """One image's raw vector (float32) from its descriptors, given in chunks."""

    def fit_local(self, sample: np.ndarray) -> None:
        """Learn the local model (``local_``: words, GMM) from stacked dense descriptors."""
        self.local_ = self.new_local().fit(sample)

    def fit_projection(self, raw: np.ndarray) -> None:
        """Learn the projection (``projection_``) from raw vectors of database images."""
        self.projection_ = self.new_projection().fit(raw)

    def project(self, raw: np.ndarray) -> np.ndarray:
        """Rows (float32, L2) of raw vectors."""
        return self.projection_.transform(raw)

    @property
    def dim_(self) -> int:
        """The dimension of the rows (``dim`` capped by what the projection's sample
        supports)."""
        return self.projection_.dim_

    def local_arrays(self) -> dict[str, np.ndarray]:
        """The fitted local model's arrays (also kept by an unfinished dataset pass)."""
        return self.local_.arrays()

    def set_local_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        self.local_ = self.new_local().set_arrays(**arrays)

    def projection_arrays(self) -> dict[str, np.ndarray]:
        return self.projection_.arrays()

    def set_projection_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        self.projection_ = self.new_projection().set_arrays(**arrays)

    def describe(self, image: np.ndarray) -> Iterator[np.ndarray]:
        """The image's dense descriptors, one bin size at a time."""
        return (d for _, d in dense_sift_scales(image, self.dense))

    def raw_image(self, image: np.ndarray) -> np.ndarray:
        """The raw vector of an image (BGR or gray), computed on one thread."""
        with one_thread():
            return self.raw(self.describe(image))

    def parameters(self) -> dict:
        """Every constructor argument, as JSON (the parameters of :meth:`state`)."""
        return {"dim": self.dim, "seed": self.seed, "dense": self.dense.to_json(),
                "local_sample": self.local_sample, "projection_sample": self.projection_sample,
                **{name: getattr(self, name) for name, _ in self.options}}

    def state(self) -> tuple[dict, dict[str, np.ndarray]]:
        arrays = {f"{self.local_name}_{k}": v for k, v in self.local_arrays().items()}
        arrays.update({f"{self.projection_name}_{k}": v
                       for k, v in self.projection_arrays().items()})
        return self.parameters(), arrays

    @classmethod
    def from_state(cls, parameters: dict, arrays: dict[str, np.ndarray]) -> PixelImageEncoder:
        enc = cls(int(parameters["dim"]), int(parameters["seed"]),
                  DenseConfig.from_json(parameters["dense"]), int(parameters["local_sample"]),
                  int(parameters["projection_sample"]),
                  **{name: kind(parameters[name]) for name, kind in cls.options})
        for prefix, setter in ((cls.local_name, enc.set_local_arrays),
                               (cls.projection_name, enc.set_projection_arrays)):
            setter({k[len(prefix) + 1:]: v for k, v in arrays.items()
                    if k.startswith(prefix + "_")})
        return enc

    # ---- the ImageEncoder interface, on descriptors or images in memory ----

    def fit_encode(self, sample: np.ndarray, descriptor_lists: Iterable[np.ndarray],
                   progress: bool = False) -> np.ndarray:
        """Learn from dense descriptors (``sample`` and every image's list) in memory; the
        projection learns from at most ``projection_sample`` of the images (a random
        sample)."""
        self.fit_local(sample)
        raw = _stack_rows(lambda d: self.raw([d]), descriptor_lists)
        picked = projection_rows(len(raw), self.projection_sample, self.seed)
        self.fit_projection(raw[picked])
        return self.project(raw)

    def encode(self, descriptor_lists: list[np.ndarray]) -> np.ndarray:
        return self.project(np.stack([self.raw([d]) for d in descriptor_lists]))

    def encode_images(self, images: list[np.ndarray]) -> np.ndarray:
        """Rows for images (BGR or gray arrays): dense descriptors, then the encoding."""
        return self.project(np.stack([self.raw_image(im) for im in images]))


def projection_rows(n: int, sample: int, seed: int) -> np.ndarray:
    """The rows (sorted) a projection learns from: all of ``n``, or a random ``sample``."""
    if n <= sample:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, sample, replace=False))


class DenseVladImageEncoder(PixelImageEncoder):
    """DenseVLAD (Torii et al., TPAMI 2018, section 6.1): dense rootSIFT (4 bin sizes) ->
    VLAD over ``words`` words, intra-normalised, L2 -> PCA-whitening to ``dim`` -> L2
    (:mod:`perloc.features.vlad`).

    ``regularisation`` is the whitening's ``eps`` as a fraction of the mean eigenvalue
    (:class:`perloc.features.vlad.Whitening`, where the default of 1 is measured). The
    grid step is the paper's 2 pixels: the whole encoding of a 640 x 480 image (about
    180,000 descriptors) takes about 0.25 s on one core (``benchmarks/bench_dense.py``).
    """

    kind = "densevlad"
    prefix = "densevlad"
    storage_dtype = "float16"
    default_dim = 4096
    options = (("words", int), ("regularisation", float), ("n_iter", int))
    local_name, projection_name = "vlad", "whitening"

    def __init__(self, dim: int = 4096, seed: int = 0, dense: DenseConfig | None = None,
                 local_sample: int = 500_000, projection_sample: int = 5000,
                 words: int = 128, regularisation: float = 1.0, n_iter: int = 20) -> None:
        super().__init__(dim, seed, dense, local_sample, projection_sample)
        self.words = words
        self.regularisation = regularisation
        self.n_iter = n_iter

    def new_local(self) -> VladEncoder:
        return VladEncoder(self.words, self.seed, self.n_iter)

    def new_projection(self) -> Whitening:
        return Whitening(self.dim, self.regularisation, self.seed)

    def raw(self, chunks: Iterable[np.ndarray]) -> np.ndarray:
        sums = None
        for d in chunks:
            part = self.local_.residuals(d)
            sums = part if sums is None else sums + part
        if sums is None:
            sums = np.zeros(self.local_.centroids_.shape)
        return self.local_.normalise(sums)


class DenseFisherImageEncoder(PixelImageEncoder):
    """Fisher vectors of dense rootSIFT, for comparison with DenseVLAD: the dense
    descriptors of :class:`DenseVladImageEncoder` -> PCA 64 -> GMM 256 -> Fisher vector
    (32,768-D), signed square root, L2 -> PCA to ``dim`` -> L2, as perloc's ``fv``
    (:mod:`perloc.features.fisher`) does with detected rootSIFT. The GMM learns from at
    most ``local_sample`` descriptors (256,000: 1,000 per component)."""

    kind = "densefv"
    prefix = "densefv"
    default_dim = 128
    options = (("pca_dim", int), ("n_components", int), ("gmm_iter", int))
    local_name, projection_name = "fisher", "projection"

    def __init__(self, dim: int = 128, seed: int = 0, dense: DenseConfig | None = None,
                 local_sample: int = 256_000, projection_sample: int = 5000,
                 pca_dim: int = 64, n_components: int = 256, gmm_iter: int = 100) -> None:
        super().__init__(dim, seed, dense, local_sample, projection_sample)
        self.pca_dim, self.n_components, self.gmm_iter = pca_dim, n_components, gmm_iter

    def new_local(self) -> FisherEncoder:
        return FisherEncoder(self.pca_dim, self.n_components, self.seed, self.gmm_iter)

    def new_projection(self) -> FisherProjection:
        return FisherProjection(self.dim, self.seed)

    def raw(self, chunks: Iterable[np.ndarray]) -> np.ndarray:
        # the gradients are means over the descriptors: chunks combine by their sizes
        total, count = None, 0
        for d in chunks:
            if len(d):
                part = self.local_.raw(d) * len(d)
                total = part if total is None else total + part
                count += len(d)
        if total is None:
            return np.zeros(2 * self.pca_dim * self.n_components, np.float32)
        return power_l2(total / count).astype(np.float32)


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


class FusedImageEncoder(ImageEncoder):
    """A late fusion of dense encodings of the same database (``fv128+densevlad4096``:
    detected sparse rootSIFT and a dense grid): each part's rows weighted by
    ``1 / sqrt(spread)``, concatenated, L2-normalised. ``spread`` is the standard
    deviation of the part's similarities between database images (a seeded sample), so a
    dot product of fused rows is, up to one constant, the sum of the parts' similarities
    in units of their spread: the z-score fusion of rankings, with no weight to tune, in one
    vector that the classifiers, calibrations and localization use like any other.

    Built from its parts' encodings (:func:`perloc.features.encode.encode_dataset` makes
    the missing ones first); a photo is encoded by every part, from its pixels and its
    rootSIFT. Each part's fitted state is stored inside the fused encoder's files.
    """

    kind = "fused"
    pixels = True  # a photo's row needs its pixels (and its rootSIFT)
    storage_dtype = "float16"

    def __init__(self, parts: tuple[str, ...], seed: int = 0) -> None:
        super().__init__(seed)
        if len(parts) < 2 or len(set(parts)) != len(parts):
            raise EncodeError(f"fusion {'+'.join(parts)}: needs two or more different parts")
        self.parts = tuple(parts)
        self.encoders_: list[ImageEncoder] | None = None
        self.weights_: np.ndarray | None = None

    @property
    def name(self) -> str:
        return "+".join(self.parts)

    @classmethod
    def parse(cls, text: str, **options: Any) -> ImageEncoder | None:
        if "+" not in text:
            return None
        parts = tuple(text.split("+"))
        for part in parts:
            try:
                encoder = parse_method(part)
            except EncodeError as exc:
                raise EncodeError(f"--method {text!r}: part {part!r} is not an encoding "
                                  f"({str(exc).split(': ', 1)[1]})") from None
            if encoder.sparse or isinstance(encoder, FusedImageEncoder):
                raise EncodeError(f"--method {text!r}: {part} cannot be fused (only dense "
                                  "encodings such as fv128 or densevlad4096)")
        return cls(parts)

    def fit_parts(self, encoders: list[ImageEncoder], matrices: list[np.ndarray],
                  sample: int = 500) -> np.ndarray:
        """Learn the weights from the parts' fitted encoders and database matrices (rows of
        the same images in the same order); the fused database matrix."""
        rng = np.random.default_rng(self.seed)
        rows = np.sort(rng.choice(len(matrices[0]), min(sample, len(matrices[0])),
                                  replace=False))
        spreads = [float(np.std(np.asarray(m[rows], np.float32) @ np.asarray(m, np.float32).T))
                   for m in matrices]
        self.encoders_ = list(encoders)
        self.weights_ = 1.0 / np.sqrt(np.maximum(spreads, 1e-12))
        return self.combine([np.asarray(m, np.float32) for m in matrices])

    def combine(self, rows: list[Matrix]) -> np.ndarray:
        """Fused rows from each part's rows (in the parts' order)."""
        dense = [np.asarray(r.toarray() if sp.issparse(r) else r, np.float32) for r in rows]
        out = np.hstack([w * r for w, r in zip(self.weights_, dense, strict=True)])
        return (out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
                ).astype(np.float32)

    def fit_encode(self, sample, descriptor_lists, progress: bool = False) -> np.ndarray:
        raise EncodeError(f"{self.name}: a fusion is built from its parts' encodings "
                          f"('perloc encode DATASET --method {self.name}')")

    def encode(self, descriptor_lists) -> np.ndarray:
        raise EncodeError(f"{self.name}: a fusion encodes photos (their pixels and rootSIFT), "
                          "not descriptor lists")

    def encode_images(self, images: list[np.ndarray]) -> np.ndarray:
        return self.combine([e.encode_images(images) for e in self.encoders_])

    def encode_photo(self, image: np.ndarray, descriptors: np.ndarray) -> np.ndarray:
        return self.combine([e.encode_photo(image, descriptors) for e in self.encoders_])

    def state(self) -> tuple[dict, dict[str, np.ndarray]]:
        parts, arrays = [], {}
        for i, encoder in enumerate(self.encoders_):
            parameters, part_arrays = encoder.state()
            parts.append({"name": self.parts[i], "kind": encoder.kind,
                          "parameters": parameters, "sift": encoder.sift_})
            arrays.update({f"part{i}_{k}": v for k, v in part_arrays.items()})
        return {"parts": parts, "weights": [float(w) for w in self.weights_],
                "seed": self.seed}, arrays

    @classmethod
    def from_state(cls, parameters: dict, arrays: dict[str, np.ndarray]) -> FusedImageEncoder:
        fused = cls(tuple(p["name"] for p in parameters["parts"]), int(parameters["seed"]))
        fused.encoders_ = []
        for i, part in enumerate(parameters["parts"]):
            prefix = f"part{i}_"
            encoder = ENCODERS[part["kind"]].from_state(
                part["parameters"],
                {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)})
            encoder.sift_ = part["sift"]
            fused.encoders_.append(encoder)
        fused.weights_ = np.asarray(parameters["weights"], np.float64)
        return fused


ENCODERS: dict[str, type[ImageEncoder]] = {
    cls.kind: cls for cls in (BowImageEncoder, FisherImageEncoder, DenseVladImageEncoder,
                              DenseFisherImageEncoder, ImportedDescriptors, FusedImageEncoder)}


def parse_method(text: str, words: int | None = None, dim: int | None = None) -> ImageEncoder:
    """An unfitted encoder for ``--method`` (``bow``, ``fv``, ``densevlad``, ``densefv``, or a
    preset like ``bow100k``, ``densevlad4096``)."""
    for cls in ENCODERS.values():
        encoder = cls.parse(text, words=words, dim=dim)
        if encoder is not None:
            return encoder
    raise EncodeError(f"--method {text!r}: use bow, fv, densevlad, densefv, a preset like "
                      "bow100k, fv128, densevlad4096, densevlad1024, densefv128, or a fusion "
                      "like fv128+densevlad4096")
