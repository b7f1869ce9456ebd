"""tests/pinned.py: results equal this platform's pinned set; another platform's set is a
bound within one query on a few numbers only."""

from __future__ import annotations

import json

import pytest

from tests import pinned

NAME = "a pinned run"
SET = {f"r@{k}": round(k / 24, 4) for k in range(1, 14)}  # 13 numbers, as localize's


@pytest.fixture
def pins(tmp_path, monkeypatch):
    monkeypatch.setattr(pinned, "PINS", tmp_path / "pinned.json")
    monkeypatch.delenv("PERLOC_UPDATE_PINS", raising=False)

    def write(platform: str) -> None:
        (tmp_path / "pinned.json").write_text(json.dumps({NAME: {platform: SET}}))
    return write


def test_this_platforms_set_is_held_exactly(pins):
    pins(pinned.numeric_platform())
    pinned.check_pinned(NAME, SET, one=1 / 24)
    with pytest.raises(AssertionError, match="results moved"):
        pinned.check_pinned(NAME, {**SET, "r@1": SET["r@1"] + 1 / 24}, one=1 / 24)


def test_another_platforms_set_bounds_a_few_numbers_by_one_query(pins):
    pins("another CPU")
    two = {**SET, "r@1": SET["r@1"] + 1 / 24, "r@2": SET["r@2"] - 1 / 24}
    with pytest.warns(UserWarning, match="within one query"):
        pinned.check_pinned(NAME, two, one=1 / 24)
    three = {**two, "r@3": SET["r@3"] + 1 / 24}
    with pytest.raises(AssertionError, match="results moved"):
        pinned.check_pinned(NAME, three, one=1 / 24)
    with pytest.raises(AssertionError, match="results moved"):  # more than one query
        pinned.check_pinned(NAME, {**SET, "r@1": SET["r@1"] + 2 / 24}, one=1 / 24)
    with pytest.raises(AssertionError, match="results moved"):  # no bound given: exact
        pinned.check_pinned(NAME, two)
