"""A synthetic city's plan: the local metric frame and its geodesy, the street grid, and
the panoramas every capture drives along it (with their spatial and temporal links)."""

from __future__ import annotations

import base64
import hashlib
import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from pyproj import Transformer

from perloc.sim.config import CityConfig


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


def pano_id_for(seed: int, capture: int, key: tuple) -> str:
    """22 characters of the url-safe base64 alphabet, deterministic in the seed."""
    digest = hashlib.blake2b(repr((seed, capture, key)).encode(), digest_size=16).digest()
    return base64.urlsafe_b64encode(digest).decode()[:22]


def bearing(dx: float, dy: float) -> float:
    return math.degrees(math.atan2(dx, dy)) % 360.0


class StreetPlan:
    """Where the streets and panoramas of a :class:`CityConfig` are."""

    def __init__(self, config: CityConfig) -> None:
        self.config = c = config
        self.pitch_x = c.block_size[0] + c.road + 2 * c.sidewalk
        self.pitch_y = c.block_size[1] + c.road + 2 * c.sidewalk

    @cached_property
    def _transformers(self):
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

    def segments(self) -> list[tuple]:
        """Street segments: ('v', i, j) runs from (i, j) to (i, j+1), ('h', i, j) to (i+1, j)."""
        bx, by = self.config.blocks
        segs = [("v", i, j) for i in range(bx + 1) for j in range(by)]
        segs += [("h", i, j) for j in range(by + 1) for i in range(bx)]
        return segs

    def segment_ends(self, seg: tuple) -> tuple[tuple[int, int], tuple[int, int]]:
        kind, i, j = seg
        return ((i, j), (i, j + 1)) if kind == "v" else ((i, j), (i + 1, j))

    def segment_frame(self, seg: tuple) -> tuple[float, float, float, float, float]:
        """Start (x0, y0), length and unit direction (ux, uy) of a street segment."""
        (i0, j0), (i1, j1) = self.segment_ends(seg)
        x0, y0 = i0 * self.pitch_x, j0 * self.pitch_y
        x1, y1 = i1 * self.pitch_x, j1 * self.pitch_y
        length = math.hypot(x1 - x0, y1 - y0)
        return x0, y0, length, (x1 - x0) / length, (y1 - y0) / length

    def streets(self) -> list[tuple[tuple[float, float], tuple[float, float]]]:
        """Centre line of every street segment, ((x0, y0), (x1, y1)) in local metres."""
        out = []
        for seg in self.segments():
            x0, y0, length, ux, uy = self.segment_frame(seg)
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
            driven = [s for s in self.segments() if k == 0 or rng.random() >= cap.skip_fraction]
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
                (i0, j0), (i1, j1) = self.segment_ends(seg)
                x0, y0 = i0 * self.pitch_x, j0 * self.pitch_y
                x1, y1 = i1 * self.pitch_x, j1 * self.pitch_y
                length = math.hypot(x1 - x0, y1 - y0)
                n = max(2, round(length / c.spacing))
                forward = rng.random() < 0.5  # the direction the car drove
                heading = bearing(x1 - x0, y1 - y0) if forward else bearing(x0 - x1, y0 - y1)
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
