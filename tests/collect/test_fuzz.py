"""Fuzz tests of the collect parsers: replies, legacy formats, depth, tiles, areas, EXIF/XMP,
CSV positions, file names, seeds. Each may only return a well-formed value or raise its
documented error (see tests/fuzzing.py)."""

from __future__ import annotations

import base64
import json
import math
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from perloc.collect import streetview as sv
from perloc.collect.area import AreaError, Polygon
from perloc.collect.crawler import CrawlError, parse_seed
from perloc.collect.depth import (
    HEADER,
    DepthModel,
    DepthPayloadError,
    decode_depth_payload,
    encode_depth_blob,
    encode_depth_payload,
    parse_depth_blob,
)
from perloc.collect.local import LocalError, read_position, read_positions_csv
from perloc.collect.panorama import PanoramaError, decode_tile
from perloc.geo.naming import parse_file_name, to_utm, view_file_name
from perloc.geo.positions import PositionsError, positions_from_csv
from tests import fuzzing as fz

pytestmark = pytest.mark.fuzz


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    """A folder the file-reading parsers' inputs are written to (one file per example)."""
    return tmp_path_factory.mktemp("fuzz-collect")


# --- photometa and search replies -----------------------------------------------------------

SYNTHETIC = sv.PanoMetadata(
    pano_id="AAAAAAAAAAAAAAAAAAAAAA", lat=47.15, lng=11.13, elevation=1681.7, heading=1.0,
    tilt=85.2, roll=1.8, year=2021, month=3, image_sizes=[(512, 256), (1024, 512)],
    links=[sv.Link("BBBBBBBBBBBBBBBBBBBBBB", 182.5, 47.1504, 11.1338),
           sv.Link("CCCCCCCCCCCCCCCCCCCCCC", None, 47.1506, 11.1339)],
    history=[sv.HistoricalPano("DDDDDDDDDDDDDDDDDDDDDD", 2019, 5, 47.1505, 11.1338)],
    depth_payload="eJzt", copyright="© 2023 Google", source="launch", country="AT")
SYNTHETIC_PHOTOMETA = sv.write_photometa(SYNTHETIC)
SYNTHETIC_SEARCH = sv.write_search(SYNTHETIC)
SYNTHETIC_TREES = (json.loads(SYNTHETIC_PHOTOMETA[len(sv.XSSI_PREFIX):]),
                   json.loads(SYNTHETIC_SEARCH))


MAX_SIDE = sv.MAX_IMAGE_SIDE


def check_result(result: sv.SearchResult | sv.ReplyError) -> None:
    """A parsed reply is a status and, when found, a well-formed record."""
    if isinstance(result, sv.ReplyError):
        return
    assert isinstance(result, sv.SearchResult) and isinstance(result.status, sv.Status)
    assert isinstance(result.message, str)
    if result.status is sv.Status.FOUND:
        check_pano(result.pano)
    else:
        assert result.pano is None


def _number(value, *, optional: bool = False) -> bool:
    if value is None:
        return optional
    return type(value) is float and math.isfinite(value)


def _opt(value, kind) -> bool:
    return value is None or isinstance(value, kind)


