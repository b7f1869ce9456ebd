"""The crawler's transport: polite, retrying HTTP against a street-view service.

- A shared pace (requests per second) that adapts, additive increase and
  multiplicative decrease: halved on push-back, eased by 15% on 5xx, then raised
  again slowly after successes; at most ``max_rate`` (5 requests per second by
  default for a remote service; a loopback server is not capped).
- Push-back pauses, it never fails a panorama: an HTML page where data was
  expected (captcha, consent), HTTP 403, a redirect to ``/sorry/`` or to a
  consent page, and HTTP 429 (its ``Retry-After`` honoured) pause every request
  for a while, longer each time; the request is then tried again, without using
  up its retries. A block that lasts longer than ``max_pause`` raises
  :class:`Blocked`, and the crawler stops with its queue intact.
- Retries with exponential backoff and full jitter, per-request timeouts, for
  failures that may pass (5xx, dropped or cut-short replies); 400 and 404 are
  final.
- Validation: a tile must decode to the expected size.
- A bound on requests in flight.
"""

from __future__ import annotations

import http.client
import math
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


class RequestRejected(FetchError):
    """The service answered that it does not know the request (HTTP 400, 404, 405)."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


class Blocked(PerlocError):
    """The service has refused every request for longer than ``max_pause``."""

    exit_code = 3


class TransportError(Exception):
    """The connection failed: refused, reset, dropped, timed out or cut short."""


@dataclass
class Reply:
    status: int
    content_type: str
    content: bytes
    headers: dict = field(default_factory=dict)  # Location, Retry-After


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

    def request(self, url: str, headers: dict | None = None, body: bytes | None = None) -> Reply:
        """GET ``url`` (POST when there is a ``body``); redirects are not followed: a
        redirect to a captcha or consent page is the service's answer."""
        parts = urlsplit(url)
        path = parts.path + (f"?{parts.query}" if parts.query else "")
        conn = self._connection(parts.scheme, parts.netloc)
        try:
            conn.request("GET" if body is None else "POST", path, body=body,
                         headers={**self.headers, **(headers or {})})
            reply = conn.getresponse()
            data = reply.read()
            if reply.getheader("Connection", "").lower() == "close":
                conn.close()
            return Reply(reply.status, reply.getheader("Content-Type", ""), data,
                         {k: reply.getheader(k) for k in ("Location", "Retry-After")
                          if reply.getheader(k) is not None})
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


class _PushBack(Exception):
    """The service refuses to answer for now: pause, then ask again."""

    def __init__(self, reason: str, retry_after: float | None = None) -> None:
        super().__init__(reason)
        self.retry_after = retry_after


class _Final(Exception):
    """A reply that another try would not change (400, 404, 405)."""

    def __init__(self, reason: str, status: int) -> None:
        super().__init__(reason)
        self.status = status


LOOPBACK = ("127.0.0.1", "localhost", "::1", "[::1]")
REMOTE_MAX_RATE = 5.0  # requests per second against a remote service (raise at your risk)


def _retry_after(value: str | None) -> float | None:
    try:
        return max(0.0, float(value)) if value is not None else None
    except ValueError:
        return None  # an HTTP date: the usual pause instead


def _is_block_redirect(location: str) -> bool:
    """A redirect to the captcha (``/sorry/``) or a consent page."""
    parts = urlsplit(location)
    return "/sorry/" in parts.path or parts.netloc.startswith("consent.")


