"""perloc collect --check against the strict loopback server: ok, out of date, blocked, down."""

from __future__ import annotations

import pytest

from perloc.cli import main
from perloc.sim.server import FaultConfig, StreetViewServer


@pytest.fixture(scope="module")
def seed(crawl_city) -> str:
    node = next(n for n in crawl_city.nodes.values() if n.capture == 0)
    lat, lng = crawl_city.to_latlng(node.x, node.y)
    return f"{lat},{lng}"


def check(base: str, seed: str, *extra: str) -> list[str]:
    return ["collect", "--check", "--seed", seed, "--base", base, *extra]


def test_the_current_protocol_is_ok(crawl_city, seed, capsys):
    with StreetViewServer(crawl_city) as server:
        assert main(check(server.url, seed)) == 0
    out = capsys.readouterr().out
    assert out.strip().endswith("verdict: protocol ok")
    assert "search    ok: panorama" in out and "(POST)" in out
    assert "metadata  ok:" in out and "image sizes, links, history, depth" in out
    assert "tile      ok: x=0 y=0 zoom=1: 512x512 image" in out


def test_a_service_that_moved_on_is_out_of_date(crawl_city, seed, capsys):
    """The old mode: the service answers only the formats of before; perloc's requests
    get the empty record and a 404, and --check says so."""
    with StreetViewServer(crawl_city, protocol="old") as server:
        assert main(check(server.url, seed)) == 1
    out = capsys.readouterr().out
    assert "search    format out of date:" in out and "the current POST form was refused" in out
    assert "metadata  format out of date:" in out and "empty record" in out
    assert "verdict: format out of date" in out


def test_a_block_and_a_dead_service(crawl_city, seed, capsys):
    with StreetViewServer(crawl_city, faults=FaultConfig(block="403")) as server:
        assert main(check(server.url, seed, "--max-pause", "1")) == 3
    out = capsys.readouterr().out
    assert "search    blocked:" in out and "HTTP 403" in out and out.strip().endswith(
        "verdict: blocked")
    with StreetViewServer(crawl_city) as gone:
        dead = gone.url
    assert main(check(dead, seed, "--retries", "0")) == 1
    out = capsys.readouterr().out
    assert "search    unreachable:" in out and "verdict: unreachable" in out
