"""Feature contributions add up to the BOW classifier's score."""

from __future__ import annotations

import numpy as np

from perloc.evaluate.contributions import feature_contributions
from perloc.features.bow import BowEncoder
from perloc.features.vocabulary import Vocabulary


def test_contributions_sum_to_the_score():
    rng = np.random.default_rng(0)
    descs = [rng.random((150, 128)).astype(np.float32) for _ in range(12)]
    vocab = Vocabulary(32, seed=0).fit(np.concatenate(descs))
    encoder = BowEncoder(vocab).fit([vocab.assign(d) for d in descs])
    w = rng.normal(size=32)
    for d in descs[:3]:
        c = feature_contributions(encoder, d, w)
        x = encoder.transform([vocab.assign(d)]).toarray()[0]
        assert len(c) == len(d)
        np.testing.assert_allclose(c.sum(), x @ w, rtol=1e-4)
