"""The Street View protocol: request builders, reply parsers and reply writers.

Pure functions, no network: the crawler does the transport, the loopback
server of :mod:`perloc.sim` uses the writers, and the parsers are tested on
recorded real replies. Field positions follow the replies recorded in
``../shared/fixtures/streetview`` (photometa/v1 by id, SingleImageSearch by
location); the older cbk JSON metadata and the photometa temporal layout that
the thesis documents (appendix A) are parsed too, since archived datasets
hold such replies.

Requests follow streetlevel 0.12.13 (sk-zk/streetlevel, 2026-10), the best-maintained
open-source client: photometa's ``pb`` is its message with depth (``!4m60 ...
!11m2!3m1!4b1``; Google Maps itself adds ``!1e17``, the imagery URL of new third-party
ids, which perloc does not need), ``1e10`` for third-party ids, the search is the POST
``$rpc/.../SingleImageSearch`` with a JSON array body (the JSONP GET is the fallback),
and the headers are what the web client sends (``Accept``, ``Referer``; ``Origin`` on
tiles). The User-Agent names perloc in the ``compatible`` form crawlers use rather
than imitating a browser.

Current reply layout (``pano`` is ``reply[1][0]`` for photometa and
``reply[1]`` for search; ``loc = pano[5][0]``)::

    pano[1]          [kind, id]              kind 2 = official, 10 = third party
    pano[2]          [.., .., [h, w], [[[[h, w]]] per zoom], [tile h, tile w]]
    pano[3]          address lines
    pano[4]          copyright: [[[[text]]], [[[author], link, icon]]]
    pano[6]          [.., .., .., .., .., [.., .., source], .., [year, month(, day)]]
    loc[1]           [[., ., lat, lng], [elevation], [heading, tilt, roll], .., country]
    loc[3][0]        neighbours: [[kind, id], ., [[., ., lat, lng], [elev], [h, t, r]]]
    loc[5][1][2]     depth payload (base64 of url-safe base64 of the binary model)
    loc[6]           spatial links: [neighbour index, [., ., ., yaw]]
    loc[8]           historical panoramas: [neighbour index, [year, month]]; a neighbour
                     listed here is historical only, even when loc[6] lists it too
    pano[0]          photometa status: [1] or [3] found, [2] not found (the "empty
                     record" [[],[[[2],[2,id],..,[null,2]]]] the service also answers to
                     request formats it no longer serves)
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from enum import Enum
from typing import Any
from urllib.parse import urlencode

from pyproj import Geod

from perloc import __version__
from perloc.errors import PerlocError

DEFAULT_BASES = {
    "photometa": "https://www.google.com",
    "search": "https://maps.googleapis.com",
    "tiles": "https://streetviewpixels-pa.googleapis.com",
    "legacy": "https://cbk0.google.com",
}
PHOTOMETA_PATH = "/maps/photometa/v1"
SEARCH_PATH = "/$rpc/google.internal.maps.mapsjs.v1.MapsJsInternalService/SingleImageSearch"
LEGACY_SEARCH_PATH = "/maps/api/js/GeoPhotoService.SingleImageSearch"  # the JSONP GET
TILE_PATH = "/v1/tile"
LEGACY_PATH = "/cbk"
XSSI_PREFIX = ")]}'"
JSONP_CALLBACK = "callbackfunc"

KIND_OFFICIAL = 2
KIND_THIRD_PARTY = 10
# what the web client sends (streetlevel 0.12.13 api.py:199-205, streetview.py:207-212)
USER_AGENT = f"Mozilla/5.0 (compatible; perloc/{__version__}; place-recognition dataset builder)"
PHOTOMETA_HEADERS = {"Accept": "*/*", "Referer": "https://www.google.com/"}
TILE_HEADERS = {"Origin": "https://www.google.com", "Referer": "https://www.google.com/"}
SEARCH_HEADERS = {"Content-Type": "application/json+protobuf"}  # api.py:176-178
PB_CURRENT_TAIL = "!11m2!3m1!4b1"  # streetlevel since 2025-04 (api.py:161-163)
MAX_IMAGE_SIDE = 1 << 17  # pixels; a larger image or tile size in a reply is garbage
EMPTY_RECORD = ("the service answered with an empty record (status 2): no such panorama, "
                "or the request format is out of date")


class ReplyError(PerlocError):
    """A reply that is not what the protocol promises (unparsable, wrong layout)."""


class PushBackError(ReplyError):
    """The server refused to answer with data (captcha/consent page, rate limit)."""


class Status(Enum):
    FOUND = "found"
    NOT_FOUND = "not found"
    PUSH_BACK = "push-back"


@dataclass(frozen=True)
class Link:
    """A spatial neighbour: the panorama one step along the street."""

    pano_id: str
    yaw: float | None = None  # compass direction of the link, degrees
    lat: float | None = None
    lng: float | None = None


@dataclass(frozen=True)
class HistoricalPano:
    """A temporal neighbour: the same place captured at another date."""

    pano_id: str
    year: int | None = None
    month: int | None = None
    lat: float | None = None
    lng: float | None = None


@dataclass
class PanoMetadata:
    pano_id: str
    lat: float
    lng: float
    elevation: float | None = None
    heading: float = 0.0  # compass direction of the image's centre column
    tilt: float = 90.0  # 90 = level
    roll: float = 0.0
    year: int | None = None
    month: int | None = None
    image_sizes: list[tuple[int, int]] = field(default_factory=list)  # (width, height) per zoom
    tile_size: tuple[int, int] = (512, 512)
    links: list[Link] = field(default_factory=list)
    history: list[HistoricalPano] = field(default_factory=list)
    depth_payload: str | None = None
    copyright: str | None = None
    source: str | None = None
    third_party: bool = False
    country: str | None = None

    @property
    def date(self) -> str | None:
        if self.year is None:
            return None
        return f"{self.year:04d}-{self.month:02d}" if self.month else f"{self.year:04d}"

    @property
    def max_zoom(self) -> int:
        return len(self.image_sizes) - 1

    def size_at(self, zoom: int) -> tuple[int, int]:
        if not 0 <= zoom < len(self.image_sizes):
            raise ReplyError(
                f"panorama {self.pano_id}: zoom {zoom} not available (0..{self.max_zoom})"
            )
        return self.image_sizes[zoom]


@dataclass
class SearchResult:
    status: Status
    pano: PanoMetadata | None = None
    message: str = ""


# --- requests ---------------------------------------------------------------


def _pb_escape(value: str) -> str:
    return value.replace("*", "*2A").replace("!", "*21")


def is_third_party_id(pano_id: str) -> bool:
    """Ids of user-contributed panoramas (streetlevel 0.12.13 streetview/util.py:11)."""
    return pano_id.startswith("CIHM0og") or len(pano_id) > 22


def photometa_pb(pano_id: str, lang: str = "en", country: str = "us") -> str:
    """The ``pb`` of a photometa request: streetlevel 0.12.13's message with depth
    (api.py:137-165), type 10 for third-party ids (api.py:92-93)."""
    kind = KIND_THIRD_PARTY if is_third_party_id(pano_id) else KIND_OFFICIAL
    return (f"!1m4!1smaps_sv.tactile!11m2!2m1!1b1!2m2!1s{lang}!2s{country}"
            f"!3m3!1m2!1e{kind}!2s{_pb_escape(pano_id)}"
            "!4m60!1e1!1e2!1e3!1e4!1e5!1e6!1e8!1e12!2m1!1e1!4m1!1i48!5m1!1e1!5m1!1e2"
            "!6m1!1e1!6m1!1e2!9m36!1m3!1e2!2b1!3e2!1m3!1e2!2b0!3e3!1m3!1e3!2b1!3e2"
            "!1m3!1e3!2b0!3e3!1m3!1e8!2b0!3e3!1m3!1e1!2b0!3e3!1m3!1e4!2b0!3e3"
            "!1m3!1e10!2b1!3e2!1m3!1e10!2b0!3e3" + PB_CURRENT_TAIL)


def photometa_url(pano_id: str, base: str | None = None, lang: str = "en",
                  country: str = "us") -> str:
    """Metadata of one panorama by id (photometa/v1), with links, history and depth."""
    query = urlencode({"authuser": 0, "hl": lang, "gl": country,
                       "pb": photometa_pb(pano_id, lang, country)}, safe="!*")
    return f"{(base or DEFAULT_BASES['photometa']).rstrip('/')}{PHOTOMETA_PATH}?{query}"


def search_request(lat: float, lng: float, radius: float = 50.0, base: str | None = None,
                   lang: str = "en", country: str = "us", third_party: bool = False
                   ) -> tuple[str, bytes]:
    """(URL, body) of the POST SingleImageSearch: the nearest panorama to a position
    within ``radius`` metres. The body is streetlevel 0.12.13's (api.py:62-88), written as
    its ``json.dumps`` does; no depth (the search's depth is another encoding)."""
    body = [["apiv3", None, None, None, "US"], [[None, None, float(lat), float(lng)],
                                                 float(radius)],
            [None, [lang, country], None, None, None, None, None, None, [2], None,
             [[[KIND_THIRD_PARTY if third_party else KIND_OFFICIAL, True, 2]]]],
            [[1, 2, 3, 4, 6, 8, 12], None, None, None, [], []]]
    url = f"{(base or DEFAULT_BASES['search']).rstrip('/')}{SEARCH_PATH}"
    return url, json.dumps(body).encode()


def search_body_position(body: bytes | str) -> tuple[float, float, float] | None:
    """(lat, lng, radius) of a POST search body; None when it is not one."""
    try:
        d = json.loads(body)
        (_, _, lat, lng), radius = d[1][0], d[1][1]
        return float(lat), float(lng), float(radius)
    except (ValueError, TypeError, IndexError, KeyError, RecursionError):
        return None


def search_url(lat: float, lng: float, radius: float = 50.0, base: str | None = None,
               lang: str = "en", country: str = "GB") -> str:
    """The JSONP GET SingleImageSearch (the fallback; streetlevel used it until 0.12.12)."""
    pb = (f"!1m5!1sapiv3!5sUS!11m2!1m1!1b0!2m4!1m2!3d{lat!r}!4d{lng!r}!2d{radius:g}"
          f"!3m10!2m2!1s{lang}!2s{country}!9m1!1e2!11m4!1m3!1e2!2b1!3e2"
          "!4m10!1e1!1e2!1e3!1e4!1e8!1e6!5m1!1e2!6m1!1e2")
    query = urlencode({"pb": pb, "callback": JSONP_CALLBACK}, safe="!*")
    return f"{(base or DEFAULT_BASES['search']).rstrip('/')}{LEGACY_SEARCH_PATH}?{query}"


def tile_url(pano_id: str, x: int, y: int, zoom: int, base: str | None = None) -> str:
    """One tile: x = column, y = row (streetlevel 0.12.13 streetview.py:255)."""
    query = urlencode({"cb_client": "maps_sv.tactile", "panoid": pano_id, "x": x, "y": y,
                       "zoom": zoom})
    return f"{(base or DEFAULT_BASES['tiles']).rstrip('/')}{TILE_PATH}?{query}"


def legacy_metadata_url(pano_id: str, base: str | None = None) -> str:
    """The older cbk JSON metadata request (thesis appendix A.2)."""
    query = urlencode({"cb_client": "apiv3", "dm": 1, "dmz": 0, "hl": "en-US", "oe": "utf-8",
                       "output": "json", "panoid": pano_id, "pm": 0, "pmz": 0, "v": 4})
    return f"{(base or DEFAULT_BASES['legacy']).rstrip('/')}{LEGACY_PATH}?{query}"


def parse_pb(pb: str) -> list[tuple[str, str, str]]:
    """Split a ``pb`` protobuf-in-URL string into (field, type, value) triples."""
    out = []
    for part in pb.split("!")[1:]:
        m = re.match(r"(\d+)([a-z])(.*)", part, re.S)
        if not m:
            raise ReplyError(f"pb parameter: cannot read the part {part!r}")
        value = m.group(3).replace("*21", "!").replace("*2A", "*")
        out.append((m.group(1), m.group(2), value))
    return out


def pb_pano_id(pb: str) -> str | None:
    """The panorama id a photometa ``pb`` asks for (the ``2s`` after ``1e2`` or ``1e10``)."""
    parts = parse_pb(pb)
    for (f1, t1, v1), (f2, t2, v2) in zip(parts, parts[1:], strict=False):
        if (f1, t1) == ("1", "e") and v1 in ("2", "10") and (f2, t2) == ("2", "s"):
            return v2
    return None


def pb_is_current(pb: str) -> bool:
    """Whether a photometa ``pb`` is in the current format (what the service answers)."""
    parts = parse_pb(pb)
    return pb.endswith(PB_CURRENT_TAIL) and (("4", "m", "60") in parts
                                            or ("4", "m", "61") in parts)


def pb_search_position(pb: str) -> tuple[float, float, float] | None:
    """(lat, lng, radius) of a SingleImageSearch ``pb``."""
    values = {}
    for f, t, v in parse_pb(pb):
        if t == "d" and f in ("3", "4", "2") and f not in values:
            try:
                values[f] = float(v)
            except ValueError:
                raise ReplyError(f"pb parameter: !{f}d{v[:40]}: not a number") from None
        if len(values) == 3:
            return values["3"], values["4"], values["2"]
    return None


# --- reply bodies -------------------------------------------------------------

_HTML = re.compile(r"^\s*(<!doctype html|<html|<head|<body|<\?xml)", re.I)


def reply_json(body: str | bytes) -> Any:
    """JSON value of a reply body: strips the ``)]}'`` line and JSONP wrappers.

    An HTML page where data was expected is the service's push-back (captcha,
    consent or "unusual traffic" page), reported as :class:`PushBackError`.
    """
    text = body.decode("utf-8", "replace") if isinstance(body, bytes) else body
    if _HTML.match(text):
        raise PushBackError("the server sent an HTML page instead of data (push-back)")
    text = text.strip()
    if text.startswith(XSSI_PREFIX):
        text = text[len(XSSI_PREFIX):].lstrip()
    m = re.match(r"^(?:/\*\*/)?\s*([A-Za-z_$][\w$.]*)\s*(?:&&\s*\1\s*)?\(", text)
    if m and text.endswith((")", ");")):
        text = text[m.end(): text.rstrip(";").rstrip().rfind(")")]
    try:
        return json.loads(text)
    except (ValueError, RecursionError):
        pass
    try:
        return json.loads(repair_js_array(text))
    except json.JSONDecodeError as exc:
        raise ReplyError(f"reply is not JSON: {exc.msg} at character {exc.pos}") from None
    except RecursionError:
        raise ReplyError("reply is not JSON we can read: nested too deeply") from None
    except ValueError as exc:  # a number of more than 4300 digits
        raise ReplyError(f"reply is not JSON we can read: {str(exc).split(';')[0]}") from None


def repair_js_array(text: str) -> str:
    """Fill JavaScript array elisions with null: ``[3,,[,1]]`` -> ``[3,null,[null,1]]``.

    Commas inside strings are left alone.
    """
    out = []
    prev = ""  # last significant character outside strings
    in_string = False
    escape = False
    for ch in text:
        if in_string:
            out.append(ch)
            if escape:
                escape = False
            elif ch == "\\":
                escape = True
            elif ch == '"':
                in_string = False
                prev = '"'
            continue
        if ch == '"':
            in_string = True
        elif ch in ",]" and prev in ("[", ","):
            if not (ch == "]" and prev == "["):
                out.append("null")
        if not ch.isspace():
            prev = ch
        out.append(ch)
    return "".join(out)


def _get(obj: Any, *path: int, default: Any = None) -> Any:
    for key in path:
        if not isinstance(obj, list) or not -len(obj) <= key < len(obj):
            return default
        obj = obj[key]
    return default if obj is None else obj


def _items(obj: Any, *path: int) -> list:
    """The list at ``path``; empty when there is none or something else is there."""
    value = _get(obj, *path)
    return value if isinstance(value, list) else []


def _float(value: Any) -> float | None:
    """A finite number as a float; None for anything else (NaN and infinities too)."""
    if not isinstance(value, (int, float)):
        return None
    try:
        value = float(value)
    except OverflowError:  # an integer beyond the float range
        return None
    return value if math.isfinite(value) else None


def _side(value: Any) -> bool:
    """Whether ``value`` is an image or tile side in pixels."""
    return type(value) is int and 0 < value <= MAX_IMAGE_SIDE


def _latlng(lat: float | None, lng: float | None) -> bool:
    return lat is not None and lng is not None and -90 <= lat <= 90 and -180 <= lng <= 180


def _date(value: Any) -> tuple[int | None, int | None]:
    if isinstance(value, list) and value and isinstance(value[0], int):
        month = value[1] if len(value) > 1 and isinstance(value[1], int) else None
        return value[0], month
    return None, None


def _pano_from(pano: list) -> PanoMetadata:
    pano_id = _get(pano, 1, 1)
    if not isinstance(pano_id, str):
        raise ReplyError("metadata reply: no panorama id at [1][1]")
    loc = _items(pano, 5, 0)
    lat, lng = _float(_get(loc, 1, 0, 2)), _float(_get(loc, 1, 0, 3))
    if lat is None or lng is None:
        raise ReplyError(f"metadata reply for {pano_id}: no position at [5][0][1][0]")
    if not _latlng(lat, lng):
        raise ReplyError(f"metadata reply for {pano_id}: position {lat},{lng} at [5][0][1][0] "
                         "is not a latitude,longitude")
    orientation = _items(loc, 1, 2)
    sizes = []
    for entry in _items(pano, 2, 3, 0):
        h, w = _get(entry, 0, 0), _get(entry, 0, 1)
        if _side(h) and _side(w):
            sizes.append((w, h))
    tile = _items(pano, 2, 3, 1)
    if not (len(tile) == 2 and _side(tile[0]) and _side(tile[1])):
        tile = [512, 512]
    year, month = _date(_get(pano, 6, 7))
    neighbours = _items(loc, 3, 0)

    def neighbour(index: Any) -> tuple[str | None, float | None, float | None]:
        entry = _get(neighbours, index) if isinstance(index, int) else None
        nlat, nlng = _float(_get(entry, 2, 0, 2)), _float(_get(entry, 2, 0, 3))
        if not _latlng(nlat, nlng):
            nlat = nlng = None
        return _get(entry, 0, 1), nlat, nlng

    # a neighbour in loc[8] is historical only, even when loc[6] lists it too
    # (streetlevel 0.12.13 parse.py:159-162)
    historical = {i for i in (_get(entry, 0) for entry in _items(loc, 8)) if isinstance(i, int)}
    links = []
    for entry in _items(loc, 6):
        index = _get(entry, 0)
        nid, nlat, nlng = neighbour(index)
        if isinstance(nid, str) and index not in historical and nid != pano_id:
            yaw = _float(_get(entry, 1, 3))
            if yaw is None and nlat is not None and nlng is not None:
                yaw = bearing(lat, lng, nlat, nlng)  # parse.py:164-169
            links.append(Link(nid, yaw % 360.0 if yaw is not None else None, nlat, nlng))
    history = []
    for entry in _items(loc, 8):
        nid, nlat, nlng = neighbour(_get(entry, 0))
        if isinstance(nid, str) and nid != pano_id:
            hy, hm = _date(_get(entry, 1))
            history.append(HistoricalPano(nid, hy, hm, nlat, nlng))
    copyright_text = _get(pano, 4, 0, 0, 0, 0)
    author = _get(pano, 4, 1, 0, 0, 0)
    kind = _get(pano, 1, 0)
    source = _get(pano, 6, 5, 2)
    depth = _get(loc, 5, 1, 2)
    return PanoMetadata(
        pano_id=pano_id, lat=lat, lng=lng, elevation=_float(_get(loc, 1, 1, 0)),
        heading=_float(_get(orientation, 0)) or 0.0,
        tilt=90.0 if _float(_get(orientation, 1)) is None else _float(_get(orientation, 1)),
        roll=_float(_get(orientation, 2)) or 0.0,
        year=year, month=month, image_sizes=sizes,
        tile_size=(int(tile[1]), int(tile[0])), links=links, history=history,
        depth_payload=depth if isinstance(depth, str) else None,
        copyright=author if kind == KIND_THIRD_PARTY and isinstance(author, str)
        else copyright_text if isinstance(copyright_text, str) else None,
        source=source if isinstance(source, str) else None,
        third_party=kind == KIND_THIRD_PARTY or (isinstance(source, str)
                                                and source.startswith("photos:")),
        country=_get(loc, 1, 4) if isinstance(_get(loc, 1, 4), str) else None,
    )


_GEOD = None


def bearing(lat1: float, lng1: float, lat2: float, lng2: float) -> float:
    """Compass direction (degrees, -180..180) from one position to another on the WGS84
    ellipsoid, as streetlevel computes a link's missing yaw (geo.py:146-157)."""
    global _GEOD
    if _GEOD is None:
        _GEOD = Geod(ellps="WGS84")
    forward, _, _ = _GEOD.inv(lng1, lat1, lng2, lat2)
    return float(forward)


def _status_of(head: Any) -> tuple[Status, str]:
    code = _get(head, 0)
    message = _get(head, 2, default="")
    if code == 0 or (isinstance(head, list) and not head):
        return Status.FOUND, ""
    if code == 5:
        return Status.NOT_FOUND, str(message or "not found")
    raise ReplyError(f"not a metadata or search reply (no status at [0], found {head!r:.40})")


def parse_photometa(body: str | bytes | list) -> SearchResult:
    """Parse a photometa/v1 reply (panorama by id)."""
    data = body if isinstance(body, list) else reply_json(body)
    if not isinstance(data, list) or not data:
        raise ReplyError("metadata reply: not a non-empty array")
    status, message = _status_of(data[0])
    if status is not Status.FOUND:
        return SearchResult(status, None, message)
    pano = _get(data, 1, 0)
    if not isinstance(pano, list):
        raise ReplyError("metadata reply: no panorama at [1][0]")
    code = _get(pano, 0, 0)  # streetlevel 0.12.13 parse.py:14-22: 1 or 3 found, 2 not
    if code == 2:
        return SearchResult(Status.NOT_FOUND, None, EMPTY_RECORD)
    if code not in (1, 3, None):
        raise ReplyError(f"metadata reply: unknown status {code!r} at [1][0][0][0]")
    return SearchResult(Status.FOUND, _pano_from(pano))


def parse_search(body: str | bytes | list) -> SearchResult:
    """Parse a SingleImageSearch reply (nearest panorama to a position)."""
    data = body if isinstance(body, list) else reply_json(body)
    # streetlevel's recorded find.json has one more level of array around the reply
    while (isinstance(data, list) and len(data) == 1 and isinstance(data[0], list)
           and data[0] and isinstance(data[0][0], list)):
        data = data[0]
    if not isinstance(data, list) or not data:
        raise ReplyError("search reply: not a non-empty array")
    status, message = _status_of(data[0])
    if status is not Status.FOUND:
        return SearchResult(status, None, message)
    pano = _get(data, 1)
    if not isinstance(pano, list):
        raise ReplyError("search reply: no panorama at [1]")
    return SearchResult(Status.FOUND, _pano_from(pano))


# --- the older formats (thesis appendix A) -----------------------------------


def _legacy_number(d: dict, key: str, default: float | None) -> float | None:
    """A number of the cbk JSON (sent as text: ``"208.77"``); ``default`` when absent."""
    value = d.get(key)
    if value is None:
        return default
    try:
        number = float(value)
    except (TypeError, ValueError, OverflowError):
        number = math.nan
    if not math.isfinite(number):
        raise ReplyError(f"legacy metadata: {key} {value!r:.40} is not a number")
    return number


def _legacy_int(d: dict, key: str, default: int, high: int) -> int:
    number = _legacy_number(d, key, float(default))
    if not (number.is_integer() and 0 <= number <= high):
        raise ReplyError(f"legacy metadata: {key} {d.get(key)!r:.40} is not a whole number "
                         f"in 0..{high}")
    return int(number)


def _dict(value: Any) -> dict:
    return value if isinstance(value, dict) else {}


LEGACY_MAX_ZOOM = 7
_LEGACY_DATE = re.compile(r"(\d{4})(?:-(\d{1,2}))?", re.ASCII)


def parse_legacy_metadata(body: str | bytes | dict) -> PanoMetadata:
    """Parse the older cbk ``output=json`` metadata (thesis table 3.1)."""
    data = body if isinstance(body, dict) else reply_json(body)
    if not isinstance(data, dict) or not isinstance(data.get("Location"), dict):
        raise ReplyError("legacy metadata: no 'Location' object (no panorama here?)")
    loc, proj, meta = data["Location"], _dict(data.get("Projection")), _dict(data.get("Data"))
    pano_id = loc.get("panoId")
    lat, lng = _legacy_number(loc, "lat", None), _legacy_number(loc, "lng", None)
    if not isinstance(pano_id, str) or lat is None or lng is None:
        raise ReplyError("legacy metadata: Location lacks panoId/lat/lng")
    if not _latlng(lat, lng):
        raise ReplyError(f"legacy metadata for {pano_id}: position {lat},{lng} is not a "
                         "latitude,longitude")
    width = _legacy_int(meta, "image_width", 0, MAX_IMAGE_SIDE)
    height = _legacy_int(meta, "image_height", 0, MAX_IMAGE_SIDE)
    tile = (_legacy_int(meta, "tile_width", 512, MAX_IMAGE_SIDE),
            _legacy_int(meta, "tile_height", 512, MAX_IMAGE_SIDE))
    if not (tile[0] and tile[1]):
        raise ReplyError(f"legacy metadata for {pano_id}: tile size {tile[0]}x{tile[1]}")
    zooms = _legacy_int(loc, "zoomLevels", 0, LEGACY_MAX_ZOOM)
    sizes = []
    if width and height:
        # the full size is at the highest zoom; each zoom below halves it
        sizes = [(math.ceil(width / 2 ** (zooms - z)), math.ceil(height / 2 ** (zooms - z)))
                 for z in range(zooms + 1)]
    year = month = None
    date = _LEGACY_DATE.match(meta["image_date"]) if isinstance(meta.get("image_date"),
                                                                 str) else None
    if date:
        year = int(date.group(1))
        month = int(date.group(2)) if date.group(2) else None
    links = []
    for link in data.get("Links") if isinstance(data.get("Links"), list) else []:
        if isinstance(link, dict) and isinstance(link.get("panoId"), str):
            yaw = _legacy_number(link, "yawDeg", None)
            links.append(Link(link["panoId"], yaw % 360.0 if yaw is not None else None))
    depth = _dict(data.get("model")).get("depth_map")
    text = {k: v if isinstance(v, str) else None
            for k, v in (("copyright", meta.get("copyright")), ("country", loc.get("country")))}
    return PanoMetadata(
        pano_id=pano_id, lat=lat, lng=lng,
        elevation=_float(loc.get("elevation_egm96_m")),
        heading=_legacy_number(proj, "pano_yaw_deg", 0.0),
        tilt=90.0 + _legacy_number(proj, "tilt_pitch_deg", 0.0),
        year=year, month=month, image_sizes=sizes, tile_size=tile, links=links,
        depth_payload=depth if isinstance(depth, str) else None,
        copyright=text["copyright"], country=text["country"],
    )


def parse_legacy_temporal(body: str | bytes | list) -> list[HistoricalPano]:
    """Temporal links in the older photometa layout (thesis appendix A.4).

    Dates at ``data[1][0][5][1][8]``; the ids are the last entries of
    ``data[1][0][5][1][3][0]``, matched to the dates from the back.
    """
    data = body if isinstance(body, list) else reply_json(body)
    aux = _get(data, 1, 0, 5, 1)
    if not isinstance(aux, list):
        raise ReplyError("legacy temporal reply: nothing at [1][0][5][1]")
    dates = _items(aux, 8)
    entries = _items(aux, 3, 0)
    out: list[HistoricalPano] = []
    for j in range(1, min(len(dates), len(entries)) + 1):
        year, month = _date(_get(dates, -j, 1))
        pano_id = _get(entries, -j, 0, 1)
        if isinstance(pano_id, str):
            out.append(HistoricalPano(pano_id, year, month))
    out.reverse()
    return out


# --- writers (the loopback server's side) ---------------------------------------


def _pano_array(meta: PanoMetadata) -> list:
    kind = KIND_THIRD_PARTY if meta.third_party else KIND_OFFICIAL
    orientation = [meta.heading, meta.tilt, meta.roll]
    position = [[None, None, meta.lat, meta.lng],
                [meta.elevation] if meta.elevation is not None else None, orientation]
    neighbours: list = [[[kind, meta.pano_id], None, position]]
    links, history = [], []
    for link in meta.links:
        pos = ([[None, None, link.lat, link.lng]] if link.lat is not None else None)
        neighbours.append([[kind, link.pano_id], None, pos])
        links.append([len(neighbours) - 1] + ([[None, None, None, link.yaw]]
                                              if link.yaw is not None else []))
    for old in meta.history:
        pos = ([[None, None, old.lat, old.lng]] if old.lat is not None else None)
        neighbours.append([[kind, old.pano_id], None, pos])
        date = [old.year, old.month] if old.year is not None else []
        history.append([len(neighbours) - 1, date, None, None, None, 2])
    sizes = [[[h, w]] for w, h in meta.image_sizes]
    full = list(reversed(meta.image_sizes[-1])) if meta.image_sizes else None
    copyright_block: list = [[[[meta.copyright or ""]]]]
    if meta.third_party:
        copyright_block = [[[["Images may be subject to copyright.", "en"]]],
                           [[[meta.copyright or ""], "", ""]]]
    depth_block = [[2], [[], 1, meta.depth_payload]] if meta.depth_payload else None
    loc = [[1], position + [None, meta.country], None, [neighbours], None, depth_block,
           links or None, None, history or None]
    source = meta.source or ("photos:street_view_publish_api" if meta.third_party else "launch")
    info: list = [3, 4, 1, None, None, [None, None, source, [6]]]
    if meta.year is not None:
        info += [None, [meta.year, meta.month] if meta.month else [meta.year]]
    return [[1], [kind, meta.pano_id],
            [2, 2, full, [sizes, [meta.tile_size[1], meta.tile_size[0]]]],
            [None, None, []], copyright_block, [loc], info]


def write_photometa(meta: PanoMetadata | None, pano_id: str = "") -> str:
    """A photometa/v1 reply body; ``None``: the empty record (status 2) for ``pano_id``,
    which the service sends for an id it does not know and for old request formats."""
    data = ([[], [[[2], [KIND_OFFICIAL, pano_id], None, None, None, None, None, [None, 2]]]]
            if meta is None else [[], [_pano_array(meta)]])
    return XSSI_PREFIX + "\n" + json.dumps(data, separators=(",", ":"))


def write_search(meta: PanoMetadata | None, callback: str | None = None) -> str:
    """A SingleImageSearch reply body: plain JSON (the POST form), or JSONP-wrapped with a
    ``callback`` (the GET form)."""
    data = ([[5, "generic", "Search returned no images."]] if meta is None
            else [[0], _pano_array(meta)])
    text = json.dumps(data, separators=(",", ":"))
    return f"/**/{callback} && {callback}( {text} )" if callback else text


__all__ = [
    "HistoricalPano", "Link", "PanoMetadata", "PushBackError", "ReplyError", "SearchResult",
    "Status", "legacy_metadata_url", "parse_legacy_metadata", "parse_legacy_temporal",
    "parse_pb", "parse_photometa", "parse_search", "pb_pano_id", "pb_search_position",
    "photometa_url", "reply_json", "repair_js_array", "search_url", "tile_url",
    "write_photometa", "write_search", "bearing", "is_third_party_id", "photometa_pb",
    "pb_is_current", "search_body_position", "search_request",
]