def check_pano(p: sv.PanoMetadata) -> None:
    """Every field of the record has its documented type, and what the crawler computes from
    it (the date, the tile grid, the view file names) works."""
    assert isinstance(p, sv.PanoMetadata) and isinstance(p.pano_id, str)
    assert _number(p.lat) and _number(p.lng) and -90 <= p.lat <= 90 and -180 <= p.lng <= 180
    assert _number(p.elevation, optional=True)
    assert _number(p.heading) and _number(p.tilt) and _number(p.roll)
    assert _opt(p.year, int) and _opt(p.month, int)
    assert isinstance(p.date, (str, type(None)))
    for size in p.image_sizes + [p.tile_size]:
        assert isinstance(size, tuple) and len(size) == 2
        assert all(type(v) is int and 0 < v <= MAX_SIDE for v in size), size
    for link in p.links:
        assert isinstance(link, sv.Link) and isinstance(link.pano_id, str)
        assert link.yaw is None or (_number(link.yaw) and 0 <= link.yaw < 360)
        assert _number(link.lat, optional=True) and _number(link.lng, optional=True)
    for old in p.history:
        assert isinstance(old, sv.HistoricalPano) and isinstance(old.pano_id, str)
        assert _opt(old.year, int) and _opt(old.month, int)
        assert _number(old.lat, optional=True) and _number(old.lng, optional=True)
    for text in (p.depth_payload, p.copyright, p.source, p.country):
        assert _opt(text, str)
    assert isinstance(p.third_party, bool)
    view_file_name(p.lat, p.lng, p.pano_id, 0, p.heading, p.tilt - 90.0, timestamp=p.date or "")


def _body(value):
    """What the parsers are given: the reply's text, or (a shortcut) its JSON array."""
    return value if isinstance(value, (list, str, bytes)) else json.dumps(value)


def photometa(body) -> sv.SearchResult | sv.ReplyError:
    return fz.outcome(sv.ReplyError, sv.parse_photometa, _body(body))


def search(body) -> sv.SearchResult | sv.ReplyError:
    return fz.outcome(sv.ReplyError, sv.parse_search, _body(body))


@pytest.mark.shared
@given(fz.recorded(fz.recorded_photometa).flatmap(fz.mutated_json))
def test_photometa_mutated_recorded(tree):
    check_result(photometa(tree))


@given(st.sampled_from(SYNTHETIC_TREES[:1]).flatmap(fz.mutated_json))
def test_photometa_mutated_written(tree):
    check_result(photometa(tree))


@given(st.one_of(fz.mutated_text(SYNTHETIC_PHOTOMETA), fz.TEXT, fz.nesting_bombs(),
                 fz.long_numbers(), st.binary(max_size=100), fz.json_values().map(json.dumps)))
@example("9" * 5000)  # ValueError (4300 digits) escaped reply_json
@example("[" * 100_000)  # RecursionError escaped reply_json
def test_photometa_text(body):
    check_result(photometa(body))


@given(fz.json_values())
def test_photometa_random_json(value):
    check_result(photometa(value))


@pytest.mark.shared
@given(fz.recorded(fz.recorded_searches).flatmap(fz.mutated_json))
def test_search_mutated_recorded(tree):
    check_result(search(tree))


@pytest.mark.shared
@given(fz.recorded(fz.recorded_search_bodies).flatmap(lambda b: fz.mutated_text(b, 2)))
def test_search_recorded_body_text(body):
    check_result(search(body))


@given(st.one_of(st.sampled_from(SYNTHETIC_TREES[1:]).flatmap(fz.mutated_json),
                 fz.mutated_text(sv.write_search(SYNTHETIC, "callbackfunc")).map(str),
                 fz.mutated_text(sv.write_search(None, "cb"))))
def test_search_written(body):
    check_result(search(body))


# --- the older formats -----------------------------------------------------------------------

LEGACY = {
    "Data": {"image_width": "13312", "image_height": "6656", "tile_width": "512",
             "tile_height": "512", "image_date": "2014-07", "copyright": "© 2014 Google"},
    "Projection": {"projection_type": "spherical", "pano_yaw_deg": "208.77",
                   "tilt_yaw_deg": "-157.0", "tilt_pitch_deg": "1.2"},
    "Location": {"panoId": "KzDzUS3ub-yrzb0LNomavw", "zoomLevels": "5",
                 "lat": "48.856614", "lng": "2.352222", "country": "France",
                 "elevation_egm96_m": 35.2},
    "Links": [{"yawDeg": "30.5", "panoId": "AAAAAAAAAAAAAAAAAAAAAA"},
              {"yawDeg": "210.1", "panoId": "BBBBBBBBBBBBBBBBBBBBBB"}],
    "model": {"depth_map": "eJzt"},
}
LEGACY_TEMPORAL = (")]}'\n[[1],[[,,,,,[,[,,,[[[[2,\"now\"]],[[2,\"n1\"]],[[2,\"old1\"]],"
                   "[[2,\"old2\"]]]],,,,,[[1,[2012,5]],[2,[2015,8]]]]]]]]")


