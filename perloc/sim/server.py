"""A loopback server that speaks the Street View protocol for a synthetic city.

One HTTP server answers at the paths and query parameters of the real
services (metadata by id, search by position, tiles), so that a client differs
only in its base URL. Replies are produced by the writers of
:mod:`perloc.collect.streetview` and parse with the same parsers as the
recorded real replies.

Faults are injected on request, for testing clients: added latency (fixed and
random), 5xx replies, dropped connections, truncated bodies, HTTP 429, and
push-back the way the real service does it: an HTTP 200 HTML page instead of
data once a client sends more than N requests per second. They are set at
start-up or at run time through a small control endpoint::

    GET  /_perloc/faults          current fault settings (JSON)
    POST /_perloc/faults          replace them (JSON body, fields of FaultConfig)
    GET  /_perloc/log             the request log (JSON list)
    POST /_perloc/log/clear       empty it

Binds 127.0.0.1 only.
"""

from __future__ import annotations

import json
import random
import threading
import time
from collections import OrderedDict, deque
from dataclasses import asdict, dataclass, fields
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, quote, urlsplit

import cv2
import numpy as np

from perloc.collect import streetview as sv
from perloc.collect.panorama import TileGrid
from perloc.io import atomic_write_bytes
from perloc.sim.city import MAX_ZOOM, City
from perloc.sim.pool import city_pool, run_in_worker

PUSHBACK_PAGE = (
    "<!DOCTYPE html><html><head><title>Sorry...</title></head><body>"
    "<div id='captcha-form'>Our systems have detected unusual traffic from your computer "
    "network. Please try your request again later.</div></body></html>"
)


BLOCKS = ("", "403", "sorry", "consent")
SORRY_URL = "https://www.google.com/sorry/index?continue={}"
CONSENT_URL = "https://consent.google.com/ml?continue={}"
PROTOCOLS = ("current", "old")
FORBIDDEN_PAGE = ("<!DOCTYPE html><html><head><title>403 Forbidden</title></head><body>"
                  "<p>Your client does not have permission to get this URL.</p></body></html>")
KINDS = {("GET", sv.PHOTOMETA_PATH): "photometa", ("POST", sv.SEARCH_PATH): "search",
         ("GET", sv.LEGACY_SEARCH_PATH): "search-jsonp", ("GET", sv.TILE_PATH): "tile"}
LOGGED_HEADERS = ("User-Agent", "Accept", "Referer", "Origin", "Content-Type")
JSON = "application/json; charset=UTF-8"
JSON_PROTOBUF = "application/json+protobuf; charset=UTF-8"
JAVASCRIPT = "text/javascript; charset=UTF-8"
MAX_FAULT_NUMBER = 3600.0  # seconds of latency, push-back or block; requests per second
RATES = ("error_rate", "drop_rate", "truncate_rate", "rate_429")
MAX_BODY = 1 << 20  # bytes of a POST body


@dataclass
class FaultConfig:
    latency: float = 0.0  # seconds added to every reply
    latency_jitter: float = 0.0  # plus uniform random seconds in [0, jitter]
    error_rate: float = 0.0  # share of replies that are HTTP 500/503
    drop_rate: float = 0.0  # share of connections closed without a reply
    truncate_rate: float = 0.0  # share of replies cut short (Content-Length kept)
    rate_429: float = 0.0  # share of replies that are HTTP 429
    pushback_rps: float = 0.0  # above this many requests per second: captcha page (0 = off)
    pushback_seconds: float = 2.0  # how long push-back lasts once triggered
    # a block, as users of Google scrapers report them: "403" (Forbidden), "sorry" (302 to
    # /sorry/index, the captcha) or "consent" (302 to consent.google.com); it starts after
    # ``block_after`` requests and lasts ``block_seconds`` (0: until the faults change)
    block: str = ""
    block_after: int = 0
    block_seconds: float = 0.0
    seed: int = 0

    @classmethod
    def from_dict(cls, d: dict) -> FaultConfig:
        """The settings of a JSON object; ValueError naming the field that is wrong."""
        if not isinstance(d, dict):
            raise ValueError("fault settings: expected a JSON object of FaultConfig fields")
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown fault settings: {', '.join(map(repr, sorted(unknown)))}")
        if d.get("block", "") not in BLOCKS:
            raise ValueError(f"block {d['block']!r}: use one of {', '.join(BLOCKS)}")
        for f in fields(cls):
            value = d.get(f.name, f.default)
            if isinstance(f.default, float):
                top = 1.0 if f.name in RATES else MAX_FAULT_NUMBER
                if (isinstance(value, bool) or not isinstance(value, (int, float))
                        or not 0 <= value <= top):
                    raise ValueError(f"{f.name} {value!r:.40}: expected a number in 0..{top:g}")
            elif isinstance(f.default, int) and (type(value) is not int
                                                 or not 0 <= value < 2 ** 63):
                raise ValueError(f"{f.name} {value!r:.40}: expected a whole number >= 0")
        return cls(**d)


