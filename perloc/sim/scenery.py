"""A synthetic city's scenery: buildings with their own facades, street furniture, what
changes between captures (cars, posters, foliage), the ground, the lamps at night; one
:class:`Scene` per capture or query condition, built once (the server renders from many
threads)."""

from __future__ import annotations

import math
import threading
from functools import cached_property

import numpy as np

from perloc.sim import textures
from perloc.sim.config import FACADE_DESIGNS, GROUND_KINDS, LAMP_HEAD, SIDE_DESIGNS, CityConfig
from perloc.sim.plan import StreetPlan
from perloc.sim.render import Scene, Walls


class Scenery:
    """The scenes of a :class:`StreetPlan`'s city."""

    def __init__(self, plan: StreetPlan) -> None:
        self.plan = plan
        self.config = plan.config
        self._scenes: dict[object, Scene] = {}
        self._scene_lock = threading.RLock()

    @property
    def texture(self) -> dict:
        """Named texture indices of the shared book (e.g. ``"metal"``)."""
        return self._static[2]["tex"]

    @cached_property
    def _static(self) -> tuple[list[tuple], textures.TextureBook, dict]:
        """Walls that every capture shares, the texture book, and named texture indices."""
        c = self.config
        rng = np.random.default_rng([c.seed, 7])
        book = textures.TextureBook()
        # streets are paved differently (repairs, slabs, bricks, cobbles), one surface per
        # street segment and per block's sidewalk
        asphalts = [book.add(textures.asphalt(rng, patches=k % 4)) for k in range(GROUND_KINDS)]
        sidewalks = [book.add(textures.sidewalk(rng, pattern=k % 4))
                     for k in range(GROUND_KINDS)]
        tex = {
            "asphalt": asphalts[0],
            "asphalts": asphalts,
            "sidewalks": sidewalks,
            "paving": rng.integers(0, GROUND_KINDS, (3, 16, 16)),  # v road, h road, sidewalk
            "zebra_x": book.add(_zebra(rng, along_u=True)),
            "zebra_y": book.add(_zebra(rng, along_u=False)),
            "marking": book.add(textures.marking(rng)),
            "metal": book.add(textures.metal(rng)),
            "bark": book.add(textures.bark(rng)),
            "signs": [book.add(textures.traffic_sign(k)) for k in range(3)],
        }
        # every building its own facade up to FACADE_DESIGNS (then designs recur, as they do
        # in real cities); the blank side walls are seen at grazing angles and share less
        modules: list[int] = []
        sides: list[int] = []
        n_blocks = c.blocks[0] * c.blocks[1]
        shops = [book.add(textures.shopfront(rng)) for _ in range(min(200, 40 + 14 * n_blocks))]
        chain_colour = np.array([40.0, 140.0, 20.0])
        chain = book.add(textures.logo_shopfront(chain_colour, "GREENMART", seed=c.seed + 99))
        tex["chain"] = chain
        rows: list[tuple] = []
        depth = 12.0
        # a ring of blocks outside the outer streets, so that the city has no empty edge
        for bi in range(-1, c.blocks[0] + 1):
            for bj in range(-1, c.blocks[1] + 1):
                x_lo = bi * self.plan.pitch_x + c.road / 2 + c.sidewalk
                x_hi = (bi + 1) * self.plan.pitch_x - c.road / 2 - c.sidewalk
                y_lo = bj * self.plan.pitch_y + c.road / 2 + c.sidewalk
                y_hi = (bj + 1) * self.plan.pitch_y - c.road / 2 - c.sidewalk
                # edges as (start, end) so that u runs left to right seen from the street
                edges = [((x_lo, y_lo), (x_hi, y_lo)), ((x_hi, y_hi), (x_lo, y_hi)),
                         ((x_lo, y_hi - depth), (x_lo, y_lo + depth)),
                         ((x_hi, y_lo + depth), (x_hi, y_hi - depth))]
                for (ax, ay), (bx_, by_) in edges:
                    length = math.hypot(bx_ - ax, by_ - ay)
                    ux, uy = (bx_ - ax) / length, (by_ - ay) / length
                    nx, ny = -uy, ux  # inwards (into the block)
                    pos = 0.0
                    while pos < length - 1e-6:
                        f = float(rng.uniform(8, 20))
                        if length - pos - f < 6:
                            f = length - pos
                        h = float(rng.uniform(8, 26))
                        p0 = (ax + ux * pos, ay + uy * pos)
                        p1 = (ax + ux * (pos + f), ay + uy * (pos + f))
                        pick = int(rng.integers(len(shops)))
                        shop = chain if rng.random() < 0.06 else shops[pick]
                        if len(modules) < FACADE_DESIGNS:
                            modules.append(book.add(textures.facade(rng)))
                            module = modules[-1]
                        else:
                            module = modules[int(rng.integers(len(modules)))]
                        if not sides or (len(sides) < SIDE_DESIGNS and rng.random() < 0.25):
                            sides.append(book.add(textures.facade(rng, bays=1, storeys=1)))
                        n_shop = max(1, round(f / 7))
                        rows.append((*p0, *p1, 0.0, 4.0, shop, f / n_shop, 4.0, 0.0, 1.0))
                        # a module is two bays by two storeys
                        rows.append((*p0, *p1, 4.0, h, module, 2 * float(rng.uniform(2.8, 4.0)),
                                     2 * float(rng.uniform(3.0, 3.5)),
                                     float(rng.uniform(0, 3)), float(rng.uniform(0.85, 1.1))))
                        side = sides[int(rng.integers(len(sides)))]
                        for end in (p0, p1):
                            back = (end[0] + nx * depth, end[1] + ny * depth)
                            rows.append((*end, *back, 0.0, h, side, 3.5, 3.2, 0.0, 0.9))
                        pos += f
        rows += self._street_furniture(rng, tex)
        return rows, book, {"tex": tex, "shops": shops}

    def _street_furniture(self, rng: np.random.Generator, tex: dict) -> list[tuple]:
        """Lamp posts along the sidewalks and traffic signs at intersections (confusers)."""
        c = self.config
        rows: list[tuple] = []
        kerb = c.road / 2 + 0.5
        for seg in self.plan.segments():
            x0, y0, length, ux, uy = self.plan.segment_frame(seg)
            px, py = -uy, ux
            for side in (-1, 1):
                for s in np.arange(12.0, length - 10.0, 24.0):
                    cx = x0 + ux * s + px * side * kerb
                    cy = y0 + uy * s + py * side * kerb
                    rows += _post(cx, cy, 0.18, 6.0, tex["metal"])
                    rows += plate(cx, cy, ux, uy, LAMP_HEAD[0], LAMP_HEAD[1], 0.9,
                                   tex["metal"])
            # a sign where the street meets the intersection, facing arriving traffic
            kind = int(rng.integers(3))
            sx = x0 + ux * (c.road / 2 + c.sidewalk + 1.0) + px * kerb
            sy = y0 + uy * (c.road / 2 + c.sidewalk + 1.0) + py * kerb
            rows += _post(sx, sy, 0.08, 2.0, tex["metal"])
            rows += plate(sx, sy, -px, -py, 2.0, 2.7, 0.7, tex["signs"][kind])
        return rows

    def _capture_walls(self, key: object, rng: np.random.Generator, season: float,
                       book: textures.TextureBook) -> list[tuple]:
        """What changes between captures: cars, posters, foliage."""
        c = self.config
        rows: list[tuple] = []
        foliage = book.add(textures.foliage(rng, season))
        posters = [book.add(textures.poster(rng)) for _ in range(12)]
        cars = [book.add(textures.car(rng)) for _ in range(8)]
        tree_rng = np.random.default_rng([c.seed, 11])  # trees stand still
        for seg in self.plan.segments():
            x0, y0, length, ux, uy = self.plan.segment_frame(seg)
            px, py = -uy, ux
            margin = c.road / 2 + c.sidewalk + 4
            if tree_rng.random() < 0.4:
                for s in np.arange(margin + 2, length - margin, 9.0):
                    side = 1 if tree_rng.random() < 0.5 else -1
                    cx = x0 + ux * s + px * side * (c.road / 2 + 1.3)
                    cy = y0 + uy * s + py * side * (c.road / 2 + 1.3)
                    rows += _post(cx, cy, 0.35, 2.8, self._static[2]["tex"]["bark"])
                    rows += _post(cx, cy, 3.2, 7.0, foliage, z0=2.4, repeat=2.0)
            for side in (-1, 1):
                s = margin + float(rng.uniform(0, 6))
                while s < length - margin - 4.5:
                    if rng.random() < 0.55:
                        cx = x0 + ux * (s + 2.1) + px * side * (c.road / 2 - 1.1)
                        cy = y0 + uy * (s + 2.1) + py * side * (c.road / 2 - 1.1)
                        rows += _box(cx, cy, ux, uy, 4.2, 1.8, 1.5,
                                     cars[int(rng.integers(len(cars)))])
                    s += float(rng.uniform(5.5, 9.0))
        for row in self._static[0]:
            # posters on the lower part of some facades
            if row[4] == 0.0 and row[5] == 4.0 and rng.random() < 0.25:
                x0, y0, x1, y1 = row[:4]
                length = math.hypot(x1 - x0, y1 - y0)
                if length < 4:
                    continue
                ux, uy = (x1 - x0) / length, (y1 - y0) / length
                s = float(rng.uniform(0.5, length - 2.0))
                nx, ny = uy, -ux  # towards the street
                ax, ay = x0 + ux * s + nx * 0.04, y0 + uy * s + ny * 0.04
                rows.append((ax, ay, ax + ux * 1.3, ay + uy * 1.3, 0.5, 2.4,
                             posters[int(rng.integers(len(posters)))], 1.3, 1.9, 0.0, 1.0))
        return rows

    def scene(self, key: int | str) -> Scene:
        """The scene of capture ``key`` (an index) or of a query condition (a name)."""
        with self._scene_lock:
            return self._scene(key)

    def _scene(self, key: int | str) -> Scene:
        if key not in self._scenes:
            rows, book, _ = self._static
            if isinstance(key, int):
                cap = self.config.captures[key]
                rng = np.random.default_rng([self.config.seed, 2000 + key])
                season = cap.season
            else:
                rng = np.random.default_rng([self.config.seed, 3000 + sum(map(ord, key))])
                season = 0.5
            # each scene adds its textures to its own copy of the static book: with a shared
            # one the atlas (and so the rendered pixels) would depend on which scene a
            # multi-threaded server happened to build first
            book = book.copy()
            extra = self._capture_walls(key, rng, season, book)
            tex = self._static[2]["tex"]
            walls, lamps = Walls.from_rows(rows + extra), None
            if not isinstance(key, int):
                # after dark the lamps shine: their heads glow and light what is near them
                # (the database's captures are by day and do not change)
                walls, lamps = self._lit_lamps(walls, book)
            self._scenes[key] = Scene(walls, book.atlas(), ground_of(self.config, self.plan, tex),
                                      emission=book.emission(), lamps=lamps)
        return self._scenes[key]

    def _lit_lamps(self, walls: Walls, book: textures.TextureBook) -> tuple[Walls, np.ndarray]:
        """The walls with the lamp heads' texture glowing, and the lamps' light centres."""
        heads = np.nonzero((walls.z0 == LAMP_HEAD[0]) & (walls.z1 == LAMP_HEAD[1])
                           & (walls.texture == self._static[2]["tex"]["metal"]))[0]
        size = self._static[1].atlas().shape[1] // textures.ATLAS_COLUMNS
        glass = np.full((size, size, 3), 235, np.uint8)
        lit = book.add((glass, np.full((size, size), 255, np.uint8)))
        texture = walls.texture.copy()
        texture[heads] = lit
        walls = Walls(*[texture if f == "texture" else getattr(walls, f)
                        for f in walls.__dataclass_fields__])
        centres = np.stack([(walls.x0[heads] + walls.x1[heads]) / 2,
                            (walls.y0[heads] + walls.y1[heads]) / 2,
                            np.full(len(heads), LAMP_HEAD[0] - 0.2)], -1)
        return walls, centres

    def visible_scene(self, key: int | str, x: float, y: float, radius: float = 160.0) -> Scene:
        """The scene cut down to walls within ``radius`` metres of (x, y)."""
        full = self.scene(key)
        w = full.walls
        # distance from the point to each wall's bottom segment
        ex, ey = w.x1 - w.x0, w.y1 - w.y0
        t = np.clip(((x - w.x0) * ex + (y - w.y0) * ey) / np.maximum(ex * ex + ey * ey, 1e-12),
                    0, 1)
        d = np.hypot(w.x0 + t * ex - x, w.y0 + t * ey - y)
        keep = np.nonzero(d < radius)[0]
        sub = Scene.__new__(Scene)
        sub.__dict__.update(full.__dict__)
        sub.walls = w.subset(keep)
        if full.lamps is not None:  # lamps farther than 60 m add under 1% of a near one
            near = np.hypot(full.lamps[:, 0] - x, full.lamps[:, 1] - y) < 60.0
            sub.lamps = full.lamps[near]
        return sub


