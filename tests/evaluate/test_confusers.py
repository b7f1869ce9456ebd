"""Confuser suppression (Knopp et al. 2010): what it removes, by hand and on a crawled city."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from perloc.evaluate.confusers import ConfuserSuppression, window_means
from perloc.features.bow import BowEncoder
from perloc.features.vocabulary import Vocabulary


def test_window_means_by_hand():
    kp = np.array([[0.0, 0.0], [10.0, 0.0], [100.0, 5.0]])
    means = window_means(kp, np.array([1.0, 2.0, 9.0]), window=21)
    assert np.allclose(means, [1.5, 1.5, 9.0])
    assert np.allclose(window_means(kp, np.array([1.0, 2.0, 9.0]), window=1000), 4.0)


def _vocabulary(n_words: int) -> Vocabulary:
    rng = np.random.default_rng(0)
    return Vocabulary(n_words=n_words, n_iter=2).fit(
        rng.normal(size=(40 * n_words, 8)).astype(np.float32))


def test_a_word_seen_at_every_far_place_is_removed_where_it_clusters():
    n_words, shared = 80, 79
    bow = BowEncoder(_vocabulary(n_words))
    words, keypoints = [], []
    for j in range(6):  # six places 1 km apart, each with its own 10 words on the right
        unique = np.arange(10 * j, 10 * j + 10)
        words.append(np.concatenate([np.full(10, shared), unique]))
        left = np.c_[np.linspace(0, 20, 10), np.full(10, 50.0)]  # a tree on the left
        right = np.c_[np.linspace(300, 330, 10), np.full(10, 50.0)]
        keypoints.append(np.vstack([left, right]))
    bow.fit(words + [np.arange(n_words - 1)])  # idf from a collection where 79 is common
    matrix = bow.transform(words)
    positions = np.c_[np.arange(6) * 1000.0, np.zeros(6)]
    cs = ConfuserSuppression(neighbours=5, radius=200).fit(bow, words, keypoints, matrix,
                                                           positions)
    assert np.allclose(cs.removed_, 0.5)
    assert cs.matrix_[:, shared].nnz == 0
    expected = bow.transform([w[10:] for w in words])
    assert abs(cs.matrix_ - expected).max() < 1e-6
    # nothing is far away: nothing is a confuser
    near = ConfuserSuppression(neighbours=5, radius=1e5).fit(bow, words, keypoints, matrix,
                                                             positions)
    assert np.all(near.removed_ == 0) and abs(near.matrix_ - matrix).max() < 1e-6


def test_city_suppression_keeps_the_encoding_when_nothing_is_confusing(city_dataset):
    from perloc.features.store import FeatureStore
    from perloc.learn.database import load_database

    db = load_database(city_dataset / "encodings" / "bow1k")
    encoder = db.encoding.encoder().bow_
    with FeatureStore(city_dataset / "features.h5") as store:
        feats = [store.get(n) for n in db.names]
    words = [encoder.vocabulary.assign(d) for _, d in feats]
    keypoints = [k for k, _ in feats]
    off = ConfuserSuppression(threshold=np.inf, radius=40).fit(encoder, words, keypoints,
                                                              db.matrix, db.positions)
    assert abs(off.matrix_ - sp.csr_matrix(db.matrix)).max() < 1e-5
    on = ConfuserSuppression(radius=40).fit(encoder, words, keypoints, db.matrix, db.positions)
    assert 0.0 < on.removed_.mean() < 1.0
    assert on.matrix_.nnz < db.matrix.nnz