@given(st.one_of(fz.mutated_json(LEGACY, 5), fz.json_values().map(lambda v: {"Location": v}),
                 fz.mutated_text(json.dumps(LEGACY)), fz.json_values().map(json.dumps)))
@example({"Location": {"panoId": "a", "lat": 1, "lng": 2, "zoomLevels": "1000000000"},
          "Data": {"image_width": 1, "image_height": 1}})  # a loop of 10^9 zoom levels: hang
@example({"Location": {"panoId": "a", "lat": 1, "lng": 2}, "Data": {"image_width": "x"}})
@example({"Location": {"panoId": "a", "lat": 1, "lng": 2}, "Projection": []})
def test_legacy_metadata(body):
    meta = fz.outcome(sv.ReplyError, sv.parse_legacy_metadata,  # str, bytes or a dict
                      body if isinstance(body, (dict, str, bytes)) else json.dumps(body))
    if not isinstance(meta, sv.ReplyError):
        check_pano(meta)


@given(st.one_of(fz.mutated_text(LEGACY_TEMPORAL),
                 st.builds(lambda t: sv.reply_json(t), st.just(LEGACY_TEMPORAL))
                 .flatmap(fz.mutated_json), fz.json_values()))
@example([1, [[0, 0, 0, 0, 0, [0, [0, 0, 0, 0, 0, 0, 0, 0, 5]]]]])  # len() of a number
def test_legacy_temporal(body):
    out = fz.outcome(sv.ReplyError, sv.parse_legacy_temporal, _body(body))
    if not isinstance(out, sv.ReplyError):
        assert all(isinstance(h, sv.HistoricalPano) and isinstance(h.pano_id, str)
                   and fz_opt_int(h.year) and fz_opt_int(h.month) for h in out)


def fz_opt_int(value) -> bool:
    return value is None or isinstance(value, int)


# --- pb strings and the POST search body ---------------------------------------------------

PB_PHOTOMETA = sv.photometa_pb("n-Zd6bDDL_XOc_jkNgFsGg")
PB_SEARCH = sv.search_url(47.15, 11.13).split("pb=")[1].split("&")[0]
PB_ALPHABET = st.text(alphabet="!*0123456789.-emdsbiz2A1", max_size=60)


@given(st.one_of(fz.mutated_text(PB_PHOTOMETA), fz.mutated_text(PB_SEARCH), PB_ALPHABET,
                 fz.TEXT))
@example("!3dabc!4d1!2d1")  # float("abc") escaped pb_search_position
def test_pb_strings(pb):
    for fn in (sv.parse_pb, sv.pb_pano_id, sv.pb_is_current, sv.pb_search_position):
        out = fz.outcome(sv.ReplyError, fn, pb)
        if fn is sv.pb_search_position and isinstance(out, tuple):
            assert all(type(v) is float for v in out)


@given(st.one_of(fz.mutated_text(sv.search_request(47.15, 11.13)[1].decode()),
                 fz.nesting_bombs(), fz.long_numbers(), fz.TEXT, st.binary(max_size=64)))
@example("[" * 100_000)  # RecursionError escaped search_body_position
def test_search_body_position(body):
    out = fz.outcome((), sv.search_body_position, body)  # documented: None when not a body
    assert out is None or (len(out) == 3 and all(type(v) is float for v in out))


# --- depth payloads -------------------------------------------------------------------------


@st.composite
def depth_models(draw) -> DepthModel:
    w, h = draw(st.integers(1, 24)), draw(st.integers(1, 12))
    n = draw(st.integers(1, 300))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    planes = rng.normal(size=(n, 4)).astype(np.float32)
    labels = rng.integers(0, n, (h, w))
    return DepthModel(labels, planes)


