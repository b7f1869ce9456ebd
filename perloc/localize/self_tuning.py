"""Tuning photos cut from the dataset's own panoramas: a confidence map with no labelled photos.

``perloc fit-confidence MODEL`` without a CSV. A confidence map needs photos whose true
position is known; a person building perloc for their own city has none, but the crawl
holds thousands of panoramas whose positions are known. Each tuning photo is a random
view from a random panorama (so of a random capture date too), taken 2-8 m off its centre
(each pixel's ray cast on the panorama's piecewise-planar depth model and coloured from the
panorama, so that facades move as they do between two real photos), made to look
less like a database view: a random yaw, pitch, roll, field of view, aspect and size, an
exposure and colour change, for some photos the phone camera's low light
(:mod:`perloc.photo.camera`: metering, Poisson-Gaussian noise, shake, glare; applied to the
daytime panorama, so the scene keeps its daylight, only the camera's night is modelled),
for some a flat occluder (a passing van, a person), and a JPEG at a phone's quality.

It is localized with every view of its own panorama left out of the shortlist
(``pano_id`` in the CSV: :func:`perloc.localize.batch.panorama_exclusions`): the other
panoramas and the other capture dates of the same place stay, as a real photo would find
them. It is right within ``correct_radius`` of its own position.

The photos are a pure function of the dataset, the config and each photo's index (seeded
by ``(seed, index)``), written one by one, atomically; a rerun keeps those on disk.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from perloc.collect.cutouts import CutoutPlan, View
from perloc.collect.depth import DepthModel
from perloc.collect.panorama import rays_to_equirect
from perloc.collect.synthesis import PlaneCaster, in_free_space, pano_offset
from perloc.errors import ConfigError, PerlocError
from perloc.geo.naming import from_utm
from perloc.geo.prior import Prior, exif_radius
from perloc.io import atomic_write_csv, atomic_write_json, write_image
from perloc.layout import PANORAMAS_TABLE
from perloc.parallel import Runner, local_runner
from perloc.photo.camera import PhoneCamera, expose, linear_to_srgb, srgb_to_linear

TUNING_TABLE = "tuning.csv"
RECIPE_FILE = "recipe.json"
PHOTO_FIELDS = ["file", "lat", "lng", "pano_id", "offset_east", "offset_north", "condition",
                "yaw", "pitch", "roll", "fov", "width", "height", "occluded", "left_out"]


class SelfTuningError(PerlocError):
    """A dataset from which no tuning photos can be cut."""


@dataclass(frozen=True)
class GpsError:
    """How phones' GPS fixes err, for tuning photos localized with a prior so that the
    confidence map learns what a prior changes: a ``share`` of the tuning photos is
    localized a second time with a fix drawn around its true position, its sigma (the
    accuracy the phone states) uniform in ``sigma`` metres (urban fixes: 5 m in the open,
    tens of metres between tall buildings), the prior's radius by the EXIF rule
    (:func:`perloc.geo.prior.exif_radius`)."""

    share: float = 0.5
    sigma: tuple[float, float] = (5.0, 25.0)
    seed: int = 0

    def draw(self, rows: Sequence[dict]) -> list[tuple[int, Prior]]:
        """(row index, its prior) for the drawn share of ``rows`` (with ``lat``, ``lng``)."""
        rng = np.random.default_rng(self.seed)
        picked = np.flatnonzero(rng.random(len(rows)) < self.share)
        out = []
        for i in picked.tolist():
            sigma = float(rng.uniform(*self.sigma))
            out.append((i, Prior.around(float(rows[i]["lat"]), float(rows[i]["lng"]), sigma,
                                        exif_radius(sigma), rng)))
        return out


# the tuning photos cut from a dataset are localized with these priors too (perloc build)
GPS_ERROR = GpsError()


@dataclass(frozen=True)
class SelfTuningConfig:
    # 300: on the tuning city 100 (240 labelled queries, 160 unknown places) the map of 300
    # photos was the map of 600 (AUC-PR 0.345 both, 32.1% answered at 94.8% against 32.5%
    # at 94.9%, unknown places rejected 96.2% against 96.9%) in 0.54x the fit's time
    # (docs/localize.md)
    photos: int = 300
    seed: int = 0
    # a phone's main camera sees ~65-75 degrees across; zoomed or cropped photos less
    fov: tuple[float, float] = (40.0, 75.0)
    pitch: tuple[float, float] = (-5.0, 20.0)  # degrees; people tilt up to buildings
    roll: float = 3.0  # degrees either way: a hand-held phone is rarely level
    widths: tuple[int, ...] = (480, 640, 800, 1024)
    aspects: tuple[float, ...] = (4 / 3, 3 / 4, 16 / 9, 1.0)  # width / height
    exposure_stops: float = 1.0  # daylight exposure changed by up to this many stops
    colour: float = 0.15  # per-channel gain changed by up to this share (white balance)
    night: float = 0.2  # share of photos through the phone camera at night ...
    dusk: float = 0.15  # ... and at dusk
    occluded: float = 0.3  # share of photos with an occluder ...
    occluder_area: tuple[float, float] = (0.05, 0.3)  # ... covering this share of the frame
    # metres from the panorama's centre, in a random direction: a photo is taken between
    # panoramas, not at one (ray-cast on its depth model; halved until the position is free
    # space, else at the centre; none without a depth model). (0, 0): cut at the centre
    offset: tuple[float, float] = (2.0, 8.0)
    jpeg_quality: int = 90
    # share of photos whose whole place is left out of the database (every view within
    # left_out_radius metres, not only their panorama's): a photo of a place the model does
    # not know, as people take them, so that the map learns what an answer looks like then
    unknown: float = 0.25
    left_out_radius: float = 40.0

    def validate(self) -> SelfTuningConfig:
        if self.photos < 10:
            raise ConfigError("photos", self.photos, "must be at least 10 (the map needs them)")
        lo, hi = self.fov
        if not 0 < lo <= hi < 180:
            raise ConfigError("fov", self.fov, "must be 0 < low <= high < 180 degrees")
        if not 0 <= self.night + self.dusk <= 1 or not 0 <= self.occluded <= 1 or \
                not 0 <= self.unknown <= 1:
            raise ConfigError("night, dusk, occluded, unknown",
                              (self.night, self.dusk, self.occluded, self.unknown),
                              "shares must lie in [0, 1]")
        if self.left_out_radius < 0:
            raise ConfigError("left_out_radius", self.left_out_radius, "must be 0 or more")
        return self

    def digest(self) -> str:
        """Which photos these are: everything but their number (more photos of the same
        recipe keep the first ones)."""
        d = asdict(self)
        d.pop("photos")
        d["camera"] = PhoneCamera().to_json()  # the camera that takes them (its night)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


@dataclass(frozen=True)
class _Plan:
    index: int
    pano: dict
    view: View
    condition: str  # "day", "dusk" or "night"
    stops: float
    gains: tuple[float, float, float]
    occluder: tuple[float, float, float, float, tuple[int, int, int]] | None  # x, y, w, h, bgr
    offset: tuple[float, float]  # wanted (east, north) metres from the panorama's centre
    left_out: float  # metres around the photo left out of the database (0: its panorama)


def _panoramas(dataset: Path) -> list[dict]:
    path = dataset / PANORAMAS_TABLE
    if not path.is_file():
        raise SelfTuningError(f"{dataset}: no {PANORAMAS_TABLE}; tuning photos are cut from a "
                              "crawled dataset's panoramas (or give tuning photos as a CSV)")
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f)
                if r.get("image") and (dataset / r["image"]).is_file()]
    if not rows:
        raise SelfTuningError(f"{dataset}: no panorama images on disk to cut tuning photos "
                              "from (give tuning photos as a CSV)")
    return rows


def draw_light(rng: np.random.Generator, config, width: int, height: int) -> tuple:
    """A photo's light and occluder, drawn: ``(condition, stops, gains, occluder)`` for
    :func:`relight` (``config``: the shares and ranges of :class:`SelfTuningConfig`, which
    the tuning photos of a folder of images share)."""
    u = rng.random()
    condition = "night" if u < config.night else "dusk" if u < config.night + config.dusk \
        else "day"
    stops = float(rng.uniform(-config.exposure_stops, config.exposure_stops))
    gains = tuple(float(g) for g in 1 + rng.uniform(-config.colour, config.colour, 3))
    occluder = None
    if rng.random() < config.occluded:
        area = rng.uniform(*config.occluder_area)
        aspect = math.exp(rng.uniform(math.log(0.4), math.log(2.5)))  # width / height
        w = min(1.0, math.sqrt(area * aspect * height / width))
        h = min(1.0, area / w)
        occluder = (float(rng.uniform(0, 1 - w)), float(rng.uniform(0, 1 - h)), w, h,
                    tuple(int(c) for c in rng.integers(0, 256, 3)))
    return condition, stops, gains, occluder


def _plan(i: int, panos: list[dict], config: SelfTuningConfig) -> _Plan:
    rng = np.random.default_rng([config.seed, i])
    pano = panos[int(rng.integers(len(panos)))]
    width = int(rng.choice(config.widths))
    height = max(16, int(round(width / float(rng.choice(config.aspects)))))
    view = View(float(rng.uniform(0, 360)), float(rng.uniform(*config.pitch)),
                float(rng.uniform(*config.fov)), width, height,
                float(rng.uniform(-config.roll, config.roll)))
    condition, stops, gains, occluder = draw_light(rng, config, width, height)
    r, a = float(rng.uniform(*config.offset)), float(rng.uniform(0, 2 * math.pi))
    # a stream of its own: the photos themselves do not depend on which are unknown places
    unknown = np.random.default_rng([config.seed, i, 3]).random() < config.unknown
    return _Plan(i, pano, view, condition, stops, gains, occluder,
                 (r * math.sin(a), r * math.cos(a)),
                 config.left_out_radius if unknown else 0.0)


def _caster(dataset: Path, pano: dict):
    """The panorama's depth model as a ray caster, or None without one."""
    path = dataset / pano["depth"] if pano.get("depth") else None
    if path is None or not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        return PlaneCaster(DepthModel(labels=z["labels"], planes=z["planes"]))


