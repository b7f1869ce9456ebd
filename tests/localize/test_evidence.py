"""The answer's evidence is a typed record that the confidence map reads by field: a
feature renamed on one side fails loudly instead of becoming 0."""

from __future__ import annotations

import json
from dataclasses import fields, make_dataclass

import numpy as np
import pytest

from perloc.localize.answer import UNKNOWN, Localization
from perloc.localize.confidence import EVIDENCE, Evidence, evidence_vector


def test_every_feature_of_the_map_is_a_field_of_the_evidence():
    assert set(EVIDENCE) <= {f.name for f in fields(Evidence)}


def test_a_renamed_field_fails_loudly():
    renamed = [(f.name if f.name != "best_inliers" else "best_view_inliers", float, 1.0)
               for f in fields(Evidence)]
    other = make_dataclass("Renamed", renamed)()
    with pytest.raises(AttributeError, match="best_inliers"):
        evidence_vector(other)


def test_the_vector_reads_each_field_in_the_maps_order():
    e = Evidence(pose_inliers=np.e - 1, top_score=0.25, prior_excluded=0.5)
    v = evidence_vector(e)
    assert v[EVIDENCE.index("pose_inliers")] == pytest.approx(1.0)  # log1p of the count
    assert v[EVIDENCE.index("top_score")] == 0.25
    assert v[EVIDENCE.index("prior_excluded")] == 0.5
    assert not v[EVIDENCE.index("best_inliers")]
    assert (evidence_vector(None) == evidence_vector(Evidence())).all()  # measured nothing


def test_the_evidence_is_strict_json_in_an_answer():
    a = Localization("p.jpg", UNKNOWN, "no shortlisted view verified", evidence=Evidence())
    d = json.loads(json.dumps(a.to_json(), allow_nan=False))
    assert d["evidence"]["second_score"] is None and d["evidence"]["pose_inliers"] == 0.0
    assert json.loads(json.dumps(Localization("q", UNKNOWN, "").to_json(),
                                 allow_nan=False))["evidence"] is None