@dataclass
class ClientConfig:
    photometa_base: str = sv.DEFAULT_BASES["photometa"]
    search_base: str = sv.DEFAULT_BASES["search"]
    tiles_base: str = sv.DEFAULT_BASES["tiles"]
    max_requests: int = 16  # requests in flight at once
    # requests per second at most: "auto" = REMOTE_MAX_RATE against a remote service and
    # no cap against a loopback server (perloc sim serve); None = no cap
    max_rate: float | str | None = "auto"
    min_rate: float = 1.0  # the pace never drops below this
    timeout: float = 20.0
    retries: int = 8
    backoff: float = 0.25  # first backoff, seconds; doubles per retry
    max_backoff: float = 10.0
    max_pause: float = 600.0  # seconds a block may last before the crawl stops
    user_agent: str = sv.USER_AGENT
    seed: int = 0

    @classmethod
    def for_base(cls, base: str, **kw) -> ClientConfig:
        """All endpoints at one base URL (the loopback server, a mirror)."""
        return cls(photometa_base=base, search_base=base, tiles_base=base, **kw)

    def rate_cap(self) -> float | None:
        """``max_rate`` with "auto" resolved."""
        if self.max_rate != "auto":
            return self.max_rate
        hosts = {urlsplit(b).hostname for b in (self.photometa_base, self.search_base,
                                                 self.tiles_base)}
        return None if hosts <= set(LOOPBACK) else REMOTE_MAX_RATE