def _free_offset(caster, heading: float, wanted: tuple[float, float]) -> tuple[float, float]:
    """The wanted offset, halved until the panorama sees free space there (twice at most),
    else the centre."""
    if caster is None:
        return 0.0, 0.0
    east, north = wanted
    for _ in range(3):
        if in_free_space(caster, heading, (east, north), clearance=1.0):
            return east, north
        east, north = east / 2, north / 2
    return 0.0, 0.0


def _view_from(panorama: np.ndarray, caster, heading: float, offset: tuple[float, float],
               view: View) -> np.ndarray:
    """What a camera ``offset`` metres from the panorama's centre sees: each pixel's ray cast
    on the depth model (ground included: a photo has its street) and coloured from the
    panorama where that point lies; rays that hit no plane (sky) are at infinity."""
    if caster is None or offset == (0.0, 0.0):
        return CutoutPlan(panorama.shape[1], panorama.shape[0]).cut_image(panorama, heading,
                                                                          view)
    origin = pano_offset(heading, offset)
    depth, plane, rays = caster.cast_view(origin, view, (view.yaw - heading) % 360.0)
    hit = (plane > 0) & np.isfinite(depth)
    points = np.where(hit[..., None], origin + np.where(hit, depth, 0.0)[..., None] * rays,
                      rays)
    points /= np.linalg.norm(points, axis=-1, keepdims=True)
    h, w = panorama.shape[:2]
    map_x, map_y = rays_to_equirect(points, w, h)
    return cv2.remap(panorama, map_x.astype(np.float32),
                     np.clip(map_y, 0, h - 1).astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_WRAP)