def wrapped(model: DepthModel, wrapper: str) -> str | bytes:
    if wrapper == "raw":
        return encode_depth_blob(model)
    if wrapper == "standard base64 of zlib":
        return base64.b64encode(zlib.compress(encode_depth_blob(model))).decode()
    return encode_depth_payload(model, compress=wrapper.startswith("zlib"),
                                double_base64=wrapper.endswith("twice"))


WRAPPERS = ["raw", "urlsafe", "urlsafe twice", "zlib urlsafe", "zlib urlsafe twice",
            "standard base64 of zlib"]


def check_depth(out) -> None:
    if isinstance(out, DepthPayloadError):
        return
    assert isinstance(out, DepthModel)
    assert out.labels.ndim == 2 and out.planes.ndim == 2 and out.planes.shape[1] == 4
    assert int(out.labels.max()) < max(len(out.planes), 1)
    assert np.isfinite(out.planes).all()


def _zlib_bomb(megabytes: int) -> str:
    """Base64 of zlib bytes that inflate to a depth header and ``megabytes`` MB of zeros."""
    deflate = zlib.compressobj(9)
    parts = [deflate.compress(HEADER.pack(8, 1, 1, 1, 8))]
    parts += [deflate.compress(bytes(1 << 20)) for _ in range(megabytes)]
    return base64.b64encode(b"".join(parts) + deflate.flush()).decode()


@given(st.builds(wrapped, depth_models(), st.sampled_from(WRAPPERS)).flatmap(
    lambda p: fz.mutated_bytes(p) if isinstance(p, bytes) else fz.mutated_text(p)))
@example(_zlib_bomb(100))  # 130 KB of text inflated to 100 MB before the size was checked
def test_depth_mutated_wrappers(payload):
    check_depth(fz.outcome(DepthPayloadError, decode_depth_payload, payload))


@pytest.mark.shared
@given(fz.recorded(lambda: (fz.recorded_depth_payload(),)).flatmap(
    lambda p: fz.mutated_text(p, 2)))
def test_depth_mutated_recorded(payload):
    check_depth(fz.outcome(DepthPayloadError, decode_depth_payload, payload))


@given(st.builds(lambda head, body: HEADER.pack(*head) + body,
                 st.tuples(st.sampled_from([8, 8, 8, 0, 7, 255]), st.integers(0, 65535),
                           st.integers(0, 65535), st.integers(0, 65535), st.integers(0, 255)),
                 st.binary(max_size=600)),
       )
@example(HEADER.pack(8, 1, 65535, 65535, 8))  # a 4 GB grid claimed by 8 bytes
def test_depth_blob_headers(raw):
    check_depth(fz.outcome(DepthPayloadError, parse_depth_blob, raw))


@given(st.one_of(fz.TEXT, st.binary(max_size=200), fz.PRINTABLE))
def test_depth_random(payload):
    check_depth(fz.outcome(DepthPayloadError, decode_depth_payload, payload))


# --- tiles ----------------------------------------------------------------------------------


def _sof_resized(data: bytes, width: int, height: int) -> bytes:
    """A JPEG whose frame header (SOF0/SOF2) claims another size."""
    for marker in (b"\xff\xc0", b"\xff\xc2"):
        i = data.find(marker)
        if i >= 0:
            return data[:i + 5] + struct.pack(">HH", height, width) + data[i + 9:]
    return data


BLACK_TILE = cv2.imencode(".jpg", np.zeros((512, 512, 3), np.uint8))[1].tobytes()


@pytest.mark.shared
@pytest.mark.filterwarnings("ignore::PIL.Image.DecompressionBombWarning")
@given(st.one_of(
    fz.recorded(fz.recorded_tiles).flatmap(lambda t: fz.mutated_bytes(t, 3)),
    st.builds(_sof_resized, fz.recorded(fz.recorded_tiles), st.integers(0, 65535),
              st.integers(0, 65535))))
