"""A synthetic city's settings: its captures (dates and light), the conditions of its query
photos, and the sizes everything is built with."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from perloc.sim.render import Lighting

CAMERA_HEIGHT = 2.5
LAMP_HEAD = (5.6, 6.1)  # metres: bottom and top of a street lamp's head
FACADE_DESIGNS = 800  # distinct facades before designs recur (and the atlas stays < 2k tiles)
SIDE_DESIGNS = 200
GROUND_KINDS = 8  # road surfaces and sidewalk pavings
MAX_ZOOM = 3  # zoom levels served: 0..3
# photos of places a city does not have come from the city of its seed plus this (the
# benchmark's test cities and perloc scale's)
UNKNOWN_SEED_OFFSET = 1000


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
    # and a little sky glow; the phone camera (perloc.photo.camera) exposes it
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