def _photo(panorama: np.ndarray, caster, offset: tuple[float, float], plan: _Plan,
           config: SelfTuningConfig) -> np.ndarray:
    """The tuning photo of one plan: the view, its light, its occluder (BGR uint8)."""
    image = _view_from(panorama, caster, float(plan.pano["heading"]), offset, plan.view)
    return relight(image, (plan.condition, plan.stops, plan.gains, plan.occluder),
                   [config.seed, plan.index])


def relight(image: np.ndarray, light: tuple, seed: list[int]) -> np.ndarray:
    """A daylight image under a drawn light (:func:`draw_light`): its exposure and colour
    gains, its occluder, and at dusk or night the phone camera's low light (BGR uint8)."""
    condition, stops, gains, occluder = light
    linear = srgb_to_linear(image.astype(np.float32) / 255.0) * np.float32(gains)
    if condition == "day":
        linear *= np.float32(2.0 ** stops)
    image = np.clip(np.rint(linear_to_srgb(linear) * 255.0), 0, 255).astype(np.uint8)
    if occluder is not None:
        x, y, w, h, bgr = occluder
        H, W = image.shape[:2]  # noqa: N806
        x0, y0 = int(x * W), int(y * H)
        x1, y1 = max(x0 + 1, int((x + w) * W)), max(y0 + 1, int((y + h) * H))
        rng = np.random.default_rng([*seed, 1])
        shade = rng.normal(0.0, 12.0, (y1 - y0, x1 - x0, 1))  # not a flat, featureless patch
        image[y0:y1, x0:x1] = np.clip(np.float32(bgr) + shade, 0, 255).astype(np.uint8)
    if condition != "day":
        image, _ = expose(image, condition, [*seed, 2])
    return image


def tuning_folder(out: Path, recipe: dict, photos: int) -> bool:
    """Whether ``out`` holds all ``photos`` tuning photos of ``recipe`` (the same
    ``digest``) already; if not, it is readied for them: another recipe's photos removed
    (the photos on disk of this one are kept, written one by one) and the recipe written."""
    table, written = out / TUNING_TABLE, out / RECIPE_FILE
    try:
        same = json.loads(written.read_text()).get("digest") == recipe["digest"]
    except (OSError, ValueError):
        same = False
    if same and table.is_file() and sum(1 for _ in open(table)) - 1 == photos:
        return True
    folder = out / "photos"
    if not same:  # another recipe's photos (or none): not these
        table.unlink(missing_ok=True)
        for p in folder.glob("*.jpg") if folder.is_dir() else []:
            p.unlink()
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_json(written, recipe)
    return False