class _LRU:
    def __init__(self, size: int) -> None:
        self.size = size
        self.data: OrderedDict = OrderedDict()
        self.lock = threading.Lock()

    def get(self, key):
        with self.lock:
            if key in self.data:
                self.data.move_to_end(key)
                return self.data[key]
        return None

    def put(self, key, value) -> None:
        with self.lock:
            self.data[key] = value
            self.data.move_to_end(key)
            while len(self.data) > self.size:
                self.data.popitem(last=False)


class CityService:
    """What the server serves: replies and tiles of a city, cached."""

    def __init__(self, city: City, cache_dir: str | Path | None = None,
                 render_workers: int = 0) -> None:
        """``render_workers`` > 0: panoramas are rendered in that many processes (each
        holds its own copy of the city), so rendering scales with the cores."""
        self.city = city
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self._pool = None
        if render_workers > 0:
            self._pool = city_pool(city.config, render_workers)
        self._meta = _LRU(8192)
        self._tiles = _LRU(1024)  # (pano, zoom) -> {(x, y): jpeg bytes}
        self._locks: dict[tuple, threading.Lock] = {}
        self._locks_guard = threading.Lock()
        self._black = cv2.imencode(".jpg", np.zeros((512, 512, 3), np.uint8))[1].tobytes()

    def _lock(self, key: tuple) -> threading.Lock:
        with self._locks_guard:
            return self._locks.setdefault(key, threading.Lock())

    def metadata(self, pano_id: str) -> sv.PanoMetadata | None:
        if pano_id not in self.city.nodes:
            return None
        meta = self._meta.get(pano_id)
        if meta is None:
            with self._lock(("meta", pano_id)):
                meta = self._meta.get(pano_id) or self.city.metadata(pano_id)
                self._meta.put(pano_id, meta)
        return meta

    def photometa(self, pano_id: str | None) -> bytes:
        key = ("reply", pano_id)
        body = self._meta.get(key)
        if body is None:  # serialising the reply costs more than serving it: keep it
            meta = self.metadata(pano_id) if pano_id else None
            body = sv.write_photometa(meta, pano_id or "").encode()
            self._meta.put(key, body)
        return body

    def search(self, lat: float, lng: float, radius: float, callback: str | None) -> str:
        pano = self.city.nearest(lat, lng, radius)
        return sv.write_search(self.metadata(pano) if pano else None, callback)

    def tile(self, pano_id: str, x: int, y: int, zoom: int) -> bytes:
        """A 512x512 JPEG; all black where the panorama has no such tile, like the real one."""
        if pano_id not in self.city.nodes or not 0 <= zoom <= MAX_ZOOM:
            return self._black
        tiles = self._tiles.get((pano_id, zoom))
        if tiles is None:
            with self._lock(("tiles", pano_id, zoom)):
                tiles = self._tiles.get((pano_id, zoom)) or self._render_tiles(pano_id, zoom)
                self._tiles.put((pano_id, zoom), tiles)
        return tiles.get((x, y), self._black)

    def _render_tiles(self, pano_id: str, zoom: int) -> dict[tuple[int, int], bytes]:
        folder = self.cache_dir / "tiles" / pano_id / str(zoom) if self.cache_dir else None
        if folder is not None and (folder / "done").exists():
            grid = TileGrid(*self.city.metadata_sizes(pano_id)[zoom])
            return {(x, y): (folder / f"{x}_{y}.jpg").read_bytes() for x, y in grid.tiles()}
        if self._pool is not None:  # another process renders: one panorama per core
            out = self._pool.submit(run_in_worker, render_tiles, pano_id, zoom).result()
        else:
            out = render_tiles(self.city, pano_id, zoom)
        if folder is not None:
            for (x, y), data in out.items():
                atomic_write_bytes(folder / f"{x}_{y}.jpg", data)
            atomic_write_bytes(folder / "done", b"")
        return out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None


