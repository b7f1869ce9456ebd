"""Breadth-first crawl of a street-view panorama graph into a dataset (thesis Algorithm 1).

Made robust: seeds by position (with a radius the answer must respect) or by
id; an area of interest outside which nothing is saved or expanded; spatial
and (with ``history``) temporal links; filters; several panoramas in flight
and their tiles fetched in parallel, both bounded; an adaptive, polite pace
with retries (:mod:`perloc.collect.client`); validation of tiles and stitched
panoramas; failures recorded and skipped; and a transactional SQLite state so
that ``resume`` continues after a crash, Ctrl-C or ``kill -9`` and finishes
with the same dataset as an uninterrupted crawl.

All bookkeeping happens on the calling thread; workers only fetch and write
files, so the state never sees two writers.
"""

from __future__ import annotations

import re
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from tqdm import tqdm

from perloc.collect import state as st
from perloc.collect.area import Area, area_from_json, haversine
from perloc.collect.client import Blocked, ClientConfig, FetchError, StreetViewClient
from perloc.collect.dataset import ViewConfig, metadata_record, save_panorama, write_tables
from perloc.collect.depth import DepthPayloadError, decode_depth_payload
from perloc.collect.panorama import PanoramaError, TileGrid, stitch_tiles
from perloc.collect.streetview import Status
from perloc.errors import PerlocError
from perloc.io import TMP_SUFFIX, OutputError, atomic_write_bytes
from perloc.locks import writing

_PANO_ID = re.compile(r"^[A-Za-z0-9_-]{10,64}$")
_DATE = re.compile(r"^\d{4}(-\d{2})?$")


class CrawlError(PerlocError):
    """Bad crawl parameters (seeds, area, filters, output folder)."""


class CrawlBlocked(PerlocError):
    """The service blocked the crawl for longer than ``--max-pause``; the queue is kept."""

    exit_code = 3


@dataclass
class CrawlConfig:
    seeds: list[str]
    area: Area | None = None
    history: bool = False
    date_from: str | None = None  # "YYYY" or "YYYY-MM", inclusive
    date_to: str | None = None
    max_panoramas: int | None = None
    zoom: int = 3
    official_only: bool = False
    panoramas_in_flight: int = 8
    search_radius: float = 50.0
    views: ViewConfig = field(default_factory=ViewConfig)
    client: ClientConfig = field(default_factory=ClientConfig)
    progress: bool = True

    def to_json(self) -> dict:
        d = asdict(self)
        d["area"] = self.area.to_json() if self.area else None
        d.pop("progress")
        # transport settings are not part of what the dataset is
        d["client"] = {k: v for k, v in asdict(self.client).items()
                       if k.endswith("_base") or k in ("max_requests", "max_rate")}
        return d

    @classmethod
    def from_json(cls, d: dict) -> CrawlConfig:
        d = dict(d)
        d["area"] = area_from_json(d["area"]) if d.get("area") else None
        v = dict(d.pop("views"))
        v["pitches"] = tuple(v["pitches"])
        v["size"] = tuple(v["size"])
        if not isinstance(v["yaws"], int):
            v["yaws"] = tuple(v["yaws"])
        client = ClientConfig(**d.pop("client"))
        return cls(**d, views=ViewConfig(**v), client=client)

    def validate(self) -> None:
        if not self.seeds:
            raise CrawlError("no seed: give a lat,lng or a pano id")
        for seed in self.seeds:
            parse_seed(seed)
        if self.area is None and not self.max_panoramas:
            raise CrawlError("no area of interest and no --max-panoramas: the crawl would not end")
        for name, value in (("--date-from", self.date_from), ("--date-to", self.date_to)):
            if value is not None and not _DATE.match(value):
                raise CrawlError(f"{name} {value!r}: expected YYYY or YYYY-MM")
        if self.max_panoramas is not None and self.max_panoramas < 1:
            raise CrawlError(f"--max-panoramas {self.max_panoramas}: must be at least 1")
        if not 0 <= self.zoom <= 7:
            raise CrawlError(f"--zoom {self.zoom}: must be in 0..7")
        if self.panoramas_in_flight < 1 or self.client.max_requests < 1:
            raise CrawlError("concurrency must be at least 1")


