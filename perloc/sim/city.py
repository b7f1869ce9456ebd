"""A seeded synthetic city photographed like Street View.

A grid of blocks lined with buildings (facades of repeated modules, shopfronts
with signs, posters, side walls), streets with sidewalks, zebra crossings,
lane markings, lamp posts, traffic signs, trees and parked cars, under
several captures (dates) with their own illumination, car positions, posters
and season. Each capture re-drives the streets with panoramas every
``spacing`` metres along the centre lines (slightly offset from the other
captures), and some streets are not driven in every capture.

The hard cases of place recognition are there on purpose: the same chain
store, traffic signs and facade modules at far-apart places, identical zebra
crossings, vegetation, cars that move, posters that change, and query photos
taken from the sidewalk at times of day the database never saw.

Everything is deterministic in the seed; geometry and metadata are cheap and
built at once, images are rendered lazily (and cached by the caller).
"""

from __future__ import annotations

import base64
import hashlib
import math
import threading
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from functools import cached_property

import numpy as np

from perloc.collect.cutouts import CutoutPlan, View
from perloc.collect.depth import DepthModel, encode_depth_payload
from perloc.collect.panorama import zoom_sizes_13312, zoom_sizes_16384
from perloc.collect.streetview import HistoricalPano, Link, PanoMetadata
from perloc.sim import textures
from perloc.sim.camera import expose
from perloc.sim.render import (
    Lighting,
    Scene,
    Walls,
    Window,
    cut_window,
    render_panorama,
    render_window,
    sampled_window,
)

CAMERA_HEIGHT = 2.5
LAMP_HEAD = (5.6, 6.1)  # metres: bottom and top of a street lamp's head
FACADE_DESIGNS = 800  # distinct facades before designs recur (and the atlas stays < 2k tiles)
SIDE_DESIGNS = 200
GROUND_KINDS = 8  # road surfaces and sidewalk pavings
MAX_ZOOM = 3  # zoom levels served: 0..3


@dataclass(frozen=True)
class Capture:
    """One drive through the city: a date, a camera generation and the light of the day."""

    year: int
    month: int
    generation: int  # 13312 or 16384: the width of the camera's full-resolution image
    lighting: Lighting
    season: float  # 0 summer .. 1 bare trees
    skip_fraction: float  # share of streets not driven this time
    offset: tuple[float, float]  # metres the drive is shifted from the nominal positions

    @property
    def date(self) -> str:
        return f"{self.year:04d}-{self.month:02d}"


DEFAULT_CAPTURES = (
    Capture(2019, 6, 16384, Lighting(sun_azimuth=170, sun_elevation=60, ambient=0.5,
                                     diffuse=0.55, cloud_cover=0.25, cloud_seed=1),
            season=0.0, skip_fraction=0.0, offset=(0.0, 0.0)),
    Capture(2021, 10, 13312, Lighting(sun_azimuth=200, sun_elevation=25, ambient=0.85,
                                      diffuse=0.1, tint=(1.0, 0.97, 0.95), exposure=0.9,
                                      sky_top=(175, 170, 165), sky_horizon=(205, 205, 200),
                                      cloud_cover=0.85, cloud_seed=2),
            season=0.7, skip_fraction=0.15, offset=(0.9, -0.55)),
    Capture(2023, 4, 16384, Lighting(sun_azimuth=285, sun_elevation=9, ambient=0.45,
                                     diffuse=0.6, tint=(0.8, 0.92, 1.15), exposure=0.85,
                                     sky_top=(170, 120, 90), sky_horizon=(150, 190, 240),
                                     cloud_cover=0.4, cloud_seed=3),
            season=0.3, skip_fraction=0.1, offset=(-0.55, 0.85)),
)

NIGHT_LAMPS = 20.0  # shade under a lamp 5.4 m up: 20 / 5.4^2 = 0.69 of full daylight's

