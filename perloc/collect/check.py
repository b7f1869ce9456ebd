"""``perloc collect --check``: does the service still speak the protocol perloc speaks?

Three requests, as a crawl sends them: a search by position, the metadata of the
panorama it finds, and one tile of it. Each is reported with whether the service was
reachable, the HTTP outcome, which parsed fields are present, and a verdict; the
overall verdict is "protocol ok", "format out of date: ...", "blocked" or
"unreachable: ...". Run it before a crawl: a service that has moved on answers old
requests with empty records, which a crawl would only notice as a dataset that never
grows past its seeds.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from perloc.collect import streetview as sv
from perloc.collect.client import (
    Blocked,
    ClientConfig,
    FetchError,
    RequestRejected,
    StreetViewClient,
)

DEFAULT_SEED = (50.0870, 14.4208)  # Prague's Old Town; also the synthetic city's corner
OK, OUT_OF_DATE, BLOCKED, UNREACHABLE = "ok", "format out of date", "blocked", "unreachable"


@dataclass
class RequestCheck:
    name: str
    verdict: str  # OK, OUT_OF_DATE, BLOCKED, UNREACHABLE
    detail: str
    fields: list[str] = field(default_factory=list)  # parsed fields present

    def line(self) -> str:
        present = f" [{', '.join(self.fields)}]" if self.fields else ""
        return f"{self.name:9s} {self.verdict}: {self.detail}{present}"


@dataclass
class CheckReport:
    checks: list[RequestCheck]

    @property
    def verdict(self) -> str:
        verdicts = [c.verdict for c in self.checks]
        if all(v == OK for v in verdicts):
            return "protocol ok"
        if BLOCKED in verdicts:
            return BLOCKED
        bad = next(c for c in self.checks if c.verdict != OK)
        return f"{bad.verdict}: {bad.name}: {bad.detail}"

    @property
    def exit_code(self) -> int:
        """0 when all three work, 3 when blocked, 1 otherwise."""
        v = self.verdict
        return 0 if v == "protocol ok" else 3 if v == BLOCKED else 1

    def text(self) -> str:
        return "\n".join([c.line() for c in self.checks] + [f"verdict: {self.verdict}"])


def _failure(name: str, exc: Exception) -> RequestCheck:
    if isinstance(exc, Blocked):
        return RequestCheck(name, BLOCKED, str(exc))
    if isinstance(exc, RequestRejected):
        return RequestCheck(name, OUT_OF_DATE, f"HTTP {exc.status}: the service does not "
                                               "know the request")
    if isinstance(exc, FetchError):
        text = str(exc)
        if "Error" in text and ("Connection" in text or "timed out" in text
                                or "Name or service" in text):
            return RequestCheck(name, UNREACHABLE, text)
        return RequestCheck(name, OUT_OF_DATE, f"unreadable replies: {text}")
    raise exc


def _fields(meta: sv.PanoMetadata) -> list[str]:
    have = {"position": True, "date": meta.year is not None,
            "image sizes": bool(meta.image_sizes), "links": bool(meta.links),
            "history": bool(meta.history), "depth": meta.depth_payload is not None}
    return [name for name, ok in have.items() if ok]


def check_service(config: ClientConfig, lat: float = DEFAULT_SEED[0],
                  lng: float = DEFAULT_SEED[1], radius: float = 50.0) -> CheckReport:
    """Search at (lat, lng), read the metadata of what it finds, fetch one tile."""
    # a check answers in seconds: few retries, a short pause before a block is a block
    config = replace(config, retries=min(config.retries, 2), backoff=min(config.backoff, 0.25),
                     max_pause=min(config.max_pause, 20.0))
    checks: list[RequestCheck] = []
    with StreetViewClient(config) as client:
        try:
            found = client.search(lat, lng, radius)
        except (FetchError, Blocked) as exc:
            checks.append(_failure("search", exc))
            found = None
        if found is not None:
            if found.status is sv.Status.FOUND and found.pano is not None:
                form = ("POST" if client.search_form == "post" else
                        "the JSONP GET answered; the current POST form was refused")
                verdict = OK if client.search_form == "post" else OUT_OF_DATE
                checks.append(RequestCheck("search", verdict,
                                           f"panorama {found.pano.pano_id} ({form})",
                                           _fields(found.pano)))
            else:
                checks.append(RequestCheck(
                    "search", OUT_OF_DATE,
                    f"no panorama within {radius:g} m of {lat},{lng} ({found.message}); "
                    "if there is Street View here, the request format is out of date"))
        pano_id = found.pano.pano_id if found is not None and found.pano else None
        if pano_id is None:
            checks.append(RequestCheck("metadata", OUT_OF_DATE, "not tried: no panorama"))
            checks.append(RequestCheck("tile", OUT_OF_DATE, "not tried: no panorama"))
            return CheckReport(checks)
        meta = None
        try:
            result = client.metadata(pano_id)
            if result.status is sv.Status.FOUND and result.pano is not None:
                meta = result.pano
                missing = {"image sizes", "links"} - set(_fields(meta))
                checks.append(RequestCheck(
                    "metadata", OUT_OF_DATE if missing else OK,
                    f"{pano_id}" + (f": no {', '.join(sorted(missing))}" if missing else ""),
                    _fields(meta)))
            else:
                checks.append(RequestCheck("metadata", OUT_OF_DATE,
                                           f"{pano_id}, just found by the search: "
                                           f"{result.message}"))
        except (FetchError, Blocked) as exc:
            checks.append(_failure("metadata", exc))
        zoom = 1 if meta is None or meta.max_zoom >= 1 else 0
        size = meta.tile_size[0] if meta is not None else 512
        try:
            tile = client.tile(pano_id, 0, 0, zoom, size)
            checks.append(RequestCheck("tile", OK, f"x=0 y=0 zoom={zoom}: "
                                                   f"{tile.shape[1]}x{tile.shape[0]} image"))
        except (FetchError, Blocked) as exc:
            checks.append(_failure("tile", exc))
    return CheckReport(checks)
