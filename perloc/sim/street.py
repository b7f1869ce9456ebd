"""A single straight street with buildings on both sides: the smallest scene.

Used by tests that need a panorama with a known depth model; the city
(:mod:`perloc.sim.city`) is built from the same parts.
"""

from __future__ import annotations

import numpy as np

from perloc.sim import textures
from perloc.sim.render import Scene, Walls


def street_scene(seed: int = 0, length: float = 120.0, road: float = 10.0,
                 sidewalk: float = 3.0) -> Scene:
    """A north-south street centred on x = 0, from y = -length/2 to length/2.

    The facades stand at x = +-(road / 2 + sidewalk).
    """
    rng = np.random.default_rng(seed)
    book = textures.TextureBook()
    road_tex, walk_tex = book.add(textures.asphalt(rng)), book.add(textures.sidewalk(rng))
    rows = []
    half = road / 2 + sidewalk
    for side in (-1, 1):
        y = -length / 2
        while y < length / 2:
            frontage = float(rng.uniform(8, 18))
            height = float(rng.uniform(9, 24))
            x = side * half
            y0, y1 = (y, y + frontage) if side < 0 else (y + frontage, y)
            shop = book.add(textures.shopfront(rng))
            module = book.add(textures.facade(rng))
            bay = float(rng.uniform(2.8, 4.0))
            rows.append((x, y0, x, y1, 0.0, 4.0, shop, frontage, 4.0, 0.0, 1.0))
            rows.append((x, y0, x, y1, 4.0, height, module, bay, 3.2, 0.0, 1.0))
            y += frontage

    def ground(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        return np.where(np.abs(gx) < road / 2, road_tex, walk_tex)

    return Scene(walls=Walls.from_rows(rows), atlas=book.atlas(), ground=ground,
                 emission=book.emission())