# Conditions the database never saw: the query photos are taken then.
QUERY_CONDITIONS = {
    # lit by the street lamps (pools of light, lamp heads and windows bright enough to clip)
    # and a little sky glow; the phone camera (perloc.sim.camera) exposes it
    "night": Lighting(sun_elevation=-10, ambient=0.03, diffuse=0.0, exposure=1.0,
                      sky_top=(14, 6, 3), sky_horizon=(40, 34, 30), cloud_cover=0.0,
                      glow=0.9, lamps=NIGHT_LAMPS),
    "morning": Lighting(sun_azimuth=95, sun_elevation=18, ambient=0.5, diffuse=0.5,
                        tint=(1.1, 1.0, 0.92), cloud_cover=0.5, cloud_seed=7),
    "dusk": Lighting(sun_azimuth=260, sun_elevation=3, ambient=0.35, diffuse=0.35,
                     tint=(0.85, 0.85, 1.1), exposure=0.8, sky_top=(120, 70, 60),
                     sky_horizon=(120, 150, 220), cloud_cover=0.3, cloud_seed=8, glow=0.4),
}


@dataclass(frozen=True)
class CityConfig:
    seed: int = 0
    blocks: tuple[int, int] = (3, 3)  # blocks west-east, south-north
    block_size: tuple[float, float] = (64.0, 48.0)  # metres between the sidewalks
    road: float = 10.0  # road width, kerb to kerb
    sidewalk: float = 3.0
    spacing: float = 12.0  # metres between panoramas along a street
    origin: tuple[float, float] = (50.0870, 14.4208)  # lat, lng of the south-west corner
    elevation: float = 235.0
    captures: tuple[Capture, ...] = DEFAULT_CAPTURES

    def to_json(self) -> dict:
        d = asdict(self)
        d["captures"] = [asdict(c) for c in self.captures]
        return d

    @classmethod
    def from_json(cls, d: dict) -> CityConfig:
        d = dict(d)
        caps = tuple(
            Capture(**{**c, "lighting": Lighting(**{k: tuple(v) if isinstance(v, list) else v
                                                     for k, v in c["lighting"].items()}),
                       "offset": tuple(c["offset"])})
            for c in d.pop("captures")
        )
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()},
                   captures=caps)


@dataclass
class PanoNode:
    """One panorama of one capture: where it is and what it links to."""

    pano_id: str
    capture: int
    x: float  # metres east of the origin
    y: float  # metres north
    heading: float
    street: tuple  # the street segment (or intersection) it lies on
    links: list[str] = field(default_factory=list)
    history: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class QuerySpec:
    """A query photo before it is rendered: where, which way, in which conditions."""

    name: str
    x: float
    y: float
    height: float
    lat: float
    lng: float
    yaw: float
    pitch: float
    roll: float
    fov: float
    condition: str
    date: str
    occluder: tuple[float, ...] | None  # x, y, facing x, y, top, width of a plate in front

    @property
    def occluded(self) -> bool:
        return self.occluder is not None


@dataclass
class QueryPhoto:
    name: str
    image: np.ndarray
    x: float
    y: float
    height: float
    lat: float
    lng: float
    yaw: float
    pitch: float
    roll: float
    fov: float
    condition: str
    date: str
    occluded: bool


def pano_id_for(seed: int, capture: int, key: tuple) -> str:
    """22 characters of the url-safe base64 alphabet, deterministic in the seed."""
    digest = hashlib.blake2b(repr((seed, capture, key)).encode(), digest_size=16).digest()
    return base64.urlsafe_b64encode(digest).decode()[:22]


def _bearing(dx: float, dy: float) -> float:
    return math.degrees(math.atan2(dx, dy)) % 360.0