@example(b"")
@example(_sof_resized(BLACK_TILE, 32588, 32949))  # cv2.error: more than 2^30 pixels
@example(_sof_resized(BLACK_TILE, 30000, 30000))  # decoded: 4 s and 2.7 GB for one tile
def test_tile_bytes(data):
    out = fz.outcome(PanoramaError, decode_tile, data, 512, "tile x=0 y=0")
    if not isinstance(out, PanoramaError):
        assert out.shape == (512, 512, 3) and out.dtype == np.uint8


# --- GeoJSON areas --------------------------------------------------------------------------

POLYGON = {"type": "FeatureCollection", "features": [
    {"type": "Feature", "properties": {"name": "a"}, "geometry": {
        "type": "Polygon", "coordinates": [[[11.0, 47.0], [11.1, 47.0], [11.1, 47.1],
                                            [11.0, 47.0]],
                                           [[11.02, 47.02], [11.05, 47.02], [11.05, 47.05],
                                            [11.02, 47.02]]]}},
    {"type": "Feature", "geometry": {"type": "MultiPolygon", "coordinates": [
        [[[12.0, 48.0], [12.1, 48.0], [12.1, 48.1], [12.0, 48.0]]]]}},
    {"type": "Feature", "geometry": {"type": "GeometryCollection", "geometries": [
        {"type": "Polygon", "coordinates": [[[1, 2], [3, 4], [5, 2], [1, 2]]]}]}}]}


def check_area(out) -> None:
    if isinstance(out, AreaError):
        return
    assert isinstance(out, Polygon) and out.polygons
    for rings in out.polygons:
        for ring in rings:
            assert all(_number(x) and _number(y) for x, y in ring)
        assert len(rings[0]) >= 4
    out.contains(47.05, 11.05)


@given(st.one_of(fz.mutated_json(POLYGON, 5).map(json.dumps), fz.mutated_text(json.dumps(POLYGON)),
                 fz.json_values().map(json.dumps), fz.nesting_bombs(), st.binary(max_size=40)))
@example('{"type": "Polygon", "coordinates": 5}')
@example('{"type": "Polygon", "coordinates": [[]]}')
@example('{"type": "Polygon", "coordinates": [[[1' + "0" * 400 + ', 0], [1, 1], [0, 1], [0, 0]]]}')
@example('{"type": "FeatureCollection", "features": 1}')
@example('{"type":"Feature","geometry":' * 3000 + "{}" + "}" * 3000)  # RecursionError
def test_geojson_area(scratch, text):
    path = scratch / "area.geojson"
    path.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8", "surrogatepass"))
    check_area(fz.outcome(AreaError, Polygon.from_geojson, path))


# --- --from-folder: EXIF and XMP ------------------------------------------------------------

RATIONALS = st.one_of(st.integers(-5, 400), st.floats(-1e3, 1e3, allow_nan=False),
                      st.tuples(st.integers(-100, 10 ** 6), st.integers(0, 10 ** 6)),
                      st.just((1, 0)), st.just((0, 0)))
GPS_VALUES = st.one_of(st.tuples(RATIONALS, RATIONALS, RATIONALS),
                       st.lists(RATIONALS, max_size=4).map(tuple), RATIONALS,
                       st.text(max_size=6))
HEADINGS = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(str),
                     st.sampled_from(["1.2.3", ".", "-", "--5", "1e5", "361", "", "..."]),
                     st.text(alphabet="-0123456789.", max_size=12))
STAMPS = st.one_of(st.none(), st.sampled_from(["2020:07:01 12:00:00", "2020:13:01", "0000:00",
                                               "9999:99:99", "2020-07", "abcd:ef"]),
                   st.text(max_size=20))