def make_tuning_photos(dataset: str | Path, out: str | Path,
                       config: SelfTuningConfig = SelfTuningConfig(),
                       progress: bool = False, runner: Runner | None = None,
                       n_workers: int | None = 0) -> Path:
    """Cut ``config.photos`` tuning photos from ``dataset``'s panoramas into ``out`` (its
    ``photos/`` and ``tuning.csv``: file, lat, lng, pano_id, ...); return the CSV. Photos
    already there for the same recipe are kept; another recipe starts the folder afresh.
    The panoramas are cut on a Dask cluster unless ``n_workers=0``: each photo is seeded by
    its index, so the bytes are the same in any process."""
    config = config.validate()
    dataset, out = Path(dataset), Path(out)
    panos = _panoramas(dataset)
    recipe = {"format": "perloc-self-tuning", "version": 1, "digest": config.digest(),
              "dataset": str(dataset.resolve()), "panoramas": len(panos), **asdict(config)}
    table = out / TUNING_TABLE
    if tuning_folder(out, recipe, config.photos):
        return table
    by_pano: dict[str, list[_Plan]] = {}
    for i in range(config.photos):
        p = _plan(i, panos, config)
        by_pano.setdefault(p.pano["pano_id"], []).append(p)
    # a panorama's photos stay together (it is decoded once); chunks of a few photos
    chunks: list[list[list[_Plan]]] = [[]]
    for _, group in sorted(by_pano.items()):
        if sum(map(len, chunks[-1])) >= _PHOTOS_PER_CHUNK:
            chunks.append([])
        chunks[-1].append(group)
    runner, own = local_runner(runner, None, n_workers)
    try:
        parts = runner.map(_cut_chunk, [(str(dataset), str(out), c, config) for c in chunks],
                           desc="tuning photos", progress=progress)
    finally:
        if own:
            runner.close()
    rows = sorted((r for part in parts for r in part), key=lambda r: r.pop("_i"))
    return atomic_write_csv(table, rows, PHOTO_FIELDS)


_PHOTOS_PER_CHUNK = 8


def _cut_chunk(dataset: str, out: str, groups: list[list[_Plan]],
               config: SelfTuningConfig) -> list[dict]:
    """The photos of a few panoramas' plans written into ``out`` (those not there yet), and
    their table rows."""
    dataset_dir, out_dir = Path(dataset), Path(out)
    return [row for group in groups for row in _cut_panorama(dataset_dir, out_dir, group, config)]


def _cut_panorama(dataset: Path, out: Path, group: list[_Plan],
                  config: SelfTuningConfig) -> list[dict]:
    rows = []
    panorama = None
    pano = group[0].pano
    heading = float(pano["heading"])
    caster = _caster(dataset, pano) if config.offset != (0.0, 0.0) else None
    utm = (float(pano["utm_east"]), float(pano["utm_north"]), int(pano["utm_zone"]),
           pano["utm_letter"] < "N")
    for p in group:
        name = f"photos/tuning_{p.index:05d}.jpg"
        offset = _free_offset(caster, heading, p.offset)
        if not (out / name).is_file():
            if panorama is None:
                panorama = cv2.imread(str(dataset / pano["image"]), cv2.IMREAD_COLOR)
                if panorama is None:
                    raise SelfTuningError(f"{dataset / pano['image']}: not a readable "
                                          "panorama image")
            write_image(out / name, _photo(panorama, caster, offset, p, config),
                        config.jpeg_quality)
        v = p.view
        lat, lng = ((float(pano["lat"]), float(pano["lng"])) if offset == (0.0, 0.0) else
                    from_utm(utm[0] + offset[0], utm[1] + offset[1], utm[2], utm[3]))
        rows.append({"file": name, "lat": f"{lat:.8f}", "lng": f"{lng:.8f}",
                     "pano_id": pano["pano_id"], "offset_east": f"{offset[0]:.2f}",
                     "offset_north": f"{offset[1]:.2f}", "condition": p.condition,
                     "yaw": f"{v.yaw:.2f}",
                     "pitch": f"{v.pitch:.2f}", "roll": f"{v.roll:.2f}",
                     "fov": f"{v.fov:.2f}", "width": v.width, "height": v.height,
                     "occluded": int(p.occluder is not None),
                     "left_out": f"{p.left_out:g}", "_i": p.index})
    return rows
