"""Tuning photos made from a folder's own images: a confidence map with no labelled photos.

A person's own images (a robot's frames, a dashcam's, phone photos) come without
panoramas to cut new views from (:mod:`perloc.localize.self_tuning`), but every image's
position is known. Each tuning photo is one database image made to look less like it: a
crop of 80-100% of its width around a random centre (a photo taken nearer, or zoomed), a
small roll, another size, the light of :func:`~perloc.localize.self_tuning.draw_light`
(exposure, white balance, for some photos the phone camera's night or dusk, an
occluder) and a JPEG. It is localized with its own neighbourhood left out of the
shortlist (every view within ``neighbourhood`` spacings of its position: the image
itself), so that it must be answered by the views beside it, as a new photo of the place
is; a share of the photos (``unknown``) is localized with a whole stretch of the world
left out (every view within the right radius plus one place's width), a photo of a place
the model does not know, so the map learns what an answer looks like then.

The photos are a pure function of the images, the config and each photo's index, written
one by one, atomically; a rerun keeps those on disk.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from perloc.errors import ConfigError, PerlocError
from perloc.geo.scale import WorldScale, median_spacing
from perloc.io import atomic_write_csv, write_image
from perloc.layout import SELF_TUNING
from perloc.localize.batch import fit_confidence
from perloc.localize.self_tuning import (
    RECIPE_FILE,
    TUNING_TABLE,
    draw_light,
    relight,
    tuning_folder,
)
from perloc.photo.camera import PhoneCamera

PHOTO_FIELDS = ["file", "x", "y", "source", "condition", "crop", "roll", "width",
                "occluded", "left_out"]


class ImageTuningError(PerlocError):
    """Images from which no tuning photos can be made."""


@dataclass(frozen=True)
class ImageTuningConfig:
    photos: int = 300
    seed: int = 0
    # share of the image's width kept (a photo nearer, or zoomed). The recipe was chosen on
    # Gardens Point's tuning nights (night_right 000-049 against a build of day_right,
    # experiments/image_tuning.py): with crops of 60-95% and the next frames left out too,
    # the map answered 12% of them at the 95% threshold; with crops of 80-100% and the
    # image alone left out, 62% (97% of them right); wider unknown stretches answered
    # more, below 95% precision
    crop: tuple[float, float] = (0.8, 1.0)
    roll: float = 3.0  # degrees either way
    widths: tuple[int, ...] = (480, 640, 800)
    # the light (perloc.localize.self_tuning.draw_light): the same shares as there, but
    # more nights, as a day database is asked about at night (Gardens Point)
    exposure_stops: float = 1.0
    colour: float = 0.15
    night: float = 0.35
    dusk: float = 0.15
    occluded: float = 0.3
    occluder_area: tuple[float, float] = (0.05, 0.3)
    jpeg_quality: int = 90
    unknown: float = 0.25  # share of photos whose stretch of the world is left out
    # spacings around a known photo left out: its own image (and any at its position)
    neighbourhood: float = 0.5
    # spacings around an unknown photo left out (None: the right radius and a place's width,
    # the least that leaves no right view nor a place reaching one)
    stretch: float | None = None

    def validate(self) -> ImageTuningConfig:
        if self.photos < 10:
            raise ConfigError("photos", self.photos, "must be at least 10 (the map needs them)")
        lo, hi = self.crop
        if not 0.1 <= lo <= hi <= 1.0:
            raise ConfigError("crop", self.crop, "must be 0.1 <= low <= high <= 1")
        if not 0 <= self.night + self.dusk <= 1 or not 0 <= self.occluded <= 1 or \
                not 0 <= self.unknown <= 1:
            raise ConfigError("night, dusk, occluded, unknown",
                              (self.night, self.dusk, self.occluded, self.unknown),
                              "shares must lie in [0, 1]")
        if not self.neighbourhood > 0:
            raise ConfigError("neighbourhood", self.neighbourhood,
                              "must be above 0 (the photo's own image is left out)")
        return self


def left_out_radii(config: ImageTuningConfig, scale: WorldScale, positions: np.ndarray
                   ) -> tuple[float, float]:
    """(known, unknown): the radius, in the world's units, left out around a known photo
    (its neighbourhood, in spacings of the images' positions) and around an unknown one (no
    view left that is right, nor of the place of one that is)."""
    spacing = scale.spacing or median_spacing(positions)
    least = scale.right + scale.place
    return config.neighbourhood * spacing, max(least, (config.stretch or 0.0) * spacing)


def _photo(image: np.ndarray, i: int, config: ImageTuningConfig) -> tuple[np.ndarray, dict]:
    rng = np.random.default_rng([config.seed, i, 4])
    h, w = image.shape[:2]
    share = float(rng.uniform(*config.crop))
    cw, ch = max(16, int(w * share)), max(16, int(h * share))
    x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    roll = float(rng.uniform(-config.roll, config.roll))
    centre = (x0 + cw / 2, y0 + ch / 2)
    rotation = cv2.getRotationMatrix2D(centre, roll, 1.0)
    rotation[:, 2] -= (x0, y0)  # the crop's corner to the origin
    width = int(rng.choice(config.widths))
    height = max(16, int(round(width * ch / cw)))
    zoom = np.diag([width / cw, height / ch, 1.0])
    warp = (zoom @ np.vstack([rotation, [0, 0, 1]]))[:2]
    photo = cv2.warpAffine(image, warp, (width, height), flags=cv2.INTER_AREA,
                           borderMode=cv2.BORDER_REFLECT)
    light = draw_light(rng, config, width, height)
    photo = relight(photo, light, [config.seed, i])
    return photo, {"condition": light[0], "crop": f"{share:.3f}", "roll": f"{roll:.2f}",
                   "width": width, "occluded": int(light[3] is not None)}


def make_image_tuning_photos(root: str | Path, names: list[str], positions: np.ndarray,
                             scale: WorldScale, out: str | Path,
                             config: ImageTuningConfig = ImageTuningConfig(),
                             progress: bool = False) -> Path:
    """``config.photos`` tuning photos made from the images ``names`` under ``root`` (at
    ``positions``, the world's units) into ``out`` (``photos/`` and ``tuning.csv``: file,
    x, y, left_out, ...); the CSV. Photos already there for the same recipe are kept."""
    config = config.validate()
    root, out = Path(root), Path(out)
    if not names:
        raise ImageTuningError(f"{root}: no images to make tuning photos from")
    known, unknown = left_out_radii(config, scale, positions)
    recipe = {"format": "perloc-image-tuning", "version": 1,
              "images": len(names), "scale": scale.to_json(), "left_out": [known, unknown],
              "camera": PhoneCamera().to_json(), **asdict(config)}
    # which photos these are: the recipe but their number (more photos keep the first)
    recipe["digest"] = hashlib.sha256(json.dumps({**recipe, "photos": None}, sort_keys=True)
                                      .encode()).hexdigest()[:12]
    table = out / TUNING_TABLE
    if tuning_folder(out, recipe, config.photos):
        return table
    # which image each photo is of, and which photos are of unknown places: streams of
    # their own, so that more photos keep the first ones
    rows = []
    for i in tqdm(range(config.photos), desc="tuning photos", unit="photo",
                  disable=not progress):
        pick = np.random.default_rng([config.seed, i])
        j = int(pick.integers(len(names)))
        is_unknown = np.random.default_rng([config.seed, i, 3]).random() < config.unknown
        name = f"photos/tuning_{i:05d}.jpg"
        image = cv2.imread(str(root / names[j]), cv2.IMREAD_COLOR)
        if image is None:
            raise ImageTuningError(f"{root / names[j]}: not a readable image")
        photo, fields = _photo(image, i, config)
        if not (out / name).is_file():
            write_image(out / name, photo, config.jpeg_quality)
        rows.append({"file": name, "x": f"{positions[j, 0]:.3f}", "y": f"{positions[j, 1]:.3f}",
                     "source": names[j], **fields,
                     "left_out": f"{unknown if is_unknown else known:g}"})
    return atomic_write_csv(table, rows, PHOTO_FIELDS)


def fit_image_confidence(localizer, config: ImageTuningConfig = ImageTuningConfig(),
                         n_workers: int | None = 0, progress: bool = False,
                         overwrite: bool = False):
    """The confidence map of ``localizer``'s model fitted on tuning photos made from its
    own images (in ``MODEL/self_tuning/``), stored as ``confidence.json`` with the recipe;
    the stored map when it was fitted so already (unless ``overwrite``)."""
    model = localizer.model
    out = model.folder / SELF_TUNING
    table = make_image_tuning_photos(localizer.dataset, model.database.names,
                                     localizer.positions, localizer.scale, out, config,
                                     progress)
    recipe = json.loads((out / RECIPE_FILE).read_text())
    return fit_confidence(localizer, table, n_workers=n_workers, progress=progress,
                          recipe=recipe, overwrite=overwrite)
