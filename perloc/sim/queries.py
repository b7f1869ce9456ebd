"""A synthetic city's query photos: where, which way and in which conditions people take
them (:class:`QuerySpec`), and the photo of one through a phone camera."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np

from perloc.collect.cutouts import CutoutPlan, View
from perloc.photo.camera import expose
from perloc.sim.config import QUERY_CONDITIONS
from perloc.sim.plan import StreetPlan, bearing
from perloc.sim.render import Walls, Window, cut_window, render_window, sampled_window
from perloc.sim.scenery import Scenery, plate, with_walls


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


class QueryPhotos:
    """The query photos of a city (its plan and scenery)."""

    def __init__(self, plan: StreetPlan, scenery: Scenery) -> None:
        self.plan, self.scenery = plan, scenery
        self.config = plan.config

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
        segments = self.plan.segments()
        conditions = list(QUERY_CONDITIONS)
        specs = []
        for q in range(n):
            seg = segments[int(rng.integers(len(segments)))]
            x0, y0, length, ux, uy = self.plan.segment_frame(seg)
            s = float(rng.uniform(c.road / 2 + c.sidewalk, length - c.road / 2 - c.sidewalk))
            side = 1 if rng.random() < 0.5 else -1
            lateral = side * (c.road / 2 + float(rng.uniform(0.6, c.sidewalk - 0.4)))
            x = x0 + ux * s - uy * lateral
            y = y0 + uy * s + ux * lateral
            z = float(rng.uniform(1.5, 1.8))
            condition = conditions[q % len(conditions)]
            # look along the street or at the facades across it, as people do
            base = bearing(ux, uy) + float(rng.choice([0.0, 180.0, 90.0, -90.0]))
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
            lat, lng = self.plan.to_latlng(x, y)
            specs.append(QuerySpec(f"{prefix}_{q:04d}", x, y, z, lat, lng, yaw, pitch, roll,
                                   fov, condition, "2025-01", occluder))
        return specs

    def render_query(self, spec: QuerySpec, size: tuple[int, int] = (640, 480),
                     pano_width: int = 4096) -> QueryPhoto:
        """The photo of one :class:`QuerySpec`: the light in front of the camera
        (:meth:`query_light`) taken by a phone camera (:func:`perloc.photo.camera.expose`:
        exposure, noise, shake, glare and JPEG, seeded by the photo)."""
        light = self.query_light(spec, size, pano_width)
        photo, _ = expose(light, spec.condition, [self.config.seed, 4000, *spec.name.encode()])
        return QueryPhoto(spec.name, photo, spec.x, spec.y, spec.height, spec.lat, spec.lng,
                          spec.yaw, spec.pitch, spec.roll, spec.fov, spec.condition,
                          spec.date, spec.occluder is not None)

    def day_night_pair(self, spec: QuerySpec, size: tuple[int, int] = (640, 480)
                       ) -> tuple[np.ndarray, np.ndarray]:
        """The photos of a day/night pair of one place (``perloc.evaluate.night``): ``spec``
        at "night" without its occluder, and at "morning" from another walk past it, 0.5-1.5 m
        to either side, up to 1 m along and the yaw within 5 degrees, as Gardens Point's day and
        night walks are (their right pairs' inliers move a median 13% of the width, these 10%:
        docs/night.md). Both through the phone camera, seeded by the photo's name."""
        rng = np.random.default_rng([self.config.seed, 4001, *spec.name.encode()])
        side = float(rng.uniform(0.5, 1.5)) * float(rng.choice([-1.0, 1.0]))
        along = float(rng.uniform(-1.0, 1.0))
        forward = math.radians(spec.yaw)  # compass yaw: forward is (sin, cos)
        fx, fy = math.sin(forward), math.cos(forward)
        night = replace(spec, condition="night", occluder=None)
        day = replace(night, condition="morning", x=spec.x + along * fx + side * fy,
                      y=spec.y + along * fy - side * fx,
                      yaw=(spec.yaw + float(rng.uniform(-5.0, 5.0))) % 360.0)
        key = [self.config.seed, 4000, *spec.name.encode()]
        return tuple(expose(self.query_light(s, size), s.condition, key)[0] for s in (day, night))

    def query_light(self, spec: QuerySpec, size: tuple[int, int] = (640, 480),
                    pano_width: int = 4096) -> np.ndarray:
        """The rendered light (float32 display values, unclipped) a query photo is taken of."""
        scene = self.scenery.visible_scene(spec.condition, spec.x, spec.y)
        if spec.occluder is not None:
            ox, oy, fx, fy, top, width = spec.occluder
            extra = Walls.from_rows(plate(ox, oy, fx, fy, 0.0, top, width,
                                           self.scenery.texture["metal"]))
            scene = with_walls(scene, extra)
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
