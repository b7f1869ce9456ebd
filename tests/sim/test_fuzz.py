"""Fuzz tests of the loopback server's request parsing, through real HTTP: query strings,
pb strings, the POST search body, Content-Length and the fault configuration. No request
may crash a handler or get a 5xx (no faults are configured); a refusal is a 4xx with a
message."""

from __future__ import annotations

import http.client
import json
from urllib.parse import quote, urlencode

import pytest
from hypothesis import assume, example, given
from hypothesis import strategies as st

from perloc.collect import streetview as sv
from perloc.sim.city import City, CityConfig
from perloc.sim.server import MAX_BODY, FaultConfig, StreetViewServer, _Faults
from tests import fuzzing as fz

pytestmark = pytest.mark.fuzz


@pytest.fixture(scope="module")
def server():
    city = City(CityConfig(seed=11, blocks=(1, 1)))
    for protocol in ("current",):
        with StreetViewServer(city, protocol=protocol) as s:
            s.errors = []
            # a handler that raises is reported here (http.server would print and hang up)
            s.httpd.handle_error = lambda request, address: s.errors.append(
                __import__("traceback").format_exc())
            yield s


class Client:
    """One keep-alive connection to the server, reopened when the server closes it."""

    def __init__(self, server) -> None:
        self.server = server
        self.conn = None

    def request(self, method: str, path: str, body: bytes | None = None,
                headers: dict | None = None) -> tuple[int, bytes]:
        if self.conn is None:
            self.conn = http.client.HTTPConnection("127.0.0.1", self.server.port, timeout=10)
        try:
            self.conn.putrequest(method, path, skip_accept_encoding=True)
            for k, v in (headers or {}).items():
                self.conn.putheader(k, v)
            if body is not None and "Content-Length" not in (headers or {}):
                self.conn.putheader("Content-Length", str(len(body)))
            self.conn.endheaders(body)
            reply = self.conn.getresponse()
            data = reply.read()
        except (http.client.HTTPException, ConnectionError) as exc:
            self.conn.close()
            self.conn = None
            raise AssertionError(f"{method} {path[:200]}: no reply ({exc!r}); handler errors: "
                                 f"{self.server.errors[-1:]}") from None
        if reply.will_close:
            self.conn.close()
            self.conn = None
        return reply.status, data


@pytest.fixture(scope="module")
def client(server):
    return Client(server)


def check(server, status: int, data: bytes, what: str) -> None:
    errors, server.errors[:] = list(server.errors), []
    assert not errors, errors[-1]
    assert status < 500, f"{what}: HTTP {status} {data[:200]!r}"
    if 400 <= status < 500:
        assert data.strip(), f"{what}: HTTP {status} without a message"


PB = sv.photometa_pb("n-Zd6bDDL_XOc_jkNgFsGg")
PB_SEARCH = sv.search_url(47.15, 11.13).split("pb=")[1].split("&")[0]
QUERY_TEXT = st.one_of(fz.PRINTABLE, fz.TEXT, st.sampled_from(["", "0", "-1", "1e999", "nan",
                                                               "9" * 5000, "%ff", "\x00"]))


@st.composite
def get_paths(draw) -> str:
    kind = draw(st.sampled_from(["photometa", "tile", "jsonp", "other"]))
    if kind == "photometa":
        pb = draw(st.one_of(fz.mutated_text(PB), fz.mutated_text(PB + "!4m61"), QUERY_TEXT))
        path, params = sv.PHOTOMETA_PATH, {"pb": pb, "hl": draw(QUERY_TEXT)}
    elif kind == "tile":
        params = {k: draw(st.one_of(QUERY_TEXT, st.integers(-3, 9).map(str)))
                  for k in ("panoid", "x", "y", "zoom") if draw(st.integers(0, 5))}
        path = sv.TILE_PATH
    elif kind == "jsonp":
        params = {"pb": draw(st.one_of(fz.mutated_text(PB_SEARCH), QUERY_TEXT)),
                  "callback": draw(QUERY_TEXT)}
        path = sv.LEGACY_SEARCH_PATH
    else:
        path = "/" + draw(fz.PRINTABLE).lstrip("/")
        params = {draw(QUERY_TEXT): draw(QUERY_TEXT)}
    query = urlencode(params, safe="!*") if draw(st.booleans()) else draw(fz.PRINTABLE)
    return quote(path, safe="/$:.") + "?" + quote(query, safe="=&!*%")


