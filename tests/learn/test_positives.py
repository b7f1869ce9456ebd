"""Verified positives: a pair's match count depends on the pair only."""

from __future__ import annotations

import numpy as np

from perloc.features.encoding_folder import Encoding
from perloc.layout import FEATURES
from perloc.learn.positives import PositiveConfig, candidate_pairs, verified_matches, verify_batch
from perloc.learn.train import load_database


def test_counts_do_not_depend_on_the_pairs_verified_before(city_dataset):
    db = load_database(Encoding.of(city_dataset, "bow1k"))
    config = PositiveConfig()
    pairs = candidate_pairs(db.matrix, db.positions, config)[:600]
    features = str(city_dataset / FEATURES)
    forward = verify_batch(features, db.names, pairs, config)
    backward = verify_batch(features, db.names, pairs[::-1], config)[::-1]
    # when RANSAC finds no model OpenCV leaves the inlier mask uninitialised: the count was
    # whatever the previous pair left in that memory (the train interrupt test caught it)
    np.testing.assert_array_equal(forward, backward)
    assert forward.max() > config.min_matches  # some pairs do verify


def test_pairs_verified_before_are_not_verified_again(city_dataset):
    from perloc.learn.train import mine_positives
    from perloc.parallel import Runner

    db = load_database(Encoding.of(city_dataset, "bow1k"))
    config = PositiveConfig()
    pairs = candidate_pairs(db.matrix, db.positions, config)
    names = [(db.names[a], db.names[b]) for a, b in pairs]
    # what another encoding verified: every pair but the first five (a count no
    # verification gives, so that a pair verified again shows)
    known = {k: -7 for k in names[5:]}
    with Runner(None, 0) as runner:
        again, counts = mine_positives(db, config, runner, known=known)
    np.testing.assert_array_equal(again, pairs)
    fresh = verify_batch(str(city_dataset / FEATURES), db.names, pairs[:5], config)
    np.testing.assert_array_equal(counts[:5], fresh)
    assert (counts[5:] == -7).all()
    assert len(known) == len(pairs) and [known[k] for k in names[:5]] == fresh.tolist()


def test_eight_matches_verify_nothing():
    rng = np.random.default_rng(0)
    desc = rng.random((8, 128), np.float32)
    kp = rng.random((8, 4)) * 300
    # any 8 correspondences fit a fundamental matrix exactly: nothing is verified
    assert verified_matches(kp, desc, kp + 5.0, desc) == 0
    desc = rng.random((60, 128), np.float32)
    kp = rng.random((60, 4)) * 300
    assert verified_matches(kp, desc, kp + 5.0, desc) == 60  # a pure shift: all inliers
