"""The crawler's transport: polite, retrying HTTP against a street-view service.

- A shared pace (requests per second) that adapts, additive increase and
  multiplicative decrease: halved (with a pause) on push-back (an HTML
  captcha/consent page with HTTP 200) and HTTP 429, eased by 15% on 5xx, then
  raised again slowly after successes.
- Retries with exponential backoff and full jitter, per-request timeouts.
- Validation: a reply that is an HTML page is push-back and never parsed as
  data; a tile must decode to the expected size.
- A bound on requests in flight.
"""

from __future__ import annotations

import http.client
import random
import ssl
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar
from urllib.parse import urlsplit

import numpy as np

from perloc.collect import streetview as sv
from perloc.collect.panorama import PanoramaError, decode_tile
from perloc.errors import PerlocError

T = TypeVar("T")


class FetchError(PerlocError):
    """A request that kept failing after every retry."""


class TransportError(Exception):
    """The connection failed: refused, reset, dropped, timed out or cut short."""


@dataclass
class Reply:
    status: int
    content_type: str
    content: bytes


class _Connections:
    """Keep-alive HTTP/1.1 connections, one per thread and host.

    The standard library's client costs a fraction of a millisecond per request;
    at hundreds of requests per second the per-request cost of heavier clients
    (and the lock of a shared pool) is what limits a crawl on two cores.
    """

    def __init__(self, timeout: float, user_agent: str) -> None:
        self.timeout = timeout
        self.headers = {"User-Agent": user_agent, "Accept-Encoding": "identity",
                        "Connection": "keep-alive"}
        self._local = threading.local()
        self._all: list[http.client.HTTPConnection] = []
        self._lock = threading.Lock()
        self._ssl = ssl.create_default_context()

    def _connection(self, scheme: str, netloc: str) -> http.client.HTTPConnection:
        pool = getattr(self._local, "pool", None)
        if pool is None:
            pool = self._local.pool = {}
        conn = pool.get((scheme, netloc))
        if conn is None:
            if scheme == "https":
                conn = http.client.HTTPSConnection(netloc, timeout=self.timeout,
                                                   context=self._ssl)
            else:
                conn = http.client.HTTPConnection(netloc, timeout=self.timeout)
            pool[(scheme, netloc)] = conn
            with self._lock:
                self._all.append(conn)
        return conn

    def get(self, url: str) -> Reply:
        parts = urlsplit(url)
        path = parts.path + (f"?{parts.query}" if parts.query else "")
        conn = self._connection(parts.scheme, parts.netloc)
        try:
            conn.request("GET", path, headers=self.headers)
            reply = conn.getresponse()
            body = reply.read()
            if reply.getheader("Connection", "").lower() == "close":
                conn.close()
            return Reply(reply.status, reply.getheader("Content-Type", ""), body)
        except (http.client.HTTPException, OSError) as exc:  # timeouts are OSErrors
            conn.close()  # a fresh connection next time
            name = type(exc).__name__
            raise TransportError(f"{name}: {exc}" if str(exc) else name) from None

    def close(self) -> None:
        with self._lock:
            for conn in self._all:
                conn.close()
            self._all.clear()


class _Retry(Exception):
    """A failure worth another try; ``slow_down`` when the server asked for less traffic."""

    def __init__(self, reason: str, slow_down: float = 1.0) -> None:
        super().__init__(reason)
        self.slow_down = slow_down  # factor for the pace: 1 = unchanged


@dataclass
class ClientConfig:
    photometa_base: str = sv.DEFAULT_BASES["photometa"]
    search_base: str = sv.DEFAULT_BASES["search"]
    tiles_base: str = sv.DEFAULT_BASES["tiles"]
    max_requests: int = 16  # requests in flight at once
    max_rate: float | None = None  # requests per second at most (None: only the bound above)
    min_rate: float = 1.0  # the pace never drops below this
    timeout: float = 20.0
    retries: int = 8
    backoff: float = 0.25  # first backoff, seconds; doubles per retry
    max_backoff: float = 10.0
    seed: int = 0

    @classmethod
    def for_base(cls, base: str, **kw) -> ClientConfig:
        """All endpoints at one base URL (the loopback server, a mirror)."""
        return cls(photometa_base=base, search_base=base, tiles_base=base, **kw)


@dataclass
class ClientStats:
    requests: int = 0
    retries: int = 0
    pushbacks: int = 0
    throttled: int = 0  # 429 and 5xx
    failures: int = 0
    started: float = field(default_factory=time.monotonic)

    def rate(self) -> float:
        return self.requests / max(time.monotonic() - self.started, 1e-9)