def parse_seed(text: str) -> tuple[float, float] | str:
    parts = text.replace(" ", "").split(",")
    if len(parts) == 2:
        try:
            lat, lng = float(parts[0]), float(parts[1])
        except ValueError:
            pass
        else:
            if -90 <= lat <= 90 and -180 <= lng <= 180:
                return lat, lng
            raise CrawlError(f"seed {text!r}: not a latitude,longitude")
    if _PANO_ID.match(text):
        return text
    raise CrawlError(f"seed {text!r}: neither a lat,lng nor a pano id")


@dataclass
class _Outcome:
    status: str
    record: dict | None = None
    files: list[str] | None = None
    reason: str | None = None
    expand: list[str] | None = None


@dataclass
class CrawlSummary:
    out: Path
    counts: dict
    requests: int
    retries: int
    pushbacks: int
    seconds: float
    failures: list[tuple[str, str]]

    def __str__(self) -> str:
        c = self.counts
        text = (f"{self.out}: {c.get('done', 0)} panoramas saved, {c.get('failed', 0)} failed, "
                f"{c.get('outside', 0)} outside the area, {c.get('filtered', 0)} filtered; "
                f"{self.requests} requests ({self.retries} retries, {self.pushbacks} push-backs) "
                f"in {self.seconds:.1f} s")
        for pid, reason in self.failures[:5]:
            text += f"\n  failed {pid}: {reason}"
        return text


def _check_writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out / ".perloc-write-check", b"")
        (out / ".perloc-write-check").unlink()
    except (OSError, OutputError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) else str(exc)
        raise CrawlError(f"{out}: output folder is not writable ({reason})") from None


def _date_key(year: int | None, month: int | None) -> str | None:
    if year is None:
        return None
    return f"{year:04d}-{month or 0:02d}"