@given(get_paths())
@example(sv.TILE_PATH + "?panoid=x&x=" + "9" * 5000 + "&y=0&zoom=0")
@example(sv.PHOTOMETA_PATH + "?pb=!1e2!2s%ff")
def test_get_requests(server, client, path):
    status, data = client.request("GET", path)
    check(server, status, data, f"GET {path[:200]}")


SEARCH_BODY = sv.search_request(47.15, 11.13)[1].decode()


@given(st.one_of(fz.mutated_text(SEARCH_BODY), fz.mutated_json(json.loads(SEARCH_BODY), 3)
                 .map(json.dumps), fz.nesting_bombs(), fz.long_numbers(), fz.TEXT,
                 st.binary(max_size=100)))
@example("[" * 100_000)  # RecursionError in the handler: no reply at all
@example('[0, [[0, 0, 1e999, -1e999], NaN]]')
def test_search_bodies(server, client, body):
    data = body if isinstance(body, bytes) else body.encode("utf-8", "surrogatepass")
    # a longer body is refused before it is read (test_content_length), so the client's
    # send may fail with a broken pipe
    assume(len(data) <= MAX_BODY)
    status, reply = client.request("POST", sv.SEARCH_PATH, data, dict(sv.SEARCH_HEADERS))
    check(server, status, reply, "POST search")


@given(st.one_of(st.sampled_from(["-1", "abc", "", "1e3", "99999999999999999999", "0x10",
                                  "+3", "3.0", "2097152"]),
                 st.integers(-10, 10).map(str)), st.sampled_from([sv.SEARCH_PATH,
                                                                  "/_perloc/faults"]))
@example("-5", sv.SEARCH_PATH)  # read until EOF: the server waited forever
@example("abc", "/_perloc/faults")  # ValueError from int(): no reply
def test_content_length(server, client, length, path):
    """Content-Length headers that are not a byte count (the body sent is as long as the
    header says when it is one: a client that sends less makes any server wait)."""
    body = b"x" * int(length) if length.isdigit() and int(length) <= 100 else b""
    status, data = client.request("POST", path, body, {"Content-Length": length})
    check(server, status, data, f"Content-Length {length!r}")


FAULT_FIELDS = {f: v for f, v in FaultConfig().__dict__.items()}
FAULT_VALUES = st.one_of(fz.SCALARS, st.sampled_from([-1, -0.5, 0.5, 2, 1e9, "403", "sorry",
                                                      [], {}]))


@given(st.one_of(
    st.dictionaries(st.sampled_from(sorted(FAULT_FIELDS)), FAULT_VALUES, max_size=3),
    fz.json_values(), st.dictionaries(st.text(max_size=5), FAULT_VALUES, max_size=2)))
@example({"latency": "abc"})  # accepted: every later request crashed in draw()
@example({"latency": 1e9})  # accepted: every later request slept for 30 years
@example({"error_rate": "x"})
@example({"seed": 1.5})
def test_fault_settings(server, client, settings):
    status, data = client.request("POST", "/_perloc/faults", json.dumps(settings).encode(),
                                  {"Content-Type": "application/json"})
    try:
        check(server, status, data, f"faults {settings!r:.200}")
        config = fz.outcome((ValueError, TypeError), FaultConfig.from_dict, settings)
        if isinstance(config, FaultConfig):
            assert status == 200
            fault, delay = _Faults(config).draw()  # the settings work
            assert 0 <= delay <= 7200
        else:
            assert status == 400
    finally:
        client.request("POST", "/_perloc/faults", b"{}")  # back to no faults
    status, data = client.request("GET", sv.PHOTOMETA_PATH + "?pb=" + quote(PB, safe="!*"))
    check(server, status, data, "photometa after the faults were reset")
