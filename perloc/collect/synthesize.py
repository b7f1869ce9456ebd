"""``perloc synthesize``: a dataset densified with virtual views (Torii et al., 24/7).

    OUT/                      a perloc dataset (:mod:`perloc.collect.dataset`) holding
      dataset.json            the source's manifest, its counts updated, and "synthesis"
      synthesis.json          this step's state: config, source, counts, what was skipped
      panoramas.csv  panoramas.geojson  panoramas/   the source's (hard links or copies)
      views.csv               the source's views and the synthesized ones, with two more
                              columns: source_pano (the real panorama a view is cut or
                              synthesized from) and synthetic (0/1)
      views/@...@.jpg         the source's views, and the synthesized views named by the
                              @UTM@ convention at their VIRTUAL position, with the pano id
                              ``virtual_<east>_<north>`` of that position

Every later step (features, encode, train, evaluate, localize) takes a synthesized view
for a database view at its virtual position; each virtual position is a "panorama" of its
own (the Tokyo 24/7 protocol's one best view per panorama counts it once). Virtual views
have no entry in panoramas.csv, so localization's geometry places only the real ones.

Virtual positions are the lattice points of :func:`~perloc.collect.synthesis.virtual_positions`
around the panoramas that have a depth model; each is synthesized from its nearest
panorama (as 24/7 does), if that panorama sees free space there
(:func:`~perloc.collect.synthesis.in_free_space`); a view with less than ``min_valid``
of its pixels valid is not kept.

The step resumes: a view whose file exists is not synthesized again, and the views
skipped and positions refused are recorded in synthesis.json. A second run with the same
settings writes nothing. Files are written atomically; the folder is held by the write
lock of :mod:`perloc.locks`.
"""

from __future__ import annotations

import csv
import io
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from perloc import __version__
from perloc.collect.cutouts import View
from perloc.collect.depth import DepthModel
from perloc.collect.synthesis import (
    PlaneCaster,
    SynthesisConfig,
    SynthesisError,
    in_free_space,
    synthesize_view,
    virtual_positions,
)
from perloc.geo.naming import from_utm, view_file_name
from perloc.geo.views import VIEW_FIELDS, is_dataset, read_views
from perloc.io import atomic_write_bytes, write_image, write_npy
from perloc.layout import (
    DATASET_MANIFEST,
    PANORAMAS_GEOJSON,
    PANORAMAS_TABLE,
    SYNTHESIS_MANIFEST,
    VIEWS_FOLDER,
    VIEWS_TABLE,
)
from perloc.locks import writing

SYNTH_VIEW_FIELDS = [*VIEW_FIELDS, "source_pano", "synthetic"]
VIRTUAL_PREFIX = "virtual_"  # pano id of a virtual position: virtual_<east>_<north>
SAVE_EVERY = 10.0  # seconds between saves of the state while synthesizing


@dataclass
class SynthesisSummary:
    out: Path
    positions: int = 0  # lattice points near the track, away from the panoramas
    blocked: int = 0  # of them, not in the free space their panorama sees
    planned: int = 0  # views of the other positions
    synthesized: int = 0  # views synthesized this run (kept or not)
    kept: int = 0  # synthesized views in the dataset
    skipped: int = 0  # views below min_valid (not kept)
    real_views: int = 0
    seconds: float = 0.0
    skipped_examples: list[str] = field(default_factory=list)

    def counts(self) -> dict:
        return {"positions": self.positions, "blocked_positions": self.blocked,
                "planned_views": self.planned, "synthetic_views": self.kept,
                "skipped_views": self.skipped, "real_views": self.real_views}

    def __str__(self) -> str:
        return (f"{self.out}: {self.kept} synthesized views at "
                f"{self.positions - self.blocked} virtual positions ({self.blocked} of "
                f"{self.positions} positions not in free space, {self.skipped} of "
                f"{self.planned} views below the valid share), {self.real_views} real views; "
                f"{self.synthesized} synthesized in this run ({self.seconds:.1f} s)")


@dataclass(frozen=True)
class _Source:
    pano_id: str
    east: float
    north: float
    heading: float
    date: str
    image: str
    depth: str


@dataclass(frozen=True)
class _Planned:
    file: str
    depth_file: str
    row: dict
    view: View


def _config(conf: SynthesisConfig | dict | None) -> SynthesisConfig:
    if conf is None:
        return SynthesisConfig()
    if isinstance(conf, SynthesisConfig):
        return conf
    return SynthesisConfig.from_json(dict(conf))