def _jpeg_with_metadata(gps: dict, heading: str | None, stamp: str | None,
                        xmp_date: str | None) -> bytes:
    import io

    from PIL import Image

    exif = Image.Exif()
    if gps:
        exif[0x8825] = gps
    if stamp is not None:
        exif[0x0132] = stamp
    buf = io.BytesIO()
    Image.new("RGB", (16, 8)).save(buf, "JPEG", exif=exif)
    data = buf.getvalue()
    attrs = ""
    if heading is not None:
        attrs += f' GPano:PoseHeadingDegrees="{heading}"'
    if xmp_date is not None:
        attrs += f' GPano:FirstPhotoDate="{xmp_date}"'
    if not attrs:
        return data
    xmp = f'<x:xmpmeta><rdf:Description{attrs}/></x:xmpmeta>'.encode()
    segment = b"http://ns.adobe.com/xap/1.0/\x00" + xmp
    app1 = b"\xff\xe1" + (len(segment) + 2).to_bytes(2, "big") + segment
    return data[:2] + app1 + data[2:]


@st.composite
def exif_jpegs(draw) -> bytes:
    gps = {}
    for tag, values in ((1, st.sampled_from(["N", "S", "X", ""])), (2, GPS_VALUES),
                        (3, st.sampled_from(["E", "W", "Q"])), (4, GPS_VALUES),
                        (17, RATIONALS)):
        if draw(st.integers(0, 4)):
            gps[tag] = draw(values)
    heading = draw(st.one_of(st.none(), HEADINGS))
    xmp_date = draw(st.one_of(st.none(), st.sampled_from(["2019-05-01", "2019-13", "0000-00"]),
                              st.text(max_size=10)))
    try:
        data = _jpeg_with_metadata(gps, heading, draw(STAMPS), xmp_date)
    except (TypeError, ValueError, struct.error, UnicodeEncodeError, OverflowError,
            ZeroDivisionError):
        data = _jpeg_with_metadata({}, heading, None, xmp_date)  # PIL cannot write it
    return draw(st.one_of(st.just(data), fz.mutated_bytes(data, 2)))


def check_local(out) -> None:
    if isinstance(out, LocalError):
        return
    assert _number(out.lat) and _number(out.lng) and _number(out.heading)
    assert -90 <= out.lat <= 90 and -180 <= out.lng <= 180 and 0 <= out.heading < 360
    assert _opt(out.year, int) and (out.month is None or 1 <= out.month <= 12)


_OK_GPS = {1: "N", 2: (47, 9, 1), 3: "E", 4: (11, 8, 2)}


@pytest.mark.filterwarnings("ignore::UserWarning")  # Pillow, writing odd EXIF
@given(exif_jpegs())
@example(_jpeg_with_metadata(_OK_GPS, "1.2.3", None, None))  # float("1.2.3") escaped
@example(_jpeg_with_metadata({**_OK_GPS, 2: (47, 9)}, "10", None, None))  # 2 of 3 DMS values
@example(_jpeg_with_metadata({**_OK_GPS, 2: (400, 0, 0)}, "10", None, None))  # latitude 400
@example(_jpeg_with_metadata(_OK_GPS, "10", "2020:13:01", None))  # month 13
def test_exif_xmp(scratch, data):
    path = scratch / "pano.jpg"
    path.write_bytes(data)
    check_local(fz.outcome(LocalError, read_position, path))


# --- CSV positions (--positions of --from-folder, and `file,lat,lng` / x,y tables) ----------

CSV_TEXT = st.one_of(
    st.builds(lambda header, rows: "\n".join([",".join(header)] + [",".join(r) for r in rows]),
              st.lists(st.sampled_from(["file", "lat", "lng", "heading", "date", "x", "y",
                                        "utm_east", "utm_north", "image", "name", "", '"']),
                       max_size=6),
              st.lists(st.lists(st.one_of(fz.SCALARS.map(str), st.sampled_from(
                  ["a.jpg", "", "2020-07", "2020", "-1e400", "inf", "nan", '"x,y"', "1e308"])),
                  max_size=7), max_size=4)),
    fz.mutated_text("file,lat,lng,heading,date\na.jpg,47.1,11.2,90,2020-07\n"),
    fz.mutated_text("file,utm_east,utm_north\na.jpg,584550.3,4477230.1\n"),
    fz.TEXT, st.binary(max_size=80))


