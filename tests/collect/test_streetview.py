from __future__ import annotations

import json
import math
from urllib.parse import parse_qs, urlsplit

import pytest

from perloc.collect import streetview as sv
from perloc.collect.depth import decode_depth_payload
from tests.conftest import CASSETTES, load_cassette


def streetlevel(shared, name):
    return json.loads((shared / "fixtures/streetview/streetlevel" / name).read_text())


@pytest.mark.shared
def test_photometa_by_id_every_field(shared):
    pano = sv.parse_photometa(streetlevel(shared, "find_by_id.json")).pano
    assert pano.pano_id == "n-Zd6bDDL_XOc_jkNgFsGg"
    assert (pano.lat, pano.lng) == pytest.approx((47.15048822721601, 11.13385612403307))
    assert pano.elevation == pytest.approx(1681.763549804688)
    assert (pano.heading, pano.tilt, pano.roll) == pytest.approx((1.0103446, 85.173149, 1.8068612))
    assert (pano.year, pano.month, pano.date) == (2021, 3, "2021-03")
    assert pano.image_sizes[0] == (512, 256) and pano.image_sizes[5] == (16384, 8192)
    assert pano.tile_size == (512, 512)
    assert [(lk.pano_id, round(lk.yaw, 2)) for lk in pano.links] == [
        ("AAjvI78af4vr-4DBoGoA8g", 182.49), ("f4TfGXWvYXCWO0KA4SK0vA", 359.85)]
    assert pano.links[0].lat == pytest.approx(47.15039950778341)
    assert pano.history == [sv.HistoricalPano("5gRo2zq0ReiokwiVOWVTjw", 2019, 5,
                                              pytest.approx(47.1504808253475),
                                              pytest.approx(11.13384486682004))]
    assert pano.copyright == "© 2023 Google" and pano.source == "launch"
    assert not pano.third_party and pano.country == "AT"
    # the search reply (and its extra wrapping) gives the same record
    assert sv.parse_search(streetlevel(shared, "find.json")).pano == pano


@pytest.mark.shared
def test_every_recorded_quirk(shared):
    nepal = sv.parse_photometa(streetlevel(shared, "nepal_links.json")).pano
    assert len(nepal.links) == 2 and all(lk.lat is None for lk in nepal.links)
    assert nepal.links[1].yaw == pytest.approx(-112.6307830810547 % 360)
    no_yaw = sv.parse_photometa(streetlevel(shared, "missing_link_direction.json")).pano
    # a link without a yaw points at its neighbour: streetlevel's test pins 0.07641416505750565
    # rad for it (WGS84 bearing, streetlevel 0.12.13 geo.py:146-157, parse.py:164-169)
    assert no_yaw.links[0].yaw == pytest.approx(math.degrees(0.07641416505750565), abs=1e-9)
    assert no_yaw.links[1].yaw == 180.0
    undated = sv.parse_photometa(streetlevel(shared, "missing_date.json")).pano
    assert undated.year is None and undated.date is None and undated.links == []
    old = sv.parse_photometa(streetlevel(shared, "missing_historical_date.json")).pano
    assert old.history[0].year is None and old.history[0].pano_id == "ZvY4uyCZ7BkAAARDoyHfCA"
    for name, author in [("ari_with_uuid_in_12.json", "Shannon Bushman"),
                         ("ari_with_timestamp_in_12.json", "Paul Carlin")]:
        ari = sv.parse_photometa(streetlevel(shared, name)).pano
        assert ari.third_party and ari.copyright == author
        assert ari.source == "photos:street_view_publish_api"
    for name in ("places.json", "street_names.json", "missing_level_name.json"):
        pano = sv.parse_photometa(streetlevel(shared, name)).pano
        assert len(pano.pano_id) == 22 and pano.links and pano.year
    names = sv.parse_photometa(streetlevel(shared, "street_names.json")).pano
    assert len(names.history) == 6 and (names.history[0].year, names.history[0].month) == (2021, 6)
    # index 48 is in loc[6] and in loc[8]: a historical panorama, not a step along the street
    # (streetlevel 0.12.13 parse.py:159-162)
    assert "Qf6yh_Fu6xZsEYQQXd3acA" in {h.pano_id for h in names.history}
    assert "Qf6yh_Fu6xZsEYQQXd3acA" not in {lk.pano_id for lk in names.links}
    with pytest.raises(sv.ReplyError, match="status"):
        sv.parse_photometa(streetlevel(shared, "coverage_tile.json"))


