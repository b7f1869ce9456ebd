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


def test_eight_matches_verify_nothing_and_too_few_are_not_an_edge():
    from dataclasses import replace

    rng = np.random.default_rng(0)
    desc = rng.random((8, 128), np.float32)
    kp = rng.random((8, 4)) * 300
    # any 8 correspondences fit a fundamental matrix exactly: nothing is verified
    assert verified_matches(kp, desc, kp + 5.0, desc, replace(PositiveConfig(), min_matches=1)) == 0
    desc = rng.random((60, 128), np.float32)
    kp = rng.random((60, 4)) * 300
    assert verified_matches(kp, desc, kp + 5.0, desc) == 60  # a pure shift: all inliers
    scattered = rng.random((60, 4)) * 300  # the same matches, no geometry
    assert verified_matches(kp, desc, scattered, desc) < PositiveConfig().min_matches
    # fewer matches than an edge needs: their number, below the bar, without RANSAC
    assert verified_matches(kp[:30], desc[:30], scattered[:30], desc[:30]) == 30


def test_a_training_takes_and_keeps_the_pairs_verified_before(city_dataset, tmp_path):
    from dataclasses import replace

    from perloc.learn.positives import VerifiedPairs
    from perloc.learn.train import train
    from tests.learn.conftest import SMALL_TRAIN

    enc = Encoding.of(city_dataset, "bow1k")
    db = load_database(enc)
    config = PositiveConfig()
    pairs = candidate_pairs(db.matrix, db.positions, config)
    memo = VerifiedPairs()
    # counts no verification gives, for every candidate pair but the first three: a
    # training that verified them again would not see them
    fake = config.min_matches + 17
    memo.known(config).update({(db.names[a], db.names[b]): fake for a, b in pairs[3:]})
    assert memo.known(replace(config, ransac_px=3.0)) == {}  # kept per setting
    model = train(enc, tmp_path / "bow1k", replace(SMALL_TRAIN, pvalue=False,
                                                   calibration="wnorm", use_positives=True),
                  n_workers=0, progress=False, verified=memo)
    with np.load(model / "positives.npz") as z:
        np.testing.assert_array_equal(z["pairs"], pairs)
        counts = z["matches"]
    assert (counts[3:] == fake).all()
    fresh = verify_batch(str(city_dataset / FEATURES), db.names, pairs[:3], config)
    np.testing.assert_array_equal(counts[:3], fresh)
    assert len(memo.known(config)) == len(pairs)  # the three new ones added