def render_tiles(city: City, pano_id: str, zoom: int) -> dict[tuple[int, int], bytes]:
    """The JPEG tiles of one panorama at one zoom, as the server sends them."""
    width, height = city.metadata_sizes(pano_id)[zoom]
    grid = TileGrid(width, height)
    image = city.render(pano_id, zoom)
    ts = grid.tile_size
    # past the right edge the server repeats the panorama's start (as the real one
    # does); below the bottom it is black
    cols = np.arange(grid.cols * ts) % width
    padded = np.zeros((grid.rows * ts, grid.cols * ts, 3), np.uint8)
    padded[:height] = image[:, cols]
    out = {}
    for x, y in grid.tiles():
        tile = padded[y * ts:(y + 1) * ts, x * ts:(x + 1) * ts]
        out[(x, y)] = cv2.imencode(".jpg", tile, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    return out


class _Faults:
    def __init__(self, config: FaultConfig) -> None:
        self.lock = threading.Lock()
        self.set(config)

    def set(self, config: FaultConfig) -> None:
        with self.lock:
            self.config = config
            self.rng = random.Random(config.seed)
            self.recent: deque[float] = deque()
            self.count = 0
            self.block_since: float | None = None
            self.pushback_until = 0.0

    def draw(self) -> tuple[str | None, float]:
        """The fault for the next request (or None) and its added latency."""
        with self.lock:
            c = self.config
            now = time.monotonic()
            delay = c.latency + (self.rng.uniform(0, c.latency_jitter) if c.latency_jitter else 0)
            self.count += 1
            if c.block and self.count > c.block_after:
                if self.block_since is None:
                    self.block_since = now
                if not c.block_seconds or now - self.block_since < c.block_seconds:
                    return f"block-{c.block}", delay
            if c.pushback_rps > 0:
                self.recent.append(now)
                while self.recent and self.recent[0] < now - 1.0:
                    self.recent.popleft()
                if len(self.recent) > c.pushback_rps:
                    self.pushback_until = now + c.pushback_seconds
                if now < self.pushback_until:
                    return "pushback", delay
            u = self.rng.random()
            for name, rate in (("drop", c.drop_rate), ("error", c.error_rate),
                               ("429", c.rate_429), ("truncate", c.truncate_rate)):
                if u < rate:
                    return name, delay
                u -= rate
            return None, delay


class StreetViewServer:
    """The loopback server. ``with StreetViewServer(city) as server: server.url``."""

    def __init__(self, city: City, port: int = 0, faults: FaultConfig | None = None,
                 cache_dir: str | Path | None = None, log_limit: int = 1_000_000,
                 render_workers: int = 0, protocol: str = "current") -> None:
        """``protocol`` "current": the requests of today's service only (streetlevel
        0.12.13's formats and headers); anything older gets what the real service answers
        it, the empty record. "old": the service as it was before (the JSONP search, the
        ``!4m57`` metadata without headers), which today's requests do not reach."""
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol {protocol!r}: use one of {', '.join(PROTOCOLS)}")
        self.protocol = protocol
        self.service = CityService(city, cache_dir, render_workers)
        self.faults = _Faults(faults or FaultConfig())
        self.log: deque[dict] = deque(maxlen=log_limit)
        self._log_lock = threading.Lock()
        handler = _make_handler(self)
        self.httpd = ThreadingHTTPServer(("127.0.0.1", port), handler)
        self.httpd.daemon_threads = True
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return self.httpd.server_address[1]

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> StreetViewServer:
        self._thread = threading.Thread(target=self.httpd.serve_forever, daemon=True,
                                        name="perloc-streetview")
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self.httpd.serve_forever()

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self.service.close()

    def __enter__(self) -> StreetViewServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def record(self, entry: dict) -> None:
        with self._log_lock:
            self.log.append(entry)

    def requests(self) -> list[dict]:
        with self._log_lock:
            return list(self.log)


def _make_handler(server: StreetViewServer):
    service = server.service

    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"
        server_version = "perloc-streetview/1"
        # Headers and body go out in separate writes; with Nagle's algorithm the body then
        # waits for the client's delayed ACK (~40 ms on Linux) on every keep-alive reply.
        disable_nagle_algorithm = True

        def log_message(self, format: str, *args) -> None:  # noqa: A002 - silence stderr
            pass

        def _send(self, status: int, body: bytes, ctype: str, headers: dict | None = None,
                  truncate: bool = False) -> None:
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            for name, value in (headers or {}).items():
                self.send_header(name, value)
            self.send_header("Content-Length", str(len(body)))
            if truncate:
                self.send_header("Connection", "close")
            self.end_headers()
            self.wfile.write(body[: len(body) // 2] if truncate else body)
            if truncate:
                self.close_connection = True

        def do_POST(self) -> None:  # noqa: N802 - http.server's name
            path = urlsplit(self.path).path
            length = self.headers.get("Content-Length") or "0"
            if not (length.isascii() and length.isdigit() and int(length) <= MAX_BODY):
                self._send(400, f"bad request: Content-Length {length[:40]!r}: expected "
                                f"0..{MAX_BODY} bytes".encode(), "text/plain",
                           {"Connection": "close"})  # the body cannot be skipped
                return
            body = self.rfile.read(int(length)) if int(length) else b""
            if path == "/_perloc/faults":
                try:
                    config = FaultConfig.from_dict(json.loads(body or b"{}"))
                except (ValueError, TypeError, RecursionError) as exc:
                    self._send(400, str(exc).encode(), "text/plain")
                    return
                server.faults.set(config)
                self._send(200, json.dumps(asdict(config)).encode(), "application/json")
            elif path == "/_perloc/log/clear":
                with server._log_lock:
                    server.log.clear()
                self._send(200, b"{}", "application/json")
            else:
                self._serve("POST", body)

        def do_GET(self) -> None:  # noqa: N802 - http.server's name
            if urlsplit(self.path).path.startswith("/_perloc/"):
                self._control(urlsplit(self.path).path)
                return
            self._serve("GET")

        def _serve(self, method: str, body: bytes = b"") -> None:
            split = urlsplit(self.path)
            query = {k: v[0] for k, v in parse_qs(split.query).items()}
            kind = KINDS.get((method, split.path), "other")
            fault, delay = server.faults.draw()
            entry = {"t": time.time(), "kind": kind, "method": method, "path": self.path,
                     "fault": fault, "headers": {h: self.headers[h] for h in LOGGED_HEADERS
                                                 if h in self.headers}}
            server.record(entry)
            if delay > 0:
                time.sleep(delay)
            if fault == "drop":
                self.close_connection = True
                try:
                    self.connection.shutdown(2)
                except OSError:
                    pass
                return
            if fault == "error":
                self._send(503 if len(server.log) % 2 else 500, b"server error", "text/plain")
                return
            if fault == "429":
                self._send(429, b"Too Many Requests", "text/plain", {"Retry-After": "1"})
                return
            if fault == "pushback":
                self._send(200, PUSHBACK_PAGE.encode(), "text/html; charset=UTF-8")
                return
            if fault == "block-403":
                self._send(403, FORBIDDEN_PAGE.encode(), "text/html; charset=UTF-8")
                return
            if fault in ("block-sorry", "block-consent"):
                target = SORRY_URL if fault == "block-sorry" else CONSENT_URL
                self._send(302, b"", "text/html; charset=UTF-8",
                           {"Location": target.format(quote(self.path, safe=""))})
                return
            try:
                status, reply, ctype = self._answer(kind, query, body)
            except (ValueError, KeyError, sv.ReplyError) as exc:
                status, reply, ctype = 400, f"bad request: {exc}".encode(), "text/plain"
            self._send(status, reply, ctype, truncate=fault == "truncate")

        def _answer(self, kind: str, query: dict, body: bytes) -> tuple[int, bytes, str]:
            current = server.protocol == "current"
            if kind == "photometa":
                pb = query.get("pb", "")
                pano_id = sv.pb_pano_id(pb)
                if sv.pb_is_current(pb) != current:
                    # a request in the other era's format: the service's empty record
                    # (streetlevel issue #40), not an error page
                    return 200, sv.write_photometa(None, pano_id or "").encode(), JSON
                return 200, service.photometa(pano_id), JSON
            if kind == "search":  # POST, JSON array body
                if not current:
                    return 404, b"not found", "text/plain"
                position = sv.search_body_position(body)
                if position is None:
                    raise ValueError("no position in the search body")
                return 200, service.search(*position, None).encode(), JSON_PROTOBUF
            if kind == "search-jsonp":  # the GET form
                callback = query.get("callback", sv.JSONP_CALLBACK)
                if current:  # answered, but with nothing
                    return 200, sv.write_search(None, callback).encode(), JAVASCRIPT
                position = sv.pb_search_position(query.get("pb", ""))
                if position is None:
                    raise ValueError("no position in pb")
                return 200, service.search(*position, callback).encode(), JAVASCRIPT
            if kind == "tile":
                data = service.tile(query["panoid"], int(query["x"]), int(query["y"]),
                                    int(query["zoom"]))
                return 200, data, "image/jpeg"
            return 404, b"not found", "text/plain"

        def _control(self, path: str) -> None:
            if path == "/_perloc/faults":
                body = json.dumps(asdict(server.faults.config)).encode()
            elif path == "/_perloc/log":
                body = json.dumps(server.requests()).encode()
            else:
                self._send(404, b"not found", "text/plain")
                return
            self._send(200, body, "application/json")

    return Handler