class Pacer:
    """Spaces requests to a target rate that adapts (AIMD). ``rate None`` = no spacing."""

    def __init__(self, max_rate: float | None, min_rate: float = 1.0) -> None:
        self.max_rate = max_rate
        self.min_rate = min_rate
        self.rate: float | None = max_rate
        self._next = 0.0
        self._lock = threading.Lock()
        self._recent: deque[float] = deque()
        self.pause_until = 0.0

    def wait(self) -> None:
        with self._lock:
            now = time.monotonic()
            start = max(now, self._next, self.pause_until)
            if self.rate:
                self._next = start + 1.0 / self.rate
            self._recent.append(start)
            while self._recent and self._recent[0] < now - 2.0:
                self._recent.popleft()
        delay = start - time.monotonic()
        if delay > 0:
            time.sleep(delay)

    def observed_rate(self) -> float:
        with self._lock:
            if len(self._recent) < 2:
                return self.rate or 10.0
            span = max(self._recent[-1] - self._recent[0], 0.25)
            return len(self._recent) / span

    def slow_down(self, pause: float, factor: float = 0.5) -> None:
        """Cut the pace (from what was really sent) by ``factor`` and pause for a moment."""
        current = self.observed_rate() if self.rate is None else self.rate
        with self._lock:
            self.rate = max(self.min_rate, current * factor)
            self.pause_until = max(self.pause_until, time.monotonic() + pause)

    def speed_up(self) -> None:
        """After a success: a small step back towards the maximum (additive increase)."""
        with self._lock:
            if self.rate is None:
                return
            self.rate += max(0.25, self.rate * 0.01)
            if self.max_rate is not None:
                self.rate = min(self.rate, self.max_rate)
            elif self.rate > 1000:
                self.rate = None


class StreetViewClient:
    def __init__(self, config: ClientConfig | None = None) -> None:
        self.config = c = config or ClientConfig()
        self.http = _Connections(c.timeout, "perloc (place-recognition dataset builder)")
        self.pacer = Pacer(c.max_rate, c.min_rate)
        self.slots = threading.BoundedSemaphore(c.max_requests)
        self.stats = ClientStats()
        self._stats_lock = threading.Lock()
        self._rng = random.Random(c.seed)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> StreetViewClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _count(self, **kw: int) -> None:
        with self._stats_lock:
            for k, v in kw.items():
                setattr(self.stats, k, getattr(self.stats, k) + v)

    def _request(self, url: str, what: str, parse: Callable[[Reply], T]) -> T:
        c = self.config
        last = "no attempt"
        for attempt in range(c.retries + 1):
            if attempt:
                self._count(retries=1)
                delay = min(c.max_backoff, c.backoff * 2 ** (attempt - 1))
                time.sleep(self._rng.uniform(0, delay) + delay / 2)
            self.pacer.wait()
            try:
                with self.slots:
                    self._count(requests=1)
                    reply = self.http.get(url)
                result = self._check(reply, parse)
            except _Retry as exc:
                last = str(exc)
                if exc.slow_down < 1:
                    pause = min(c.max_backoff, c.backoff * 2 ** attempt) if exc.slow_down <= 0.5 \
                        else 0.0
                    self.pacer.slow_down(pause, exc.slow_down)
                continue
            except TransportError as exc:
                last = str(exc)
                continue
            self.pacer.speed_up()
            return result
        self._count(failures=1)
        raise FetchError(f"{what}: failed after {c.retries + 1} attempts ({last})")

    def _check(self, reply: Reply, parse: Callable[[Reply], T]) -> T:
        status = reply.status
        if status == 429:
            self._count(throttled=1)
            raise _Retry("HTTP 429", slow_down=0.5)
        if status >= 500:
            # an overloaded or failing server: ease off a little
            self._count(throttled=1)
            raise _Retry(f"HTTP {status}", slow_down=0.85)
        if status != 200:
            raise _Retry(f"HTTP {status}")
        ctype = reply.content_type
        if "html" in ctype or sv._HTML.match(reply.content[:64].decode("latin-1")):
            self._count(pushbacks=1)
            raise _Retry("push-back page (captcha/consent) instead of data", slow_down=0.5)
        try:
            return parse(reply)
        except sv.PushBackError:
            self._count(pushbacks=1)
            raise _Retry("push-back page instead of data", slow_down=0.5) from None
        except (sv.ReplyError, PanoramaError) as exc:
            # a cut-off or garbled body: the transport's fault far more often than the data's
            raise _Retry(str(exc)) from None

    def metadata(self, pano_id: str) -> sv.SearchResult:
        url = sv.photometa_url(pano_id, base=self.config.photometa_base)
        return self._request(url, f"metadata of {pano_id}", lambda r: sv.parse_photometa(r.content))

    def search(self, lat: float, lng: float, radius: float) -> sv.SearchResult:
        url = sv.search_url(lat, lng, radius, base=self.config.search_base)
        return self._request(url, f"search at {lat},{lng}", lambda r: sv.parse_search(r.content))

    def tile(self, pano_id: str, x: int, y: int, zoom: int, tile_size: int = 512) -> np.ndarray:
        url = sv.tile_url(pano_id, x, y, zoom, base=self.config.tiles_base)
        name = f"tile x={x} y={y} zoom={zoom} of {pano_id}"
        return self._request(url, name, lambda r: decode_tile(r.content, tile_size, name))
