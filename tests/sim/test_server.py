from __future__ import annotations

import http.client
import json
import math
import time
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest

from perloc.collect import streetview as sv
from perloc.collect.depth import decode_depth_payload
from perloc.collect.panorama import TileGrid, decode_tile, stitch_tiles
from perloc.sim.server import FaultConfig, StreetViewServer


@pytest.fixture(scope="module")
def server(small_city):
    with StreetViewServer(small_city) as s:
        yield s


def get(url: str, timeout: float = 30) -> tuple[int, bytes, str]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status, r.read(), r.headers.get("Content-Type", "")
    except urllib.error.HTTPError as e:
        return e.code, e.read(), e.headers.get("Content-Type", "")


def post(url: str, body: bytes, headers: dict | None = None) -> tuple[int, bytes, str]:
    req = urllib.request.Request(url, data=body, method="POST",
                                 headers=headers or dict(sv.SEARCH_HEADERS))
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, r.read(), r.headers.get("Content-Type", "")
    except urllib.error.HTTPError as e:
        return e.code, e.read(), e.headers.get("Content-Type", "")


def search(server, lat: float, lng: float, radius: float) -> sv.SearchResult:
    url, body = sv.search_request(lat, lng, radius, base=server.url)
    return sv.parse_search(post(url, body)[1])


def set_faults(server, **kw) -> None:
    req = urllib.request.Request(f"{server.url}/_perloc/faults", data=json.dumps(kw).encode(),
                                 method="POST")
    with urllib.request.urlopen(req) as r:
        assert r.status == 200


def test_metadata_reply_parses_into_the_city_record(server, small_city):
    pid = next(p for p, n in small_city.nodes.items() if n.capture == 1)
    status, body, ctype = get(sv.photometa_url(pid, base=server.url))
    assert status == 200 and body.startswith(b")]}'\n")
    pano = sv.parse_photometa(body).pano
    truth = small_city.metadata(pid)
    assert pano == truth
    assert pano.image_sizes == [(416, 208), (832, 416), (1664, 832), (3328, 1664)]
    assert pano.links and all(lk.yaw is not None and lk.lat for lk in pano.links)
    assert pano.history and all(h.year and h.month for h in pano.history)
    model = decode_depth_payload(pano.depth_payload)
    assert np.array_equal(model.labels, small_city.depth_model(pid).labels)
    status, body, _ = get(sv.photometa_url("x" * 22, base=server.url))
    assert sv.parse_photometa(body).status is sv.Status.NOT_FOUND


def test_search_honours_the_radius(server, small_city):
    pid, node = next((p, n) for p, n in small_city.nodes.items() if n.street[0] == "h")
    lat, lng = small_city.to_latlng(node.x, node.y + 4.0)  # 4 m beside the panorama
    found = search(server, lat, lng, 6)
    assert found.status is sv.Status.FOUND
    hit = small_city.nodes[found.pano.pano_id]
    assert math.hypot(hit.x - node.x, hit.y - node.y - 4.0) <= 6
    lat, lng = small_city.to_latlng(node.x, node.y + 7.5)  # mid-block: no panorama within 2 m
    missed = search(server, lat, lng, 2)
    assert missed.status is sv.Status.NOT_FOUND


def test_the_server_answers_only_todays_formats(small_city):
    """The current protocol mode answers the formats of streetlevel 0.12.13 and gives the
    requests perloc sent before what the real service gave them; the old mode the reverse."""
    pid, node = next((p, n) for p, n in small_city.nodes.items() if n.street[0] == "h")
    lat, lng = small_city.to_latlng(node.x, node.y)
    old_pb = sv.photometa_pb(pid).replace("!4m60", "!4m57").removesuffix(sv.PB_CURRENT_TAIL)
    for protocol in ("current", "old"):
        with StreetViewServer(small_city, protocol=protocol) as server:
            new_meta = sv.parse_photometa(get(sv.photometa_url(pid, base=server.url))[1])
            old_meta = sv.parse_photometa(get(
                f"{server.url}{sv.PHOTOMETA_PATH}?pb={old_pb}")[1])
            url, body = sv.search_request(lat, lng, 10, base=server.url)
            status, reply, _ = post(url, body)
            jsonp = sv.parse_search(get(sv.search_url(lat, lng, 10, base=server.url))[1])
        if protocol == "current":
            assert new_meta.status is sv.Status.FOUND and new_meta.pano.pano_id == pid
            assert old_meta.status is sv.Status.NOT_FOUND and "request format" in \
                old_meta.message
            assert status == 200 and sv.parse_search(reply).pano.pano_id == pid
            assert jsonp.status is sv.Status.NOT_FOUND
        else:
            assert new_meta.status is sv.Status.NOT_FOUND
            assert old_meta.status is sv.Status.FOUND
            assert status == 404 and jsonp.pano.pano_id == pid


def test_blocks_as_users_of_scrapers_report_them(server, small_city):
    pid = next(iter(small_city.nodes))
    url = sv.photometa_url(pid, base=server.url)
    set_faults(server, block="403", block_after=2)
    statuses = [get(url)[0] for _ in range(4)]
    assert statuses == [200, 200, 403, 403]
    for kind, where in (("sorry", "www.google.com/sorry/index"), ("consent", "consent.google.com")):
        set_faults(server, block=kind, block_seconds=0.3)
        conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
        conn.request("GET", url.removeprefix(server.url))
        reply = conn.getresponse()
        reply.read()
        conn.close()
        assert reply.status == 302 and where in reply.getheader("Location")
        time.sleep(0.35)  # the block is over
        assert get(url)[0] == 200
    set_faults(server)
    with pytest.raises(urllib.error.HTTPError, match="400"):
        set_faults(server, block="teapot")