def _read_panoramas(root: Path) -> list[dict[str, str]]:
    path = root / PANORAMAS_TABLE
    try:
        with open(path, newline="") as f:
            return list(csv.DictReader(f))
    except OSError as exc:
        raise SynthesisError(f"{path}: cannot read ({exc.strerror})") from None


def _sources(root: Path, panoramas: list[dict[str, str]]) -> tuple[list[_Source], int, bool]:
    """The panoramas with an image and a depth model on disk; their UTM zone, hemisphere."""
    out, zones = [], set()
    for p in panoramas:
        if not p.get("depth") or not p.get("image"):
            continue
        if not (root / p["depth"]).is_file() or not (root / p["image"]).is_file():
            continue
        try:
            out.append(_Source(p["pano_id"], float(p["utm_east"]), float(p["utm_north"]),
                               float(p["heading"]), p.get("date", ""), p["image"], p["depth"]))
            zones.add((int(p["utm_zone"]), p["utm_letter"] < "N"))
        except (KeyError, ValueError) as exc:
            raise SynthesisError(f"{root / PANORAMAS_TABLE}: bad row for panorama "
                                 f"{p.get('pano_id')!r} ({exc})") from None
    if not out:
        raise SynthesisError(f"{root}: no depth models (panoramas/<id>_depth.npz); views are "
                             "synthesized from them: collect the panoramas with their depth")
    if len(zones) > 1:
        raise SynthesisError(f"{root}: the panoramas lie in {len(zones)} UTM zones; a lattice "
                             "of virtual positions needs one")
    zone, south = zones.pop()
    return sorted(out, key=lambda s: s.pano_id), zone, south


def virtual_id(east: float, north: float) -> str:
    """The pano id of a virtual position (also the key of the position in the state)."""
    return f"{VIRTUAL_PREFIX}{east:.2f}_{north:.2f}"


def _plan(config: SynthesisConfig, sources: list[_Source], zone: int, south: bool
          ) -> list[tuple[str, _Source, tuple[float, float], list[_Planned]]]:
    """Per virtual position: (id, source, offset east/north, planned views)."""
    track = np.array([(s.east, s.north) for s in sources])
    positions, nearest = virtual_positions(track, config.grid, config.radius)
    views = config.views()
    plan = []
    for (east, north), k in zip(positions, nearest, strict=True):
        src = sources[int(k)]
        pid = virtual_id(east, north)
        lat, lng = from_utm(float(east), float(north), zone, south)
        stamp = src.date.replace("-", "")
        planned = []
        for index, view in enumerate(views):
            name = view_file_name(lat, lng, pid, index, view.yaw, view.pitch, timestamp=stamp)
            dname = ""
            if config.depth:
                dname = f"{VIEWS_FOLDER}/" + view_file_name(
                    lat, lng, pid, index, view.yaw, view.pitch, timestamp=stamp, note="depth",
                    extension=".npy")
            row = {"file": f"{VIEWS_FOLDER}/{name}", "pano_id": pid, "index": index,
                   "lat": f"{lat:.8f}", "lng": f"{lng:.8f}", "utm_east": f"{east:.2f}",
                   "utm_north": f"{north:.2f}", "yaw": view.yaw, "pitch": view.pitch,
                   "fov": view.fov, "width": view.width, "height": view.height,
                   "date": src.date, "depth_file": dname, "source_pano": src.pano_id,
                   "synthetic": 1}
            planned.append(_Planned(row["file"], dname, row, view))
        plan.append((pid, src, (float(east - src.east), float(north - src.north)), planned))
    return plan


def _link(src: Path, dst: Path) -> bool:
    """Hard-link ``src`` to ``dst`` (a copy, written atomically, where links fail); False
    when ``dst`` exists."""
    if dst.exists():
        return False
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except FileExistsError:
        return False
    except OSError:
        atomic_write_bytes(dst, src.read_bytes())
    return True


def _write_if_changed(path: Path, data: bytes) -> None:
    try:
        if path.read_bytes() == data:
            return
    except OSError:
        pass
    atomic_write_bytes(path, data)