@pytest.mark.shared
def test_recorded_searches(shared):
    for name, pano_id, date in [
        ("TestPanoidsOnBelgravia.test_that_panoids_are_unique.yaml", "z80QZ1_QgCbYwj7RrmlS0Q",
         "2022-11"),
        ("TestPanodsOnLocations.test_that_panoids_are_unique[location0].yaml",
         "1ms8oLWVvuRNHdR_1gqb5g", "2020-08"),
    ]:
        body = load_cassette(CASSETTES(shared) / name)[0]["response"]["body"]["string"]
        result = sv.parse_search(body)  # raw JSONP body as served
        assert result.status is sv.Status.FOUND
        assert (result.pano.pano_id, result.pano.date) == (pano_id, date)
        assert result.pano.history and result.pano.links
        model = decode_depth_payload(result.pano.depth_payload)
        assert (model.width, model.height) == (512, 256)
        assert result.pano.copyright.endswith("Google") and not result.pano.third_party
    name = "TestPanoidsOnBelgravia.test_that_panoids_are_unique.yaml"
    first = load_cassette(CASSETTES(shared) / name)
    belgravia = sv.parse_search(first[0]["response"]["body"]["string"]).pano
    assert belgravia.heading == pytest.approx(63.9926, abs=1e-3)
    assert belgravia.lat == pytest.approx(51.49865617735261)
    none = load_cassette(CASSETTES(shared) / "test_search_where_there_are_no_results.yaml")
    result = sv.parse_search(none[0]["response"]["body"]["string"])
    assert result.status is sv.Status.NOT_FOUND and result.pano is None
    assert "no images" in result.message


def test_push_back_and_garbage_are_errors():
    with pytest.raises(sv.PushBackError):
        sv.parse_photometa("<!DOCTYPE html><html><body>unusual traffic</body></html>")
    with pytest.raises(sv.PushBackError):
        sv.parse_search(b"<html><head><title>Before you continue</title></head></html>")
    with pytest.raises(sv.ReplyError, match="not JSON"):
        sv.parse_photometa(")]}'\n[[[1,2,")
    with pytest.raises(sv.ReplyError):
        sv.parse_photometa(")]}'\n[[],[[[1],[2,null]]]]")


def test_js_elision_repair():
    assert sv.repair_js_array("[3,4,1,,,[,,,[6]]]") == "[3,4,1,null,null,[null,null,null,[6]]]"
    assert sv.repair_js_array('[",,",,[]]') == '[",,",null,[]]'
    assert sv.reply_json(")]}'\n[1,,2]") == [1, None, 2]


def test_legacy_metadata_and_temporal_layout():
    cbk = {
        "Data": {"image_width": "13312", "image_height": "6656", "tile_width": "512",
                 "tile_height": "512", "image_date": "2014-07", "copyright": "© 2014 Google"},
        "Projection": {"projection_type": "spherical", "pano_yaw_deg": "208.77",
                       "tilt_yaw_deg": "-157.0", "tilt_pitch_deg": "1.2"},
        "Location": {"panoId": "KzDzUS3ub-yrzb0LNomavw", "zoomLevels": "5",
                     "lat": "48.856614", "lng": "2.352222", "country": "France"},
        "Links": [{"yawDeg": "30.5", "panoId": "AAAAAAAAAAAAAAAAAAAAAA"},
                  {"yawDeg": "210.1", "panoId": "BBBBBBBBBBBBBBBBBBBBBB"}],
        "model": {"depth_map": "eJzt"},
    }
    meta = sv.parse_legacy_metadata(json.dumps(cbk))
    assert meta.pano_id == "KzDzUS3ub-yrzb0LNomavw" and meta.heading == pytest.approx(208.77)
    assert meta.image_sizes[5] == (13312, 6656) and meta.image_sizes[3] == (3328, 1664)
    assert (meta.year, meta.month) == (2014, 7) and meta.depth_payload == "eJzt"
    assert [lk.yaw for lk in meta.links] == [30.5, 210.1]
    with pytest.raises(sv.ReplyError, match="Location"):
        sv.parse_legacy_metadata("{}")
    # the old photometa layout, elided as served: ids are the last neighbours, from the back
    reply = (")]}'\n[[1],[[,,,,,[,[,,,[[[[2,\"now\"]],[[2,\"n1\"]],[[2,\"old1\"]],[[2,\"old2\"]]]],"
             ",,,,[[1,[2012,5]],[2,[2015,8]]]]]]]]")
    temporal = sv.parse_legacy_temporal(reply)
    assert [(h.pano_id, h.year, h.month) for h in temporal] == [("old1", 2012, 5),
                                                                ("old2", 2015, 8)]