def test_tiles_grid_padding_and_black_out_of_range(server, small_city):
    pid = next(p for p, n in small_city.nodes.items() if n.capture == 1)  # 13312 generation
    width, height = 3328, 1664
    grid = TileGrid(width, height)
    tiles = {}
    for x, y in grid.tiles():
        status, body, ctype = get(sv.tile_url(pid, x, y, 3, base=server.url))
        assert status == 200 and ctype == "image/jpeg"
        tiles[(x, y)] = decode_tile(body)
    # the padded right column repeats the start of the panorama; below the bottom is black
    right = tiles[(6, 1)].astype(int)
    assert np.abs(right[:, 256:] - tiles[(0, 1)][:, :256].astype(int)).mean() < 6
    assert tiles[(0, 3)][128:].max() < 20
    pano = stitch_tiles(tiles, grid)
    truth = small_city.render(pid, 3)
    assert np.abs(pano.astype(int) - truth).mean() < 4
    for url in (sv.tile_url(pid, 99, 0, 3, base=server.url),
                sv.tile_url(pid, 0, 0, 9, base=server.url),
                sv.tile_url("y" * 22, 0, 0, 0, base=server.url)):
        status, body, _ = get(url)
        tile = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
        assert status == 200 and tile.shape == (512, 512, 3) and tile.max() < 10


def _fetch(url: str) -> str:
    try:
        status, body, ctype = get(url, timeout=5)
    except http.client.IncompleteRead:
        return "truncate"
    except (urllib.error.URLError, http.client.RemoteDisconnected, ConnectionError):
        return "drop"
    if status == 429:
        return "429"
    if status >= 500:
        return "error"
    if "html" in ctype:
        return "pushback"
    return "ok"


def test_fault_modes_occur_at_their_rates(server, small_city):
    pid = next(iter(small_city.nodes))
    url = sv.photometa_url(pid, base=server.url)
    get(url)  # warm the cache
    rates = {"error_rate": 0.15, "drop_rate": 0.1, "truncate_rate": 0.1, "rate_429": 0.1}
    set_faults(server, **rates, seed=3)
    n = 400
    seen = [_fetch(url) for _ in range(n)]
    set_faults(server)
    for name, key in [("error", "error_rate"), ("drop", "drop_rate"), ("truncate", "truncate_rate"),
                      ("429", "rate_429")]:
        share = seen.count(name) / n
        sigma = math.sqrt(rates[key] * (1 - rates[key]) / n)
        assert abs(share - rates[key]) < 4 * sigma, (name, share)
    assert _fetch(url) == "ok"


def test_latency_and_push_back(server, small_city):
    pid = next(iter(small_city.nodes))
    url = sv.photometa_url(pid, base=server.url)
    get(url)
    set_faults(server, latency=0.05)
    t0 = time.perf_counter()
    for _ in range(5):
        get(url)
    assert (time.perf_counter() - t0) / 5 >= 0.05
    set_faults(server, pushback_rps=5, pushback_seconds=0.5)
    outcomes = [_fetch(url) for _ in range(15)]
    assert outcomes[:5] == ["ok"] * 5 and "pushback" in outcomes[5:]
    status, body, ctype = get(url)
    assert status == 200 and "html" in ctype
    with pytest.raises(sv.PushBackError):
        sv.parse_photometa(body)
    time.sleep(1.1)
    assert _fetch(url) == "ok"  # push-back ends once the client slows down
    set_faults(server)


def test_control_endpoint_and_request_log(server):
    req = urllib.request.Request(f"{server.url}/_perloc/log/clear", data=b"", method="POST")
    urllib.request.urlopen(req).read()
    get(sv.tile_url("z" * 22, 0, 0, 0, base=server.url))
    log = json.loads(get(f"{server.url}/_perloc/log")[1])
    assert [e["kind"] for e in log] == ["tile"] and log[0]["fault"] is None
    assert json.loads(get(f"{server.url}/_perloc/faults")[1])["error_rate"] == 0.0
    bad = urllib.request.Request(f"{server.url}/_perloc/faults", data=b'{"nonsense": 1}',
                                 method="POST")
    with pytest.raises(urllib.error.HTTPError) as info:
        urllib.request.urlopen(bad)
    assert info.value.code == 400
    assert FaultConfig.from_dict({"latency": 0.1}).latency == 0.1


def test_rendering_in_worker_processes_gives_the_same_tiles(small_city, tmp_path, monkeypatch):
    """A server that renders in a pool of processes sends byte-identical tiles, and its cache
    serves a rerun without rendering."""
    from perloc.sim.server import render_tiles

    pids = sorted(small_city.nodes)[:3]
    cache = tmp_path / "cache"
    first = {}
    with StreetViewServer(small_city, cache_dir=cache, render_workers=2) as pooled:
        for pid in pids:
            expected = render_tiles(small_city, pid, 1)
            first[pid] = expected[(0, 0)]
            for (x, y), data in expected.items():
                # the first answer waits for two spawned processes to start: be patient
                status, body, _ = get(sv.tile_url(pid, x, y, 1, base=pooled.url), timeout=300)
                assert status == 200 and body == data
    assert all((cache / "tiles" / pid / "1" / "done").is_file() for pid in pids)
    def no_rendering(*args):
        raise AssertionError("rendered although the tiles are cached")

    monkeypatch.setattr("perloc.sim.server.render_tiles", no_rendering)
    with StreetViewServer(small_city, cache_dir=cache) as again:
        for pid in pids:
            status, body, _ = get(sv.tile_url(pid, 0, 0, 1, base=again.url))
            assert status == 200 and body == first[pid]