class City:
    """The city of a :class:`CityConfig`: layout, panoramas, rendering, queries."""

    def __init__(self, config: CityConfig | None = None) -> None:
        self.config = config or CityConfig()
        c = self.config
        self.pitch_x = c.block_size[0] + c.road + 2 * c.sidewalk
        self.pitch_y = c.block_size[1] + c.road + 2 * c.sidewalk
        self._scenes: dict[object, Scene] = {}
        # the server renders from many threads: build shared state once
        self._scene_lock = threading.RLock()

    # --- geodesy ---------------------------------------------------------------

    @cached_property
    def _transformers(self):
        from pyproj import Transformer

        lat0, lng0 = self.config.origin
        local = f"+proj=aeqd +lat_0={lat0} +lon_0={lng0} +x_0=0 +y_0=0 +ellps=WGS84 +units=m"
        fwd = Transformer.from_crs(local, "EPSG:4326", always_xy=True)
        inv = Transformer.from_crs("EPSG:4326", local, always_xy=True)
        return fwd, inv

    def to_latlng(self, x, y):
        lng, lat = self._transformers[0].transform(x, y)
        return lat, lng

    def to_local(self, lat, lng):
        return self._transformers[1].transform(lng, lat)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of the street centre lines."""
        bx, by = self.config.blocks
        return 0.0, 0.0, bx * self.pitch_x, by * self.pitch_y

    # --- the street graph -----------------------------------------------------------

    def _segments(self) -> list[tuple]:
        """Street segments: ('v', i, j) runs from (i, j) to (i, j+1), ('h', i, j) to (i+1, j)."""
        bx, by = self.config.blocks
        segs = [("v", i, j) for i in range(bx + 1) for j in range(by)]
        segs += [("h", i, j) for j in range(by + 1) for i in range(bx)]
        return segs

    def _segment_ends(self, seg: tuple) -> tuple[tuple[int, int], tuple[int, int]]:
        kind, i, j = seg
        return ((i, j), (i, j + 1)) if kind == "v" else ((i, j), (i + 1, j))

    def _segment_frame(self, seg: tuple) -> tuple[float, float, float, float, float]:
        """Start (x0, y0), length and unit direction (ux, uy) of a street segment."""
        (i0, j0), (i1, j1) = self._segment_ends(seg)
        x0, y0 = i0 * self.pitch_x, j0 * self.pitch_y
        x1, y1 = i1 * self.pitch_x, j1 * self.pitch_y
        length = math.hypot(x1 - x0, y1 - y0)
        return x0, y0, length, (x1 - x0) / length, (y1 - y0) / length

    def streets(self) -> list[tuple[tuple[float, float], tuple[float, float]]]:
        """Centre line of every street segment, ((x0, y0), (x1, y1)) in local metres."""
        out = []
        for seg in self._segments():
            x0, y0, length, ux, uy = self._segment_frame(seg)
            out.append(((x0, y0), (x0 + length * ux, y0 + length * uy)))
        return out

    @cached_property
    def nodes(self) -> dict[str, PanoNode]:
        """Every panorama of every capture, with spatial and temporal links."""
        c = self.config
        nodes: dict[str, PanoNode] = {}
        # nominal place -> pano id per capture, for the temporal links
        by_place: dict[tuple, dict[int, str]] = {}
        for k, cap in enumerate(c.captures):
            rng = np.random.default_rng([c.seed, 1000 + k])
            driven = [s for s in self._segments() if k == 0 or rng.random() >= cap.skip_fraction]
            inter_ids: dict[tuple[int, int], str] = {}
            adjacency: dict[str, list[str]] = {}

            def add(key: tuple, x: float, y: float, heading: float, street: tuple,
                    rng=rng, cap=cap, k=k, adjacency=adjacency) -> str:
                pid = pano_id_for(c.seed, k, key)
                jx, jy = np.clip(rng.normal(0, 0.15, 2), -0.3, 0.3)
                nodes[pid] = PanoNode(pid, k, x + cap.offset[0] + jx, y + cap.offset[1] + jy,
                                      heading, street)
                by_place.setdefault(key, {})[k] = pid
                adjacency[pid] = []
                return pid

            for seg in driven:
                (i0, j0), (i1, j1) = self._segment_ends(seg)
                x0, y0 = i0 * self.pitch_x, j0 * self.pitch_y
                x1, y1 = i1 * self.pitch_x, j1 * self.pitch_y
                length = math.hypot(x1 - x0, y1 - y0)
                n = max(2, round(length / c.spacing))
                forward = rng.random() < 0.5  # the direction the car drove
                heading = _bearing(x1 - x0, y1 - y0) if forward else _bearing(x0 - x1, y0 - y1)
                chain = []
                for end in ((i0, j0), (i1, j1)):
                    if end not in inter_ids:
                        inter_ids[end] = add(("x", *end), end[0] * self.pitch_x,
                                             end[1] * self.pitch_y, heading, ("x", *end))
                for s in range(1, n):
                    f = s / n
                    chain.append(add(("s", *seg, s), x0 + f * (x1 - x0), y0 + f * (y1 - y0),
                                     heading, seg))
                chain = [inter_ids[(i0, j0)], *chain, inter_ids[(i1, j1)]]
                for a, b in zip(chain, chain[1:], strict=False):
                    adjacency[a].append(b)
                    adjacency[b].append(a)
            for pid, nbrs in adjacency.items():
                nodes[pid].links = sorted(set(nbrs), key=nbrs.index)
        for per_capture in by_place.values():
            for k, pid in per_capture.items():
                nodes[pid].history = [per_capture[o] for o in sorted(per_capture) if o != k]
        return nodes

    def metadata_sizes(self, pano_id: str) -> list[tuple[int, int]]:
        """(width, height) per zoom level 0..MAX_ZOOM of a panorama's camera generation."""
        cap = self.config.captures[self.nodes[pano_id].capture]
        gen = zoom_sizes_16384() if cap.generation == 16384 else zoom_sizes_13312()
        return [gen[z] for z in range(MAX_ZOOM + 1)]

    def latlng(self, pano_id: str) -> tuple[float, float]:
        node = self.nodes[pano_id]
        return self.to_latlng(node.x, node.y)

    def metadata(self, pano_id: str) -> PanoMetadata:
        """The panorama's metadata record as the service reports it."""
        node = self.nodes[pano_id]
        cap = self.config.captures[node.capture]
        lat, lng = self.latlng(pano_id)
        links = []
        for other in node.links:
            o = self.nodes[other]
            olat, olng = self.to_latlng(o.x, o.y)
            links.append(Link(other, round(_bearing(o.x - node.x, o.y - node.y), 4), olat, olng))
        history = []
        for other in node.history:
            o = self.nodes[other]
            ocap = self.config.captures[o.capture]
            olat, olng = self.to_latlng(o.x, o.y)
            history.append(HistoricalPano(other, ocap.year, ocap.month, olat, olng))
        return PanoMetadata(
            pano_id=pano_id, lat=lat, lng=lng, elevation=self.config.elevation,
            heading=node.heading, tilt=90.0, roll=0.0, year=cap.year, month=cap.month,
            image_sizes=self.metadata_sizes(pano_id), tile_size=(512, 512),
            links=links, history=history,
            depth_payload=encode_depth_payload(self.depth_model(pano_id)),
            copyright=f"© {cap.year} perloc synthetic city", source="launch", country="XX",
        )

    def nearest(self, lat: float, lng: float, radius: float,
                capture: int | None = None) -> str | None:
        """The panorama nearest to a position within ``radius`` metres (newest capture first)."""
        x, y = self.to_local(lat, lng)
        best, best_d = None, radius
        for pid, node in self.nodes.items():
            if capture is not None and node.capture != capture:
                continue
            d = math.hypot(node.x - x, node.y - y)
            if d <= best_d + 1e-9 and (best is None or d < best_d or (
                    d == best_d and node.capture > self.nodes[best].capture)):
                best, best_d = pid, d
        return best

    # --- the scene ----------------------------------------------------------------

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
                x_lo = bi * self.pitch_x + c.road / 2 + c.sidewalk
                x_hi = (bi + 1) * self.pitch_x - c.road / 2 - c.sidewalk
                y_lo = bj * self.pitch_y + c.road / 2 + c.sidewalk
                y_hi = (bj + 1) * self.pitch_y - c.road / 2 - c.sidewalk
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
        for seg in self._segments():
            x0, y0, length, ux, uy = self._segment_frame(seg)
            px, py = -uy, ux
            for side in (-1, 1):
                for s in np.arange(12.0, length - 10.0, 24.0):
                    cx = x0 + ux * s + px * side * kerb
                    cy = y0 + uy * s + py * side * kerb
                    rows += _post(cx, cy, 0.18, 6.0, tex["metal"])
                    rows += _plate(cx, cy, ux, uy, LAMP_HEAD[0], LAMP_HEAD[1], 0.9,
                                   tex["metal"])
            # a sign where the street meets the intersection, facing arriving traffic
            kind = int(rng.integers(3))
            sx = x0 + ux * (c.road / 2 + c.sidewalk + 1.0) + px * kerb
            sy = y0 + uy * (c.road / 2 + c.sidewalk + 1.0) + py * kerb
            rows += _post(sx, sy, 0.08, 2.0, tex["metal"])
            rows += _plate(sx, sy, -px, -py, 2.0, 2.7, 0.7, tex["signs"][kind])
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
        for seg in self._segments():
            x0, y0, length, ux, uy = self._segment_frame(seg)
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
            self._scenes[key] = Scene(walls, book.atlas(), self._ground(tex),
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

    def _ground(self, tex: dict):
        c = self.config
        half_road = c.road / 2
        box = c.road / 2 + c.sidewalk

        def ground(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
            dx = gx - np.round(gx / self.pitch_x) * self.pitch_x
            dy = gy - np.round(gy / self.pitch_y) * self.pitch_y
            adx, ady = np.abs(dx), np.abs(dy)
            on_v = adx < half_road  # on a south-north road
            on_h = ady < half_road
            bi = np.floor(gx / self.pitch_x).astype(np.int64) % 16
            bj = np.floor(gy / self.pitch_y).astype(np.int64) % 16
            ri = np.round(gx / self.pitch_x).astype(np.int64) % 16
            rj = np.round(gy / self.pitch_y).astype(np.int64) % 16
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

    # --- rendering ---------------------------------------------------------------

    def render(self, pano_id: str, zoom: int) -> np.ndarray:
        """The equirectangular image of a panorama at a zoom level (BGR uint8)."""
        node = self.nodes[pano_id]
        cap = self.config.captures[node.capture]
        width, height = self.metadata_sizes(pano_id)[zoom]
        scene = self.visible_scene(node.capture, node.x, node.y)
        image, _ = render_panorama(scene, (node.x, node.y, CAMERA_HEIGHT), node.heading,
                                   width, height, cap.lighting)
        return image

    def depth_model(self, pano_id: str) -> DepthModel:
        from perloc.sim.render import depth_model

        node = self.nodes[pano_id]
        scene = self.visible_scene(node.capture, node.x, node.y)
        return depth_model(scene, np.array([node.x, node.y, CAMERA_HEIGHT]), node.heading)

    def queries(self, n: int, size: tuple[int, int] = (640, 480),
                pano_width: int = 4096, stream: int = 5,
                prefix: str = "query") -> Iterator[QueryPhoto]:
        """``n`` query photos from the sidewalks at conditions the database never saw.

        A generator: each photo is rendered when it is asked for. Another ``stream`` gives
        other photos of the same city (tuning queries apart from the reported ones).
        """
        for spec in self.query_specs(n, stream, prefix):
            yield self.render_query(spec, size, pano_width)

    def query_specs(self, n: int, stream: int = 5, prefix: str = "query") -> list[QuerySpec]:
        """Where, which way and in which conditions the ``n`` query photos of ``stream`` are
        taken, without rendering them (:meth:`render_query` renders one)."""
        c = self.config
        rng = np.random.default_rng([c.seed, stream])
        segments = self._segments()
        conditions = list(QUERY_CONDITIONS)
        specs = []
        for q in range(n):
            seg = segments[int(rng.integers(len(segments)))]
            x0, y0, length, ux, uy = self._segment_frame(seg)
            s = float(rng.uniform(c.road / 2 + c.sidewalk, length - c.road / 2 - c.sidewalk))
            side = 1 if rng.random() < 0.5 else -1
            lateral = side * (c.road / 2 + float(rng.uniform(0.6, c.sidewalk - 0.4)))
            x = x0 + ux * s - uy * lateral
            y = y0 + uy * s + ux * lateral
            z = float(rng.uniform(1.5, 1.8))
            condition = conditions[q % len(conditions)]
            # look along the street or at the facades across it, as people do
            base = _bearing(ux, uy) + float(rng.choice([0.0, 180.0, 90.0, -90.0]))
            yaw = (base + float(rng.uniform(-35, 35))) % 360.0
            pitch, roll = float(rng.uniform(-4, 10)), float(rng.uniform(-3, 3))
            fov = float(rng.uniform(50, 70))
            occluder = None
            if rng.random() < 0.25:  # someone or something close in front of the camera
                d = float(rng.uniform(2.0, 4.0))
                off = math.radians(yaw + float(rng.uniform(-15, 15)))
                occluder = (x + d * math.sin(off), y + d * math.cos(off), -math.sin(off),
                            -math.cos(off), float(rng.uniform(1.6, 2.2)),
                            float(rng.uniform(0.6, 1.5)))
            lat, lng = self.to_latlng(x, y)
            specs.append(QuerySpec(f"{prefix}_{q:04d}", x, y, z, lat, lng, yaw, pitch, roll,
                                   fov, condition, "2025-01", occluder))
        return specs

    def render_query(self, spec: QuerySpec, size: tuple[int, int] = (640, 480),
                     pano_width: int = 4096) -> QueryPhoto:
        """The photo of one :class:`QuerySpec`: the light in front of the camera
        (:meth:`query_light`) taken by a phone camera (:func:`perloc.sim.camera.expose`:
        exposure, noise, shake, glare and JPEG, seeded by the photo)."""
        light = self.query_light(spec, size, pano_width)
        photo, _ = expose(light, spec.condition, [self.config.seed, 4000, *spec.name.encode()])
        return QueryPhoto(spec.name, photo, spec.x, spec.y, spec.height, spec.lat, spec.lng,
                          spec.yaw, spec.pitch, spec.roll, spec.fov, spec.condition,
                          spec.date, spec.occluder is not None)

    def query_light(self, spec: QuerySpec, size: tuple[int, int] = (640, 480),
                    pano_width: int = 4096) -> np.ndarray:
        """The rendered light (float32 display values, unclipped) a query photo is taken of."""
        scene = self.visible_scene(spec.condition, spec.x, spec.y)
        if spec.occluder is not None:
            ox, oy, fx, fy, top, width = spec.occluder
            extra = Walls.from_rows(_plate(ox, oy, fx, fy, 0.0, top, width,
                                           self._static[2]["tex"]["metal"]))
            scene = _with_walls(scene, extra)
        cam, light = (spec.x, spec.y, spec.height), QUERY_CONDITIONS[spec.condition]
        view = View(spec.yaw, spec.pitch, spec.fov, size[0], size[1], spec.roll)
        plan = CutoutPlan(pano_width, pano_width // 2)
        map_x, map_y = plan.sampling_maps(view, 0.0)
        # the photo is a cut of a panorama; only the part the cut reads is rendered (a
        # tenth of the rays of a 60-degree photo), which gives the same bytes
        window = sampled_window(map_x, map_y, pano_width, pano_width // 2)
        window = window or Window.full(pano_width, pano_width // 2)
        part = render_window(scene, cam, 0.0, pano_width, pano_width // 2, window, light,
                             light_values=True)
        if window.shape == (pano_width // 2, pano_width):
            return plan.cut_image(part, 0.0, view)
        return cut_window(part, window, map_x, map_y, pano_width)


def _with_walls(scene: Scene, extra: Walls) -> Scene:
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


def _plate(cx: float, cy: float, fx: float, fy: float, z0: float, z1: float, width: float,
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
