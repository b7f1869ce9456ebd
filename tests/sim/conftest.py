from __future__ import annotations

import pytest

from perloc.sim.city import City, CityConfig


@pytest.fixture(scope="session")
def small_city() -> City:
    """A 2x2-block city: every capture, intersections of every kind, cheap to lay out."""
    return City(CityConfig(seed=11, blocks=(2, 2)))