class Crawler:
    def __init__(self, config: CrawlConfig, out: str | Path, state: st.CrawlState) -> None:
        self.config = config
        self.out = Path(out)
        self.state = state
        self.client = StreetViewClient(config.client)
        self._plans: dict = {}

    # -- the work of one panorama (worker threads) --------------------------------------

    def _passes_filters(self, meta) -> str | None:
        c = self.config
        if c.official_only and meta.third_party:
            return "third-party panorama"
        if not (c.date_from or c.date_to):
            return None
        date = _date_key(meta.year, meta.month)
        if date is None:
            return "no capture date"
        low = c.date_from if c.date_from is None or len(c.date_from) == 7 else c.date_from + "-01"
        high = c.date_to if c.date_to is None or len(c.date_to) == 7 else c.date_to + "-12"
        if low and date < low:
            return f"captured {date}, before {c.date_from}"
        if high and date > high:
            return f"captured {date}, after {c.date_to}"
        return None

    def _process(self, pano_id: str, tile_pool: ThreadPoolExecutor,
                 prefetched: Future | None = None) -> _Outcome:
        c = self.config
        try:
            result = prefetched.result() if prefetched else self.client.metadata(pano_id)
        except FetchError as exc:
            return _Outcome(st.FAILED, reason=str(exc))
        if result.status is not Status.FOUND or result.pano is None:
            # final: another try gets the same answer (and a linked id that the service
            # does not know is worth a look at the request format: collect --check)
            return _Outcome(st.FAILED, reason=result.message or "no such panorama")
        meta = result.pano
        if c.area is not None and not c.area.contains(meta.lat, meta.lng):
            return _Outcome(st.OUTSIDE)
        expand = [lk.pano_id for lk in meta.links]
        if c.history:
            expand += [h.pano_id for h in meta.history]
        reason = self._passes_filters(meta)
        if reason:
            return _Outcome(st.FILTERED, reason=reason, expand=expand)
        if not meta.image_sizes:
            return _Outcome(st.FAILED, reason="metadata lists no image sizes", expand=expand)
        zoom = min(c.zoom, meta.max_zoom)
        width, height = meta.size_at(zoom)
        grid = TileGrid(width, height, meta.tile_size[0])
        futures = {xy: tile_pool.submit(self.client.tile, pano_id, *xy, zoom, grid.tile_size)
                   for xy in grid.tiles()}
        try:
            tiles = {xy: f.result() for xy, f in futures.items()}
            image = stitch_tiles(tiles, grid)
        except (FetchError, PanoramaError) as exc:
            for f in futures.values():
                f.cancel()
            return _Outcome(st.FAILED, reason=str(exc), expand=expand)
        model = None
        if meta.depth_payload:
            try:
                model = decode_depth_payload(meta.depth_payload)
            except DepthPayloadError:
                model = None  # the imagery is still good; the depth is simply absent
        files, views = save_panorama(self.out, meta, image, model, c.views, self._plans)
        record = metadata_record(meta, zoom, (width, height))
        record["views"] = views
        return _Outcome(st.DONE, record, files, expand=expand)

    # -- the breadth-first loop (calling thread) ----------------------------------------

    def run(self) -> CrawlSummary:
        c = self.config
        t0 = time.monotonic()
        # a kill -9 during an atomic write leaves its temporary file behind; the final
        # file was never replaced, so the temporary one is garbage
        for stale in self.out.rglob(f"*{TMP_SUFFIX}"):
            stale.unlink(missing_ok=True)
        limit = c.max_panoramas
        in_flight: dict[Future, tuple[str, int]] = {}
        prefetch: dict[str, Future] = {}
        bar = tqdm(desc="panoramas", unit="pano", disable=not c.progress, dynamic_ncols=True)
        pano_pool = ThreadPoolExecutor(c.panoramas_in_flight, thread_name_prefix="pano")
        # more workers than request slots, so that a freed slot is taken at once
        tile_pool = ThreadPoolExecutor(2 * max(1, c.client.max_requests), thread_name_prefix="tile")
        blocked: Blocked | None = None
        try:
            while True:
                below = None
                counts = self.state.counts()
                if limit and counts.get(st.DONE, 0) >= limit:
                    # enough: only panoramas earlier in BFS order than the limit-th may still
                    # change which ones are kept
                    below = self.state.kth_done_key(limit)
                busy = {pid for pid, _ in in_flight.values()}
                free = c.panoramas_in_flight - len(in_flight)
                ahead = self.state.next_queued(busy, free + c.panoramas_in_flight, below)
                if blocked is None:
                    for pid, depth in ahead[:free]:
                        job = pano_pool.submit(self._process, pid, tile_pool,
                                               prefetch.pop(pid, None))
                        in_flight[job] = (pid, depth)
                    # Look the next panoramas' metadata up while these download their tiles,
                    # so that no request slot idles during a panorama's metadata round trip.
                    for pid, _ in ahead[free:]:
                        if pid not in prefetch:
                            prefetch[pid] = tile_pool.submit(self.client.metadata, pid)
                if not in_flight:
                    break
                done, _ = wait(list(in_flight), return_when=FIRST_COMPLETED)
                for fut in done:
                    pid, depth = in_flight.pop(fut)
                    try:
                        outcome = fut.result()
                    except Blocked as exc:  # the panorama stays queued for --resume
                        blocked = exc
                        continue
                    self.state.finish(pid, outcome.status, outcome.record, outcome.files,
                                      outcome.reason, outcome.expand, depth)
                    bar.update(1)
                counts = self.state.counts()
                bar.set_postfix(done=counts.get(st.DONE, 0), queued=counts.get(st.QUEUED, 0),
                                failed=counts.get(st.FAILED, 0),
                                rps=f"{self.client.stats.rate():.0f}",
                                retries=self.client.stats.retries, refresh=False)
            if limit:
                self._trim(limit)
            counts = self.state.counts()
            write_tables(self.out, self.state.rows(st.DONE), self.state.params,
                         {"panoramas": counts.get(st.DONE, 0), "failed": counts.get(st.FAILED, 0),
                          "outside": counts.get(st.OUTSIDE, 0),
                          "filtered": counts.get(st.FILTERED, 0)})
            if blocked is not None:  # what is done is written; the rest waits in the queue
                raise CrawlBlocked(
                    f"{self.out}: blocked: {blocked}; {counts.get(st.DONE, 0)} panoramas saved, "
                    f"{counts.get(st.QUEUED, 0)} still queued. Resume later with "
                    f"'perloc collect --resume {self.out}'")
            self.state.set_finished()
        except BaseException:
            for fut in [*in_flight, *prefetch.values()]:
                fut.cancel()
            raise
        finally:
            bar.close()
            pano_pool.shutdown(wait=True, cancel_futures=True)
            tile_pool.shutdown(wait=True, cancel_futures=True)
            self.client.close()
        s = self.client.stats
        return CrawlSummary(self.out, self.state.counts(), s.requests, s.retries, s.pushbacks,
                            time.monotonic() - t0, self.state.failures())

    def _trim(self, limit: int) -> None:
        key = self.state.kth_done_key(limit)
        if key is None:
            return
        extra = self.state.done_after(key)
        for _, files in extra:
            for f in files:
                (self.out / f).unlink(missing_ok=True)
        self.state.mark([p for p, _ in extra], st.TRIMMED)