def _write(path: Path, text: str | bytes) -> Path:
    path.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8", "surrogatepass"))
    return path


@given(CSV_TEXT)
@example("file,lat,lng,heading\na.jpg,1e400,0,0\n")  # to_utm(inf): OverflowError
@example(b"file,lat,lng,heading\n\xff.jpg,1,2,3\n")  # UnicodeDecodeError
@example("file,lat,lng,heading\n" + "a" * 200_000 + ",1,2,3\n")  # csv.Error: field limit
@example("file,lat,lng,heading,date\na.jpg,1,2,3,2020-13\n")  # month 13
def test_local_positions_csv(scratch, text):
    path = _write(scratch / "positions.csv", text)
    out = fz.outcome(LocalError, read_positions_csv, path, scratch)
    if not isinstance(out, LocalError):
        for pano in out.values():
            check_local(pano)


@given(CSV_TEXT)
@example("file,utm_east\na.jpg,1\n")  # KeyError: utm_north
@example("file,lat\na.jpg,1\n")  # KeyError: lng
@example("file,lat,lng\na.jpg,1e400,0\n")  # OverflowError in to_utm
@example("file,utm_east,utm_north\na.jpg,nan,0\n")  # a NaN position: "missing" downstream
def test_positions_csv(scratch, text):
    path = _write(scratch / "positions.csv", text)
    out = fz.outcome(PositionsError, positions_from_csv, path)
    if not isinstance(out, PositionsError):
        for name, xy in out.items():
            assert isinstance(name, str) and all(_number(v) for v in xy), (name, xy)


# --- file names, UTM, seeds -----------------------------------------------------------------

NAME = "@0584550.30@4477230.10@17@T@040.44183@-080.00204@a1@00@000@004@@@@@.jpg"


@given(st.one_of(fz.mutated_text(NAME), fz.TEXT, st.text(alphabet="@0123456789.-", max_size=60)))
@example("0\n")  # a message of two lines (1k run)
def test_file_names(name):
    out = fz.outcome(ValueError, parse_file_name, name)  # documented: ValueError
    if isinstance(out, dict):
        assert all(isinstance(v, str) for v in out.values()) and len(out) == 14


@given(st.floats(-90, 90), st.floats(-180, 180), st.text(
    alphabet="ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_", min_size=1,
    max_size=30), st.floats(-1e4, 1e4), st.floats(-90, 90))
def test_file_name_round_trip(lat, lng, pano_id, heading, pitch):
    fields = parse_file_name(view_file_name(lat, lng, pano_id, 3, heading, pitch))
    assert fields["pano_id"] == pano_id and float(fields["lat"]) == pytest.approx(lat, abs=1e-5)
    assert float(fields["lng"]) == pytest.approx(lng, abs=1e-5)


@given(fz.FLOATS, fz.FLOATS)
@example(float("inf"), 0.0)  # OverflowError
@example(float("nan"), 0.0)
@example(100.0, 0.0)  # not a latitude: pyproj's inf
def test_to_utm(lat, lng):
    out = fz.outcome(ValueError, to_utm, lat, lng)  # documented: ValueError
    if not isinstance(out, ValueError):
        assert _number(out.easting) and _number(out.northing) and 1 <= out.zone <= 60


@given(st.one_of(fz.TEXT, st.builds("{},{}".format, fz.FLOATS, fz.FLOATS),
                 fz.mutated_text("47.15,11.13"), fz.mutated_text("n-Zd6bDDL_XOc_jkNgFsGg")))
def test_seeds(text):
    out = fz.outcome(CrawlError, parse_seed, text)
    assert isinstance(out, (CrawlError, str)) or (
        len(out) == 2 and -90 <= out[0] <= 90 and -180 <= out[1] <= 180)