def with_walls(scene: Scene, extra: Walls) -> Scene:
    sub = Scene.__new__(Scene)
    sub.__dict__.update(scene.__dict__)
    sub.walls = scene.walls.concat(extra)
    return sub


def _zebra(rng: np.random.Generator, along_u: bool) -> np.ndarray:
    img = textures.asphalt(rng)
    size = img.shape[0]
    stripe = size // 4  # 0.5 m stripes with a 2 m ground repeat
    for k in range(0, size, 2 * stripe):
        if along_u:
            img[:, k:k + stripe] = 225
        else:
            img[k:k + stripe, :] = 225
    return img


def _post(cx: float, cy: float, width: float, z1: float, texture: int, z0: float = 0.0,
          repeat: float = 1.0) -> list[tuple]:
    """Two crossing vertical rectangles: a pole, a trunk or a tree crown from any side."""
    h = width / 2
    return [(cx - h, cy, cx + h, cy, z0, z1, texture, repeat, repeat, 0.0, 1.0),
            (cx, cy - h, cx, cy + h, z0, z1, texture, repeat, repeat, 0.0, 1.0)]


def plate(cx: float, cy: float, fx: float, fy: float, z0: float, z1: float, width: float,
           texture: int) -> list[tuple]:
    """A flat plate centred at (cx, cy) facing direction (fx, fy), e.g. a sign."""
    rx, ry = fy, -fx  # the viewer's right when looking at the plate's face
    h = width / 2
    return [(cx - rx * h, cy - ry * h, cx + rx * h, cy + ry * h, z0, z1, texture, width,
             z1 - z0, 0.0, 1.0)]