@dataclass
class ClientStats:
    requests: int = 0
    retries: int = 0
    pushbacks: int = 0  # replies that were push-back
    pauses: int = 0  # the pauses they led to (replies to requests already in flight: one)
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
        """Until this request's turn; a pause begun while it waited holds it too."""
        while True:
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
            with self._lock:
                if self.pause_until <= start:
                    return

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
        self.http = _Connections(c.timeout, c.user_agent)
        self.pacer = Pacer(c.rate_cap(), c.min_rate)
        self.slots = threading.BoundedSemaphore(c.max_requests)
        self.stats = ClientStats()
        self._stats_lock = threading.Lock()
        self._rng = random.Random(c.seed)
        self._block_lock = threading.Lock()
        self._blocked_since: float | None = None  # the first push-back since a success
        self._block_reason = ""
        self._pause = 0.0
        self._paused_at = -math.inf  # when the last pause began
        self.search_form = "post"  # "get" once the POST form has been refused (404/405)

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

    # -- push-back: one state for every thread ---------------------------------------

    def _check_blocked(self) -> None:
        with self._block_lock:
            since = self._blocked_since
            if since is not None and time.monotonic() - since > self.config.max_pause:
                raise Blocked(f"the service has refused every request for more than "
                              f"{self.config.max_pause:g} s ({self._block_reason})")

    def _pushed_back(self, exc: _PushBack, sent: float) -> None:
        """Pause every request, longer after each push-back in a row (1, 2, 4 ... 60 s).
        A reply to a request sent before the pause under way began is that same push-back
        (up to ``max_requests`` of them arrive together): it neither lengthens the pause
        nor slows the pace again."""
        self._count(pushbacks=1)
        with self._block_lock:
            now = time.monotonic()
            if self._blocked_since is None:
                self._blocked_since = now
            self._block_reason = str(exc)
            if sent < self._paused_at:
                return
            self._paused_at = now
            self._pause = min(60.0, max(1.0, 2 * self._pause))
            pause = max(self._pause, exc.retry_after or 0.0)
            # never pause past the moment the block would stop the crawl
            pause = min(pause, max(0.0, self._blocked_since + self.config.max_pause - now)
                        + 0.05)
        self._count(pauses=1)
        self.pacer.slow_down(pause, 0.5)

    def _answered(self) -> None:
        if self._blocked_since is not None:
            with self._block_lock:
                self._blocked_since, self._pause = None, 0.0

    def _request(self, url: str, what: str, parse: Callable[[Reply], T],
                 headers: dict | None = None, body: bytes | None = None) -> T:
        c = self.config
        last = "no attempt"
        attempt = 0
        while attempt <= c.retries:
            if attempt:
                self._count(retries=1)
                delay = min(c.max_backoff, c.backoff * 2 ** (attempt - 1))
                time.sleep(self._rng.uniform(0, delay) + delay / 2)
            self._check_blocked()
            self.pacer.wait()
            try:
                with self.slots:
                    self._count(requests=1)
                    sent = time.monotonic()
                    reply = self.http.request(url, headers, body)
                result = self._check(reply, parse)
            except _PushBack as exc:
                last = str(exc)
                self._pushed_back(exc, sent)
                continue  # a pause, not a failed attempt
            except _Final as exc:
                self._count(failures=1)
                raise RequestRejected(f"{what}: {exc}", exc.status) from None
            except _Retry as exc:
                last = str(exc)
                if exc.slow_down < 1:
                    self.pacer.slow_down(0.0, exc.slow_down)
                attempt += 1
                continue
            except TransportError as exc:
                last = str(exc)
                attempt += 1
                continue
            self._answered()
            self.pacer.speed_up()
            return result
        self._count(failures=1)
        raise FetchError(f"{what}: failed after {c.retries + 1} attempts ({last})")

    def _check(self, reply: Reply, parse: Callable[[Reply], T]) -> T:
        status = reply.status
        if status == 429:
            self._count(throttled=1)
            raise _PushBack("HTTP 429", _retry_after(reply.headers.get("Retry-After")))
        if status == 403:
            raise _PushBack("HTTP 403 Forbidden")
        if 300 <= status < 400:
            location = reply.headers.get("Location", "")
            if _is_block_redirect(location):
                raise _PushBack(f"HTTP {status} to {urlsplit(location).netloc}"
                                f"{urlsplit(location).path}")
            raise _Retry(f"HTTP {status} to {location or 'nowhere'}")
        if status in (400, 404, 405):
            raise _Final(f"HTTP {status}: the service does not know this request", status)
        if status >= 500:
            # an overloaded or failing server: ease off a little
            self._count(throttled=1)
            raise _Retry(f"HTTP {status}", slow_down=0.85)
        if status != 200:
            raise _Retry(f"HTTP {status}")
        ctype = reply.content_type
        if "html" in ctype or sv._HTML.match(reply.content[:64].decode("latin-1")):
            raise _PushBack("a captcha or consent page instead of data")
        try:
            return parse(reply)
        except sv.PushBackError:
            raise _PushBack("a captcha or consent page instead of data") from None
        except (sv.ReplyError, PanoramaError) as exc:
            # a cut-off or garbled body: the transport's fault far more often than the data's
            raise _Retry(str(exc)) from None

    def metadata(self, pano_id: str) -> sv.SearchResult:
        url = sv.photometa_url(pano_id, base=self.config.photometa_base)
        return self._request(url, f"metadata of {pano_id}",
                             lambda r: sv.parse_photometa(r.content), sv.PHOTOMETA_HEADERS)

    def search(self, lat: float, lng: float, radius: float) -> sv.SearchResult:
        """The nearest panorama: the POST form, or the JSONP GET where POST is refused."""
        what = f"search at {lat},{lng}"
        if self.search_form == "post":
            url, body = sv.search_request(lat, lng, radius, base=self.config.search_base)
            try:
                return self._request(url, what, lambda r: sv.parse_search(r.content),
                                     sv.SEARCH_HEADERS, body)
            except RequestRejected as exc:
                if exc.status not in (404, 405):
                    raise
                self.search_form = "get"
        url = sv.search_url(lat, lng, radius, base=self.config.search_base)
        return self._request(url, what, lambda r: sv.parse_search(r.content),
                             sv.PHOTOMETA_HEADERS)

    def tile(self, pano_id: str, x: int, y: int, zoom: int, tile_size: int = 512) -> np.ndarray:
        url = sv.tile_url(pano_id, x, y, zoom, base=self.config.tiles_base)
        name = f"tile x={x} y={y} zoom={zoom} of {pano_id}"
        return self._request(url, name, lambda r: decode_tile(r.content, tile_size, name),
                             sv.TILE_HEADERS)
