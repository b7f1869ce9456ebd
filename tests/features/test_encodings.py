from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.sparse as sp
from sklearn.cluster import KMeans
from sklearn.mixture import GaussianMixture

from perloc.features.bow import BowEncoder, InvertedFile
from perloc.features.fisher import FisherEncoder, fisher_gradients, power_l2
from perloc.features.sift import SiftConfig, extract
from perloc.features.vocabulary import Vocabulary
from tests.features.conftest import nordland


@pytest.fixture(scope="module")
def real_descriptors(real_views):
    return [extract(v, SiftConfig(max_keypoints=1500))[1] for v in real_views]


@pytest.mark.shared
def test_approximate_kmeans_inertia_within_2_percent_of_exact(real_descriptors):
    x = np.concatenate(real_descriptors)[::2]
    ours = Vocabulary(64, n_iter=25, seed=0).fit(x)
    exact = KMeans(64, n_init=1, random_state=0, max_iter=300).fit(x)
    assert ours.inertia_ <= exact.inertia_ * 1.02
    # from 4096 words on, assignment is approximate (IVF)
    everything = np.concatenate(real_descriptors)
    big = Vocabulary(4096, n_iter=5).fit(everything)
    # its inertia is that of the approximate assignment: not below the exact, and close to it
    exact_inertia = big.inertia(everything)
    assert exact_inertia <= big.inertia_ <= 1.1 * exact_inertia  # measured: 7% above
    words = big.assign(x[:2000])
    import faiss

    flat = faiss.IndexFlatL2(128)
    flat.add(big.centroids_)
    exact_words = flat.search(x[:2000], 1)[1][:, 0]
    assert (words == exact_words).mean() > 0.9


def test_kmeans_under_a_progress_bar_counts_its_iterations_and_learns_the_same(capsys):
    x = np.random.default_rng(1).normal(size=(60_000, 32)).astype(np.float32)
    quiet = Vocabulary(4096, n_iter=4, seed=3).fit(x)
    capsys.readouterr()
    shown = Vocabulary(4096, n_iter=4, seed=3, progress=True).fit(x)
    bar = capsys.readouterr().err.replace("\r", "\n")
    assert "vocabulary of 4096 words" in bar and "4/4" in bar
    assert np.array_equal(quiet.centroids_, shown.centroids_)
    assert quiet.inertia_ == shown.inertia_


def test_tfidf_inverted_file_matches_a_dense_reference():
    rng = np.random.default_rng(0)
    vocab = Vocabulary(50, seed=0).fit(rng.normal(size=(2000, 8)).astype(np.float32))
    db_words = [rng.integers(0, 50, rng.integers(5, 40)) for _ in range(30)]
    enc = BowEncoder(vocab).fit(db_words)
    x = enc.transform(db_words)
    # dense reference, written out plainly
    counts = np.zeros((30, 50))
    for i, w in enumerate(db_words):
        for word in w:
            counts[i, word] += 1
    df = (counts > 0).sum(0)
    idf = np.where(df > 0, np.log(30 / np.maximum(df, 1)), 0)
    dense = counts * idf
    dense /= np.linalg.norm(dense, axis=1, keepdims=True)
    assert np.allclose(x.toarray(), dense, atol=1e-6)
    q_words = [rng.integers(0, 50, 20) for _ in range(4)]
    q = enc.transform(q_words)
    qd = np.zeros((4, 50))
    for i, w in enumerate(q_words):
        for word in w:
            qd[i, word] += 1
    qd *= idf
    qd /= np.linalg.norm(qd, axis=1, keepdims=True)
    inv = InvertedFile(x)
    assert np.allclose(inv.scores(q), qd @ dense.T, atol=1e-6)
    assert np.allclose(inv.scores_fast(q), qd @ dense.T, atol=1e-6)
    assert sp.issparse(x) and x.dtype == np.float32


@pytest.mark.shared
def test_fisher_vector_equals_scikit_image(real_descriptors):
    from skimage.feature import fisher_vector

    warnings.filterwarnings("ignore")
    enc = FisherEncoder(pca_dim=64, n_components=32, gmm_iter=20).fit(
        np.concatenate(real_descriptors))
    y = enc.project(real_descriptors[0]).astype(np.float64)
    theirs = fisher_vector(y, enc.gmm_)[32:]  # without the K mixture-weight entries
    ours = enc.raw(real_descriptors[0])
    assert ours.shape == (2 * 32 * 64,)
    assert np.abs(ours - theirs).max() < 1e-5
    final = enc.transform_one(real_descriptors[0])
    assert np.allclose(final, power_l2(theirs), atol=1e-5)
    assert np.linalg.norm(final) == pytest.approx(1.0, abs=1e-5)


