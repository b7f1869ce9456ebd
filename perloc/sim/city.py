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

import math
from collections.abc import Iterator

import numpy as np

from perloc.collect.depth import DepthModel, encode_depth_payload
from perloc.collect.panorama import zoom_sizes_13312, zoom_sizes_16384
from perloc.collect.streetview import HistoricalPano, Link, PanoMetadata
from perloc.sim.config import (
    CAMERA_HEIGHT,
    DEFAULT_CAPTURES,
    MAX_ZOOM,
    QUERY_CONDITIONS,
    Capture,
    CityConfig,
)
from perloc.sim.plan import PanoNode, StreetPlan, bearing, pano_id_for
from perloc.sim.queries import QueryPhoto, QueryPhotos, QuerySpec
from perloc.sim.render import Scene, Window, depth_model, render_window
from perloc.sim.scenery import Scenery

__all__ = ["CAMERA_HEIGHT", "DEFAULT_CAPTURES", "MAX_ZOOM", "QUERY_CONDITIONS", "Capture", "City",
           "CityConfig", "PanoNode", "QueryPhoto", "QuerySpec", "pano_id_for"]


class City:
    """The city of a :class:`CityConfig` as the Street View service shows it: its plan
    (:mod:`perloc.sim.plan`), scenery (:mod:`perloc.sim.scenery`) and query photos
    (:mod:`perloc.sim.queries`), and the panoramas' metadata records and images."""

    def __init__(self, config: CityConfig | None = None) -> None:
        self.config = config or CityConfig()
        self.plan = StreetPlan(self.config)
        self.scenery = Scenery(self.plan)
        self.photos = QueryPhotos(self.plan, self.scenery)
        self.pitch_x, self.pitch_y = self.plan.pitch_x, self.plan.pitch_y

    # --- the plan and the scenery, as a city's users ask for them -----------------------

    @property
    def nodes(self) -> dict[str, PanoNode]:
        return self.plan.nodes

    @property
    def extent(self) -> tuple[float, float, float, float]:
        return self.plan.extent

    def to_latlng(self, x, y):
        return self.plan.to_latlng(x, y)

    def to_local(self, lat, lng):
        return self.plan.to_local(lat, lng)

    def streets(self) -> list[tuple[tuple[float, float], tuple[float, float]]]:
        return self.plan.streets()

    def scene(self, key: int | str) -> Scene:
        return self.scenery.scene(key)

    def visible_scene(self, key: int | str, x: float, y: float, radius: float = 160.0) -> Scene:
        return self.scenery.visible_scene(key, x, y, radius)

    def queries(self, n: int, size: tuple[int, int] = (640, 480), pano_width: int = 4096,
                stream: int = 5, prefix: str = "query") -> Iterator[QueryPhoto]:
        return self.photos.queries(n, size, pano_width, stream, prefix)

    def query_specs(self, n: int, stream: int = 5, prefix: str = "query") -> list[QuerySpec]:
        return self.photos.query_specs(n, stream, prefix)

    def render_query(self, spec: QuerySpec, size: tuple[int, int] = (640, 480),
                     pano_width: int = 4096) -> QueryPhoto:
        return self.photos.render_query(spec, size, pano_width)

    def query_light(self, spec: QuerySpec, size: tuple[int, int] = (640, 480),
                    pano_width: int = 4096) -> np.ndarray:
        return self.photos.query_light(spec, size, pano_width)

    def day_night_pair(self, spec: QuerySpec, size: tuple[int, int] = (640, 480)
                       ) -> tuple[np.ndarray, np.ndarray]:
        return self.photos.day_night_pair(spec, size)

    # --- the Street View records ----------------------------------------------------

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
            links.append(Link(other, round(bearing(o.x - node.x, o.y - node.y), 4), olat, olng))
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

    def render(self, pano_id: str, zoom: int) -> np.ndarray:
        """The equirectangular image of a panorama at a zoom level (BGR uint8)."""
        node = self.nodes[pano_id]
        cap = self.config.captures[node.capture]
        width, height = self.metadata_sizes(pano_id)[zoom]
        scene = self.visible_scene(node.capture, node.x, node.y)
        # the image alone: the depth model is served with the metadata (depth_model)
        return render_window(scene, (node.x, node.y, CAMERA_HEIGHT), node.heading, width,
                             height, Window.full(width, height), cap.lighting)

    def depth_model(self, pano_id: str) -> DepthModel:
        node = self.nodes[pano_id]
        scene = self.visible_scene(node.capture, node.x, node.y)
        return depth_model(scene, np.array([node.x, node.y, CAMERA_HEIGHT]), node.heading)