def _resolve_seeds(config: CrawlConfig, client: StreetViewClient) -> list[str]:
    ids = []
    for text in config.seeds:
        seed = parse_seed(text)
        if isinstance(seed, str):
            try:
                result = client.metadata(seed)
            except FetchError as exc:
                raise CrawlError(f"seed {text}: {exc}") from None
            if result.pano is None:
                raise CrawlError(f"seed {text}: no such panorama")
            pano = result.pano
        else:
            lat, lng = seed
            try:
                result = client.search(lat, lng, config.search_radius)
            except FetchError as exc:
                raise CrawlError(f"seed {text}: {exc}") from None
            if result.pano is None:
                raise CrawlError(f"seed {text}: no panorama within {config.search_radius:g} m")
            pano = result.pano
            d = haversine(lat, lng, pano.lat, pano.lng)
            if d > config.search_radius:
                raise CrawlError(f"seed {text}: the service answered with panorama "
                                 f"{pano.pano_id} {d:.0f} m away, beyond the "
                                 f"{config.search_radius:g} m radius")
        if config.area is not None and not config.area.contains(pano.lat, pano.lng):
            raise CrawlError(f"seed {text}: panorama {pano.pano_id} lies outside the area")
        ids.append(pano.pano_id)
    return ids


def crawl(config: CrawlConfig, out: str | Path) -> CrawlSummary:
    """Crawl into ``out`` (a new folder, or one without a crawl state)."""
    out = Path(out)
    config.validate()
    if (out / st.STATE_FILE).exists():
        raise CrawlError(f"{out} already holds a crawl: continue it with --resume {out}")
    _check_writable(out)
    with writing(out, "perloc collect"):
        with StreetViewClient(config.client) as client:
            seeds = _resolve_seeds(config, client)
        state = st.CrawlState(out / st.STATE_FILE, config.to_json())
        try:
            state.enqueue(seeds, 0)
            return Crawler(config, out, state).run()
        finally:
            state.close()


def resume(out: str | Path, client: ClientConfig | None = None,
           progress: bool = True, moved: bool = False,
           retry_failed: bool = False) -> CrawlSummary:
    """Continue the crawl in ``out`` with the parameters it was started with.

    ``client`` changes the transport (timeouts, rates) but not the service's address,
    unless ``moved``: the same service now answers at ``client``'s address (a loopback
    server started again on another port). ``retry_failed``: panoramas that failed before
    (e.g. while the service was down) are queued again."""
    out = Path(out)
    path = out / st.STATE_FILE
    if not path.is_file():
        raise CrawlError(f"{out}: no crawl to resume (no {st.STATE_FILE})")
    _check_writable(out)
    with writing(out, "perloc collect --resume"):
        return _resume(out, path, client, progress, moved, retry_failed)


def _resume(out: Path, path: Path, client: ClientConfig | None, progress: bool, moved: bool,
            retry_failed: bool) -> CrawlSummary:
    state = st.CrawlState(path)
    try:
        try:
            config = CrawlConfig.from_json(state.params)
        except (KeyError, TypeError, ValueError) as exc:
            raise st.StateError(f"{path}: crawl parameters unreadable ({exc})") from None
        if client is not None and not moved:
            # transport may change between runs; the service (and so the dataset) may not
            client = replace(client, photometa_base=config.client.photometa_base,
                             search_base=config.client.search_base,
                             tiles_base=config.client.tiles_base)
        if client is not None:
            config = replace(config, client=client)
            if moved:  # the dataset records the address its panoramas now come from
                state.set_params(config.to_json())
        if retry_failed and state.failures():
            state.mark([pid for pid, _ in state.failures()], st.QUEUED)
            state.set_finished(False)
        config.progress = progress
        return Crawler(config, out, state).run()
    finally:
        state.close()
