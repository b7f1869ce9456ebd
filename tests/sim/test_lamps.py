"""The night's street lamps in the simulator's scenes."""

from __future__ import annotations

import numpy as np

from perloc.sim.render import _lamp_light


def test_street_lamps_make_pools_of_light():
    lamps = np.array([[0.0, 0.0, 5.4], [24.0, 0.0, 5.4]])
    points = np.array([[0.0, 0.0, 0.0], [12.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    up = np.array([[0, 0, 1.0], [0, 0, 1.0], [0, 0, -1.0]])  # the last faces away
    under, between, away = _lamp_light(lamps, points, up, 20.0)
    assert under > 4 * between > 0 and away == 0
    assert abs(under - 20.0 / 5.4**2) < 0.05  # dominated by its own lamp


def test_night_scenes_have_lit_lamps_and_the_database_captures_none(small_city):
    night = small_city.scene("night")
    assert night.lamps is not None and len(night.lamps) > 4
    assert small_city.scene(0).lamps is None
    spec = small_city.query_specs(3)[0]
    near = small_city.visible_scene("night", spec.x, spec.y)
    assert 0 < len(near.lamps) <= len(night.lamps)