def _box(cx: float, cy: float, ux: float, uy: float, length: float, width: float,
         height: float, texture: int) -> list[tuple]:
    """Four sides of a box (a parked car) along direction (ux, uy)."""
    px, py = -uy, ux
    hl, hw = length / 2, width / 2
    corners = [(cx + ux * a * hl + px * b * hw, cy + uy * a * hl + py * b * hw)
               for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    rows = []
    for k in range(4):
        (ax, ay), (bx, by) = corners[k], corners[(k + 1) % 4]
        span = math.hypot(bx - ax, by - ay)
        rows.append((ax, ay, bx, by, 0.0, height, texture, span, height, 0.0, 1.0))
    return rows


def ground_of(c: CityConfig, plan: StreetPlan, tex: dict):
    """The ground's texture at ground points: roads, sidewalks, crossings, markings."""
    half_road = c.road / 2
    box = c.road / 2 + c.sidewalk

    def ground(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        qx, qy = gx / plan.pitch_x, gy / plan.pitch_y  # in blocks (each quotient once)
        nearest_x, nearest_y = np.round(qx), np.round(qy)
        dx = gx - nearest_x * plan.pitch_x
        dy = gy - nearest_y * plan.pitch_y
        adx, ady = np.abs(dx), np.abs(dy)
        on_v = adx < half_road  # on a south-north road
        on_h = ady < half_road
        bi = np.floor(qx).astype(np.int64) % 16
        bj = np.floor(qy).astype(np.int64) % 16
        ri = nearest_x.astype(np.int64) % 16
        rj = nearest_y.astype(np.int64) % 16
        paving = tex["paving"]
        out = np.asarray(tex["sidewalks"])[paving[2, bi, bj]]
        out = np.where(on_h, np.asarray(tex["asphalts"])[paving[1, bi, rj]], out)
        out = np.where(on_v, np.asarray(tex["asphalts"])[paving[0, ri, bj]], out)
        out[on_v & (ady > box + 0.5) & (ady < box + 3.5)] = tex["zebra_x"]
        out[on_h & (adx > box + 0.5) & (adx < box + 3.5)] = tex["zebra_y"]
        dash_v = on_v & (adx < 0.08) & (ady > box + 4) & ((gy % 6.0) < 3.0)
        dash_h = on_h & (ady < 0.08) & (adx > box + 4) & ((gx % 6.0) < 3.0)
        out[dash_v | dash_h] = tex["marking"]
        return out

    return ground
