"""The synthetic night against the real one (docs/night.md): the statistics that decide
matching, on the tuning city's day/night pairs, within the tolerances stated from Gardens
Point's real pairs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from perloc.evaluate.night import (
    TOLERANCES,
    against_tolerances,
    image_statistics,
    pair_statistics,
    quartiles,
)
from perloc.sim.city import City, CityConfig

PAIRS = 30  # the pairs of experiments/night_statistics.py (tuning city 100)


@pytest.fixture(scope="module")
def measured() -> dict:
    city = City(CityConfig(seed=100, blocks=(1, 1)))
    sift = cv2.SIFT_create()
    day, night, pair = [], [], []
    for spec in city.query_specs(PAIRS):
        d, n = city.day_night_pair(spec)
        day.append(image_statistics(d, sift))
        night.append(image_statistics(n, sift))
        pair.append(pair_statistics(d, n, sift))
    return against_tolerances(quartiles(day), quartiles(night), quartiles(pair))


@pytest.mark.parametrize("statistic", ["saturation", "noise_sigma", "snr",
                                       "dense_inlier_share"])
def test_the_synthetic_night_is_within_the_real_nights_tolerance(measured, statistic):
    value, met = measured[statistic]
    kind, low, high = TOLERANCES[statistic]
    assert met, f"{statistic} ({kind}) {value:.3g} outside {low}-{high}"


@pytest.mark.xfail(strict=True, reason="the gap docs/night.md states: the synthetic lamps "
                   "move DoG keypoints more than the real night does, and fewer of its "
                   "sparse matches are wrong")
@pytest.mark.parametrize("statistic", ["sparse_inlier_share", "repeatability"])
def test_the_sparse_statistics_are_not_yet_the_real_nights(measured, statistic):
    assert measured[statistic][1]


def test_a_day_night_pair_is_one_place_from_two_walks():
    city = City(CityConfig(seed=100, blocks=(1, 1)))
    spec = city.query_specs(1)[0]
    day, night = city.day_night_pair(spec)
    again = city.day_night_pair(spec)
    assert np.array_equal(day, again[0]) and np.array_equal(night, again[1])
    assert day.shape == night.shape == (480, 640, 3)
    # the night is grey and the day is not; the two photos are not the same view
    sat = [cv2.cvtColor(p, cv2.COLOR_BGR2HSV)[..., 1].mean() for p in (day, night)]
    assert sat[1] < 0.05 * 255 < sat[0]
    assert np.abs(cv2.cvtColor(day, cv2.COLOR_BGR2GRAY).astype(int)
                  - cv2.cvtColor(night, cv2.COLOR_BGR2GRAY).astype(int)).mean() > 10