@pytest.mark.shared
def test_fisher_vectors_of_nordland_dense_sift(shared):
    warnings.filterwarnings("ignore")
    config = SiftConfig(dense=True, dense_step=4, upscale_small=128)
    summer = [extract(im, config)[1] for im in nordland("summer", 20)]
    enc = FisherEncoder(pca_dim=32, n_components=16, gmm_iter=10).fit(np.concatenate(summer))
    fv = enc.transform(summer)
    assert fv.shape == (20, 2 * 16 * 32) and np.isfinite(fv).all()
    g = enc.gmm_
    direct = fisher_gradients(enc.project(summer[0]), g.weights_, g.means_, g.covariances_)
    assert np.allclose(power_l2(direct), fv[0], atol=1e-6)


def test_gmm_fit_is_deterministic():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(3000, 16))
    warnings.filterwarnings("ignore")
    a = GaussianMixture(8, covariance_type="diag", random_state=0).fit(x).means_
    b = GaussianMixture(8, covariance_type="diag", random_state=0).fit(x).means_
    assert np.array_equal(a, b)


def test_representations_on_synthetic_city_views():
    """BOW and FV on views of the synthetic city: a view of another capture of the same
    place ranks above the views of far-away places."""
    from perloc.collect.cutouts import CutoutPlan, View
    from perloc.features.fisher import FisherProjection
    from perloc.sim.city import City, CityConfig

    warnings.filterwarnings("ignore")
    city = City(CityConfig(seed=4, blocks=(2, 1)))
    nodes = city.nodes
    places = [p for p, n in nodes.items() if n.capture == 0 and n.street[0] == "h"
              and len(n.history) == 2][:6]
    config = SiftConfig(max_keypoints=1500)

    def view(pid: str) -> np.ndarray:
        image = city.render(pid, 2)
        node = nodes[pid]
        plan = CutoutPlan(image.shape[1], image.shape[0])
        return plan.cut_image(image, 0.0, View(node.heading + 90, 4.0, 90, 512, 384))

    db = [extract(view(p), config)[1] for p in places]
    assert min(len(d) for d in db) >= 300
    queries = [extract(view(nodes[p].history[0]), config)[1] for p in places]
    vocab = Vocabulary(500, seed=0).fit(np.concatenate(db))
    bow = BowEncoder(vocab).fit([vocab.assign(d) for d in db])
    scores = InvertedFile(bow.encode_descriptors(db)).scores(bow.encode_descriptors(queries))
    assert (scores.argmax(axis=1) == np.arange(len(places))).mean() >= 0.8
    fisher = FisherEncoder(pca_dim=32, n_components=16, gmm_iter=20).fit(np.concatenate(db))
    proj = FisherProjection(6).fit(fisher.transform(db))
    fdb, fq = proj.transform(fisher.transform(db)), proj.transform(fisher.transform(queries))
    assert fdb.shape == (6, 6)
    assert (np.argmax(fq @ fdb.T, axis=1) == np.arange(len(places))).mean() >= 0.5


class _Lists:
    """Descriptor lists as the dataset encoder gives them: sized, indexable, iterable."""

    def __init__(self, lists: list[np.ndarray]) -> None:
        self.lists = lists

    def __len__(self) -> int:
        return len(self.lists)

    def __getitem__(self, i: int) -> np.ndarray:
        return self.lists[i]

    def __iter__(self):
        return iter(self.lists)


def test_fv_projection_is_learned_on_a_sample_of_images_and_applied_to_all():
    from perloc.features.fisher import FisherProjection
    from perloc.features.methods import FisherImageEncoder

    rng = np.random.default_rng(5)
    lists = [(rng.random((150, 128), np.float32) ** 3) for _ in range(24)]
    sample = np.concatenate(lists)[:1024]  # the fewest a GMM of 256 components takes
    enc = FisherImageEncoder(8, projection_sample=10)
    matrix = enc.fit_encode(sample, _Lists(lists))
    raw = np.stack([enc.fisher_.transform_one(d) for d in lists])
    picked = np.sort(np.random.default_rng(0).choice(24, 10, replace=False))
    expected = FisherProjection(8).fit(raw[picked]).transform(raw)
    assert matrix.shape == (24, 8) and np.allclose(matrix, expected, atol=1e-5)
    assert np.allclose(enc.encode(lists[:3]), matrix[:3], atol=1e-5)  # queries: the same map
    # not learned on all images: a projection fitted on all 24 gives other vectors
    assert not np.allclose(FisherProjection(8).fit(raw).transform(raw), matrix, atol=1e-3)
    # the parameter is kept with the encoder
    params, arrays = enc.state()
    again = FisherImageEncoder.from_state(params, arrays)
    assert again.projection_sample == 10
    assert np.array_equal(again.encode(lists[:3]), enc.encode(lists[:3]))
    # from a plain iterator (as with no more images than the sample): every image, as before
    every = FisherImageEncoder(8, projection_sample=10).fit_encode(sample, iter(lists))
    assert np.allclose(every, FisherProjection(8).fit(raw).transform(raw), atol=1e-5)