# photometa for n-Zd6bDDL_XOc_jkNgFsGg as streetlevel 0.12.13 builds it with depth and
# locale "en-US" (api.py:137-167); perloc sends the country in lower case, as Google Maps does
STREETLEVEL_PB = (
    "!1m4!1smaps_sv.tactile!11m2!2m1!1b1!2m2!1sen!2sUS!3m3!1m2!1e2!2sn-Zd6bDDL_XOc_jkNgFsGg"
    "!4m60!1e1!1e2!1e3!1e4!1e5!1e6!1e8!1e12!2m1!1e1!4m1!1i48!5m1!1e1!5m1!1e2!6m1!1e1!6m1!1e2"
    "!9m36!1m3!1e2!2b1!3e2!1m3!1e2!2b0!3e3!1m3!1e3!2b1!3e2!1m3!1e3!2b0!3e3!1m3!1e8!2b0!3e3"
    "!1m3!1e1!2b0!3e3!1m3!1e4!2b0!3e3!1m3!1e10!2b1!3e2!1m3!1e10!2b0!3e3!11m2!3m1!4b1")
# the POST search body of streetlevel 0.12.13 for find_panorama(47.15048822721601,
# 11.13385612403307) with its defaults (api.py:62-88, json.dumps)
STREETLEVEL_SEARCH = (
    '[["apiv3", null, null, null, "US"], [[null, null, 47.15048822721601, 11.13385612403307], '
    '50.0], [null, ["en", "en"], null, null, null, null, null, null, [2], null, '
    '[[[2, true, 2]]]], [[1, 2, 3, 4, 6, 8, 12], null, null, null, [], []]]')


def test_requests_are_streetlevels_byte_for_byte():
    assert sv.photometa_pb("n-Zd6bDDL_XOc_jkNgFsGg", "en", "US") == STREETLEVEL_PB
    url = sv.photometa_url("n-Zd6bDDL_XOc_jkNgFsGg")
    assert url == ("https://www.google.com/maps/photometa/v1?authuser=0&hl=en&gl=us&pb="
                   + STREETLEVEL_PB.replace("!2sUS", "!2sus"))
    # third-party ids ask for type 10 (streetlevel 0.12.13 api.py:92-93, util.py:11)
    third = sv.photometa_pb("CIHM0ogKEICAgIDb_uDdaw")
    assert "!3m3!1m2!1e10!2sCIHM0ogKEICAgIDb_uDdaw!4m60" in third
    assert sv.pb_pano_id(third) == "CIHM0ogKEICAgIDb_uDdaw" and sv.pb_is_current(third)
    url, body = sv.search_request(47.15048822721601, 11.13385612403307, 50, country="en")
    assert url == ("https://maps.googleapis.com/$rpc/google.internal.maps.mapsjs.v1."
                   "MapsJsInternalService/SingleImageSearch")
    assert body.decode() == STREETLEVEL_SEARCH
    assert sv.search_body_position(body) == (47.15048822721601, 11.13385612403307, 50.0)
    assert sv.SEARCH_HEADERS == {"Content-Type": "application/json+protobuf"}
    assert sv.PHOTOMETA_HEADERS["Referer"] == "https://www.google.com/"
    assert sv.TILE_HEADERS["Origin"] == "https://www.google.com"
    assert sv.tile_url("n-Zd6bDDL_XOc_jkNgFsGg", 3, 1, 2) == (  # streetview.py:255
        "https://streetviewpixels-pa.googleapis.com/v1/tile?cb_client=maps_sv.tactile"
        "&panoid=n-Zd6bDDL_XOc_jkNgFsGg&x=3&y=1&zoom=2")
    # the request perloc sent before: the old message, which the service answers with the
    # empty record (streetlevel issue #40)
    old = STREETLEVEL_PB.replace("!4m60", "!4m57").removesuffix("!11m2!3m1!4b1")
    assert not sv.pb_is_current(old) and sv.pb_is_current(STREETLEVEL_PB)