def _json_bytes(obj: object) -> bytes:
    return (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode("utf-8")


def _csv_bytes(rows: list[dict], fields: list[str]) -> bytes:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n", extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue().encode("utf-8")


def _load_state(out: Path) -> dict | None:
    path = out / SYNTHESIS_MANIFEST
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SynthesisError(f"{path}: not a readable state ({exc})") from None


def _clear_synthetic(out: Path) -> None:
    """Remove the synthesized views of an earlier run (``overwrite``)."""
    folder = out / VIEWS_FOLDER
    if folder.is_dir():
        for p in folder.iterdir():
            if f"@{VIRTUAL_PREFIX}" in p.name:
                p.unlink()
    (out / SYNTHESIS_MANIFEST).unlink(missing_ok=True)


def _load_source(root: Path, src: _Source) -> tuple[np.ndarray, PlaneCaster]:
    image = cv2.imread(str(root / src.image), cv2.IMREAD_COLOR)
    if image is None:
        raise SynthesisError(f"{root / src.image}: not a readable image")
    try:
        with np.load(root / src.depth, allow_pickle=False) as z:
            model = DepthModel(labels=z["labels"], planes=z["planes"])
    except (OSError, ValueError, KeyError) as exc:
        raise SynthesisError(f"{root / src.depth}: not a readable depth model ({exc})") from None
    return image, PlaneCaster(model)


def _synthesize(root: Path, out: Path, config: SynthesisConfig, todo: list, blocked: set,
                skipped: dict, sources_of: dict, summary: SynthesisSummary, progress: bool,
                save) -> None:
    """Synthesize the ``todo`` views, recording what is refused in ``blocked`` / ``skipped``
    (and saving the state every :data:`SAVE_EVERY` seconds)."""
    last_save = time.monotonic()
    n_views = sum(len(m) for *_, m in todo)
    with tqdm(total=n_views, desc="synthesize", unit="view", disable=not progress) as bar:
        loaded: tuple[str, np.ndarray, PlaneCaster] | None = None
        for pid, src, offset, missing in todo:
            if loaded is None or loaded[0] != src.pano_id:
                loaded = (src.pano_id, *_load_source(root, src))
            _, image, caster = loaded
            sources_of[pid] = src.pano_id
            if not in_free_space(caster, src.heading, offset, config.clearance):
                blocked.add(pid)
                for v in missing:  # a position that the source no longer sees free
                    skipped.pop(v.file, None)
                    (out / v.file).unlink(missing_ok=True)
                    if v.depth_file:
                        (out / v.depth_file).unlink(missing_ok=True)
                bar.update(len(missing))
                continue
            blocked.discard(pid)
            for v in missing:
                img, depth = synthesize_view(image, caster, src.heading, offset, v.view,
                                             config.ground_angle)
                share = float(np.isfinite(depth).mean())
                summary.synthesized += 1
                if share < config.min_valid:
                    skipped[v.file] = round(share, 4)
                    (out / v.file).unlink(missing_ok=True)
                    if v.depth_file:
                        (out / v.depth_file).unlink(missing_ok=True)
                else:
                    skipped.pop(v.file, None)
                    if v.depth_file:
                        write_npy(out / v.depth_file, depth.astype(np.float16))
                    write_image(out / v.file, img, quality=config.quality)
                bar.update(1)
            if time.monotonic() - last_save > SAVE_EVERY:
                save()
                last_save = time.monotonic()


def main(conf: SynthesisConfig | dict | None, dataset_dir: str | Path, out_dir: str | Path,
         overwrite: bool = False, progress: bool = True) -> SynthesisSummary:
    """Write ``out_dir``: the dataset ``dataset_dir`` plus views synthesized at virtual
    positions (see the module docstring). ``overwrite`` synthesizes every view again."""
    started = time.monotonic()
    config = _config(conf)
    root, out = Path(dataset_dir), Path(out_dir)
    if not is_dataset(root):
        raise SynthesisError(f"{root}: not a perloc dataset (no {VIEWS_TABLE} and "
                             f"{DATASET_MANIFEST}); synthesize reads what perloc collect writes")
    if out.resolve() == root.resolve():
        raise SynthesisError(f"{out}: the output must be a new folder, not the source dataset")
    if out.exists() and not out.is_dir():
        raise SynthesisError(f"{out}: not a folder")
    panoramas = _read_panoramas(root)
    sources, zone, south = _sources(root, panoramas)
    real = read_views(root) or []
    try:
        manifest = json.loads((root / DATASET_MANIFEST).read_text())
    except (OSError, ValueError) as exc:
        raise SynthesisError(f"{root / DATASET_MANIFEST}: not readable ({exc})") from None
    summary = SynthesisSummary(out, real_views=len(real))
    with writing(out, "perloc synthesize"):
        state = _load_state(out)
        if state is None and is_dataset(out):
            raise SynthesisError(f"{out}: a dataset not written by perloc synthesize; choose "
                                 "a new folder")
        if state is not None and state.get("config") != config.to_json():
            if not overwrite:
                before = state.get("config") or {}
                diff = ", ".join(f"{k} {before.get(k)!r}, not {v!r}"
                                 for k, v in config.to_json().items() if before.get(k) != v)
                raise SynthesisError(f"{out}: synthesized with other settings ({diff}); choose "
                                     "another folder or overwrite (--overwrite)")
        if overwrite:
            _clear_synthetic(out)
            state = None
        blocked: set[str] = set(state.get("blocked", [])) if state else set()
        skipped: dict[str, float] = dict(state.get("skipped", {})) if state else {}
        # the source panorama each position was synthesized from: a changed one (new
        # panoramas in the dataset) synthesizes the position again
        sources_of: dict[str, str] = dict(state.get("sources", {})) if state else {}

        # the source's files
        for p in panoramas:
            for key in ("image", "depth"):
                if p.get(key) and (root / p[key]).is_file():
                    _link(root / p[key], out / p[key])
        for r in real:
            for key in ("file", "depth_file"):
                if r.get(key) and (root / r[key]).is_file():
                    _link(root / r[key], out / r[key])

        plan = _plan(config, sources, zone, south)
        summary.positions = len(plan)
        todo = []
        for pid, src, offset, planned in plan:
            if sources_of.get(pid, src.pano_id) != src.pano_id:
                missing = planned
            elif pid in blocked:
                continue
            else:
                missing = [v for v in planned
                           if v.file not in skipped and not (out / v.file).is_file()]
            if missing:
                todo.append((pid, src, offset, missing))

        def save(status: str) -> None:
            live = [(pid, planned) for pid, *_, planned in plan if pid not in blocked]
            summary.kept = sum(1 for _, planned in live for v in planned
                               if v.file not in skipped and (out / v.file).is_file())
            summary.skipped, summary.blocked = len(skipped), len(blocked)
            summary.planned = sum(len(planned) for _, planned in live)
            _write_if_changed(out / SYNTHESIS_MANIFEST, _json_bytes({
                "format": "perloc-synthesis", "version": 1, "perloc_version": __version__,
                "status": status, "source": str(root.resolve()), "config": config.to_json(),
                "counts": summary.counts(), "blocked": sorted(blocked),
                "skipped": {k: skipped[k] for k in sorted(skipped)},
                "sources": {k: sources_of[k] for k in sorted(sources_of)}}))

        if todo:
            try:
                _synthesize(root, out, config, todo, blocked, skipped, sources_of, summary,
                            progress, lambda: save("running"))
            finally:
                save("running")

        # the tables
        rows = [{**r, "source_pano": r["pano_id"], "synthetic": 0} for r in real]
        for pid, _src, _offset, planned in plan:
            if pid in blocked:
                continue
            rows += [v.row for v in planned
                     if v.file not in skipped and (out / v.file).is_file()]
        rows.sort(key=lambda r: (r["pano_id"], int(r["index"])))
        _write_if_changed(out / VIEWS_TABLE, _csv_bytes(rows, SYNTH_VIEW_FIELDS))
        for name in (PANORAMAS_TABLE, PANORAMAS_GEOJSON):
            if (root / name).is_file():
                _write_if_changed(out / name, (root / name).read_bytes())
        save("complete")
        manifest = {**manifest, "counts": {**manifest.get("counts", {}), "views": len(rows)},
                    "synthesis": {"source": str(root.resolve()), "config": config.to_json(),
                                  "counts": summary.counts()}}
        _write_if_changed(out / DATASET_MANIFEST, _json_bytes(manifest))
    summary.skipped_examples = sorted(skipped)[:5]
    summary.seconds = time.monotonic() - started
    return summary


def count_virtual_views(dataset_dir: str | Path, conf: SynthesisConfig | dict | None = None
                        ) -> dict:
    """How many virtual positions and views ``main`` would plan for a dataset, without
    synthesizing or writing anything (free space and valid shares are not checked)."""
    config = _config(conf)
    root = Path(dataset_dir)
    if not is_dataset(root):
        raise SynthesisError(f"{root}: not a perloc dataset (no {VIEWS_TABLE} and "
                             f"{DATASET_MANIFEST})")
    sources, _zone, _south = _sources(root, _read_panoramas(root))
    track = np.array([(s.east, s.north) for s in sources])
    positions, _ = virtual_positions(track, config.grid, config.radius)
    return {"panoramas": len(sources), "positions": len(positions),
            "views": len(positions) * config.yaws}

