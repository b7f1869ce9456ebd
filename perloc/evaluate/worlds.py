"""Real datasets laid out for ``perloc benchmark``: imported worlds.

An imported world is a folder::

    world.json      name, threshold and negative radius in the positions' units,
                    the local features' settings, the encodings to run
    database/       the database images        database.csv  their positions
    queries/        the query images           queries.csv   their positions

The positions come from ``perloc import-positions`` (any of its importers). The images
may be symbolic links: the data stays where it is (e.g. read-only in ``../shared``).
:func:`prepare_nordland` lays out the Nordland summer/winter images so.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from perloc.errors import PerlocError
from perloc.evaluate import importers
from perloc.features.sift import SiftConfig
from perloc.io import atomic_write_json

WORLD_FILE = "world.json"


class WorldError(PerlocError):
    """An imported world that cannot be used."""


@dataclass(frozen=True)
class ImportedWorld:
    folder: Path
    name: str
    threshold: float  # a retrieved image this close (positions' units) is right
    negative_radius: float  # hard negatives farther than this (positions' units)
    encodings: tuple[str, ...] = ("fv128",)
    sift: dict = field(default_factory=dict)  # SiftConfig fields ({}: the defaults)
    sample_images: int = 800
    per_image: int = 200
    # the localization's "+ verification" row (perloc localize, no confidence map): for a
    # world whose images localize (frames of a few hundred pixels, not Nordland's 64x32)
    localize: bool = False
    # a tuning world: its frames choose settings (perloc benchmark's localize encoding) and
    # are not reported as test results
    tuning: bool = False

    @property
    def database(self) -> Path:
        return self.folder / "database"

    @property
    def queries_csv(self) -> Path:
        return self.folder / "queries.csv"

    @property
    def slug(self) -> str:
        return self.folder.name

    @classmethod
    def load(cls, folder: str | Path) -> ImportedWorld:
        folder = Path(folder)
        path = folder / WORLD_FILE
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise WorldError(f"{folder}: not an imported world (no {WORLD_FILE})") from None
        except (OSError, ValueError) as exc:
            raise WorldError(f"{path}: unreadable ({exc})") from None
        for part in ("database", "queries", "database.csv", "queries.csv"):
            if not (folder / part).exists():
                raise WorldError(f"{folder}: an imported world needs {part}")
        try:
            return cls(folder, str(d["name"]), float(d["threshold"]),
                       float(d["negative_radius"]), tuple(d.get("encodings", ["fv128"])),
                       dict(d.get("sift", {})), int(d.get("sample_images", 800)),
                       int(d.get("per_image", 200)), bool(d.get("localize", False)),
                       bool(d.get("tuning", False)))
        except (KeyError, TypeError, ValueError) as exc:
            raise WorldError(f"{path}: {exc}") from None

    def save(self) -> Path:
        d = asdict(self)
        d.pop("folder")
        d["encodings"] = list(self.encodings)
        return atomic_write_json(self.folder / WORLD_FILE, d)


def _link_frames(source: Path, dest: Path, frames: int | range,
                 pattern: str = "images-*.png") -> None:
    dest.mkdir(parents=True, exist_ok=True)
    names = sorted(p.name for p in source.glob(pattern))
    for name in (names[:frames] if isinstance(frames, int) else
                 [names[i] for i in frames if i < len(names)]):
        link = dest / name
        if not link.exists():
            link.symlink_to(source.resolve() / name)


def prepare_nordland(source: str | Path, out: str | Path, frames: int = 2400) -> ImportedWorld:
    """Nordland's winter frames as queries against its summer frames (``source`` holds
    ``summer/`` and ``winter/``): the same frame number is the same place, right within 2
    frames, negatives farther than 50 frames; dense rootSIFT on the 64x32 images upscaled
    to 128x64, FV128."""
    source, out = Path(source), Path(out)
    for season in ("summer", "winter"):
        if not any((source / season).glob("images-*.png")):
            raise WorldError(f"{source / season}: no Nordland frames (images-NNNNN.png)")
    _link_frames(source / "summer", out / "database", frames)
    _link_frames(source / "winter", out / "queries", frames)
    importers.write_positions(importers.sequence(out / "database"), out / "database.csv")
    importers.write_positions(importers.sequence(out / "queries"), out / "queries.csv")
    sift = SiftConfig(dense=True, dense_step=4, upscale_small=128).to_json()
    world = ImportedWorld(out, f"Nordland (winter vs summer, {frames} frames)", 2.0, 50.0,
                          ("fv128",), sift)
    world.save()
    return world


# Gardens Point Walking's worlds: (query folder, its frames, what the benchmark does with
# them, whether it is a tuning world). The localize defaults were chosen on night 000-049
# and on day_left (experiments/gardens_point.py), and perloc benchmark chooses its localize
# encoding on them: those worlds are tuning worlds, night 050-099 is reported
GARDENS_POINT = {
    "night": ("night_right", range(50, 100), "night_right 050-099 vs day_right, reported",
              False),
    "night-tuning": ("night_right", range(0, 50),
                     "night_right 000-049 vs day_right, chose the localize defaults", True),
    "day_left": ("day_left", range(0, 200),
                 "day_left vs day_right (viewpoint), chose the localize defaults", True),
}


def prepare_gardens_point(source: str | Path, out: str | Path, world: str = "night",
                          frames: int | None = None,
                          encodings: tuple[str, ...] = ("fv128", "densevlad4096")
                          ) -> ImportedWorld:
    """One of Gardens Point Walking's worlds (``GARDENS_POINT``): its queries against the
    200 day_right frames (``frames``: for a short run, only the first that many queries,
    against the day frames they span and 5 more on each side), the same frame number the
    same place, right within 2 frames, negatives farther than 10 frames; localized."""
    folder, queries, what, tuning = GARDENS_POINT[world]
    source, out = Path(source), Path(out)
    for part in ("day_right", folder):
        if not any((source / part).glob("Image*.jpg")):
            raise WorldError(f"{source / part}: no Gardens Point frames (ImageNNN.jpg)")
    database = range(200)
    if frames is not None:
        queries = list(queries)[:frames]
        database = range(max(0, queries[0] - 5), min(200, queries[-1] + 6))
    _link_frames(source / "day_right", out / "database", database, "Image*.jpg")
    _link_frames(source / folder, out / "queries", queries, "Image*.jpg")
    importers.write_positions(importers.sequence(out / "database"), out / "database.csv")
    importers.write_positions(importers.sequence(out / "queries"), out / "queries.csv")
    gp = ImportedWorld(out, f"Gardens Point ({what})", 2.0, 10.0, tuple(encodings), {},
                       sample_images=200, per_image=300, localize=True, tuning=tuning)
    gp.save()
    return gp