def test_the_empty_record_is_not_found_and_says_why():
    # the stub the service sent for an id that exists (streetlevel issue #40, 2026-06)
    stub = '[[],[[[2],[2,"P2soabaB6xbJSKg6tP_aAw"],null,null,null,null,null,[null,2]]]]'
    result = sv.parse_photometa(stub)
    assert result.status is sv.Status.NOT_FOUND and "request format" in result.message
    assert sv.parse_photometa(sv.write_photometa(None, "P2soabaB6xbJSKg6tP_aAw")).message == \
        result.message
    with pytest.raises(sv.ReplyError, match="unknown status 7"):
        sv.parse_photometa('[[],[[[7],[2,"x"]]]]')
    # the POST search reply is plain JSON: [[0], pano] or [[5, ...]]
    assert sv.parse_search('[[5,"generic","Search returned no images."]]').status is \
        sv.Status.NOT_FOUND


def test_requests_point_anywhere_and_say_what_they_ask():
    url = sv.photometa_url("n-Zd6bDDL_XOc_jkNgFsGg", base="http://127.0.0.1:9999/")
    assert url.startswith("http://127.0.0.1:9999/maps/photometa/v1?")
    pb = parse_qs(urlsplit(url).query)["pb"][0]
    assert sv.pb_pano_id(pb) == "n-Zd6bDDL_XOc_jkNgFsGg"
    url = sv.search_url(51.4986562, -0.1570917, 50, base="http://localhost:1")
    pb = parse_qs(urlsplit(url).query)["pb"][0]
    assert sv.pb_search_position(pb) == (51.4986562, -0.1570917, 50.0)
    assert "callback=callbackfunc" in url
    tile = parse_qs(urlsplit(sv.tile_url("abc", 3, 1, 2, base="http://h")).query)
    assert (tile["panoid"], tile["x"], tile["y"], tile["zoom"]) == (["abc"], ["3"], ["1"], ["2"])


def test_write_then_parse_gives_the_record_back():
    meta = sv.PanoMetadata(
        pano_id="A" * 22, lat=50.1, lng=14.4, elevation=235.0, heading=123.5, tilt=90.0,
        roll=0.5, year=2021, month=10, image_sizes=[(416, 208), (832, 416), (1664, 832)],
        links=[sv.Link("B" * 22, 90.0, 50.1001, 14.4), sv.Link("C" * 22, None, None, None)],
        history=[sv.HistoricalPano("D" * 22, 2019, 6, 50.10001, 14.40001),
                 sv.HistoricalPano("E" * 22, None, None, 50.1, 14.4)],
        depth_payload="Q0E=", copyright="© 2021 perloc", source="launch", country="XX",
    )
    assert sv.parse_photometa(sv.write_photometa(meta)).pano == meta
    assert sv.parse_search(sv.write_search(meta)).pano == meta
    third = sv.PanoMetadata(pano_id="F" * 22, lat=1.0, lng=2.0, third_party=True,
                            copyright="Someone", source="photos:street_view_publish_api",
                            image_sizes=[(512, 256)])
    assert sv.parse_photometa(sv.write_photometa(third)).pano == third
    assert sv.parse_photometa(sv.write_photometa(None)).status is sv.Status.NOT_FOUND
    assert sv.parse_search(sv.write_search(None)).status is sv.Status.NOT_FOUND
