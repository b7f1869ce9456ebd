"""Shared strategies and helpers of the fuzz tests (``tests/*/test_fuzz.py``).

Every parser of outside data is held to one property: it returns a well-formed value or
raises one of its documented error types (:class:`perloc.errors.PerlocError` and its
subclasses, or what the module documents), never another exception, and never hangs.
:func:`outcome` runs one call under that property.

Inputs are mostly *mutations* of real inputs (the recorded Street View replies in
``../shared``, or what perloc's own writers produce): JSON trees with nested elements
deleted, replaced or retyped, text and bytes truncated, spliced and bit-flipped, plus
random JSON and nesting bombs. The hypothesis profiles (``ci``, ``fuzz``) are in
``tests/conftest.py``.
"""

from __future__ import annotations

import copy
import json
import signal
import string
from contextlib import contextmanager
from functools import cache
from pathlib import Path
from typing import Any

from hypothesis import strategies as st

from tests.conftest import CASSETTES, load_cassette, shared_dir, unwrap_jsonp

HANG_SECONDS = 20.0  # one parser call taking longer than this is a hang


class Hang(AssertionError):
    """A parser call that did not return within :data:`HANG_SECONDS`."""


@contextmanager
def no_hang(seconds: float = HANG_SECONDS, what: str = "call"):
    """Fail with :class:`Hang` when the block runs longer than ``seconds`` (main thread)."""

    def alarm(signum, frame):
        raise Hang(f"{what}: no answer within {seconds:g} s")

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def outcome(errors: type[BaseException] | tuple[type[BaseException], ...], fn, *args,
            **kwargs) -> Any:
    """``fn(*args, **kwargs)``, or the documented error it raised (as the value).

    Any other exception propagates, and so fails the test, and so does a hang. A
    documented error must say something: its message may not be empty.
    """
    with no_hang(what=getattr(fn, "__name__", "call")):
        try:
            return fn(*args, **kwargs)
        except errors as exc:
            assert str(exc).strip(), f"{type(exc).__name__} without a message"
            assert "\n" not in str(exc).strip(), f"not one line: {exc!s:.300}"
            return exc


# --- JSON ---------------------------------------------------------------------------------

FLOATS = st.floats(allow_nan=True, allow_infinity=True)
SCALARS = st.one_of(
    st.none(), st.booleans(), st.integers(-(2 ** 70), 2 ** 70),
    st.sampled_from([0, 1, 2, 3, 5, 10, -1, 512, 2 ** 31, 10 ** 400]), FLOATS,
    st.text(max_size=30),
    st.sampled_from(["", "0", "1.5", "nan", "-", "n-Zd6bDDL_XOc_jkNgFsGg", "photos:x", "launch"]),
)


def json_values(max_leaves: int = 12) -> st.SearchStrategy:
    """Any JSON value (with NaN and infinities: Python's json reads and writes them),
    lists more often than objects since the replies are nested arrays."""
    return st.recursive(
        SCALARS,
        lambda inner: st.one_of(st.lists(inner, max_size=6), st.lists(inner, max_size=6),
                                st.dictionaries(st.text(max_size=8), inner, max_size=4)),
        max_leaves=max_leaves,
    )


def _paths(value: Any, limit: int = 4000) -> list[tuple]:
    """Every path into a JSON tree, shallow ones first (so shrinking goes to the top)."""
    out: list[tuple] = [()]
    todo = [((), value)]
    while todo and len(out) < limit:
        nxt = []
        for path, node in todo:
            items = (enumerate(node) if isinstance(node, list)
                     else node.items() if isinstance(node, dict) else ())
            for key, child in items:
                out.append(path + (key,))
                nxt.append((path + (key,), child))
        todo = nxt
    return out


_PATHS: dict[int, tuple[Any, list[tuple]]] = {}  # id(tree) -> (tree, its paths)


def _retype(value: Any) -> st.SearchStrategy:
    """A value of another JSON type that a careless reader might still accept."""
    options: list[Any] = [None, [], {}, "", 0, True, [value], {"0": value}, str(value)[:40]]
    if isinstance(value, bool):
        options += [int(value), str(value).lower()]
    elif isinstance(value, (int, float)):
        options += [float(value) if abs(value) < 1e300 else 1e300, -value, str(value),
                    float("nan"), float("inf"), -float("inf"), 10 ** 400, -1, 2 ** 63]
    elif isinstance(value, str):
        options += [len(value), value[: len(value) // 2], value * 3, value.encode().hex()]
    elif isinstance(value, list):
        options += [value[:1], value[1:], value[::-1], value[0] if value else None,
                    dict(enumerate(value)), len(value), [value]]
    elif isinstance(value, dict):
        options += [list(value.values()), list(value), [value]]
    return st.sampled_from(options)


@st.composite
def _mutation(draw, tree: Any) -> Any:
    if id(tree) not in _PATHS:
        _PATHS[id(tree)] = (tree, _paths(tree))  # the tree is kept so that its id stays its
    paths = _PATHS[id(tree)][1]
    path = draw(st.sampled_from(paths))
    return path, draw(st.sampled_from(
        ["delete", "replace", "retype", "null", "truncate", "extend", "swap", "duplicate"]))


def _apply(draw, root: list, path: tuple, op: str) -> None:
    """Apply one mutation at ``path`` in the tree ``root[0]`` (in place)."""
    parent, key = None, None
    node = root
    full = (0,) + path
    for k in full:
        if not isinstance(node, (list, dict)) or k not in (range(len(node)) if isinstance(
                node, list) else node):
            return  # an earlier mutation removed the path
        parent, key, node = node, k, node[k]
    if op == "delete" and path:
        del parent[key]
    elif op == "replace":
        parent[key] = draw(json_values(6))
    elif op == "retype":
        parent[key] = draw(_retype(node))
    elif op == "null":
        parent[key] = None
    elif op == "truncate" and isinstance(node, (list, str)):
        parent[key] = node[: draw(st.integers(0, max(0, len(node) - 1)))]
    elif op == "extend" and isinstance(node, list):
        node.extend(draw(st.lists(json_values(4), min_size=1, max_size=3)))
    elif op == "swap" and isinstance(node, list) and len(node) >= 2:
        i, j = draw(st.integers(0, len(node) - 1)), draw(st.integers(0, len(node) - 1))
        node[i], node[j] = node[j], node[i]
    elif op == "duplicate" and isinstance(parent, list):
        parent.insert(key, copy.deepcopy(node))


@st.composite
def mutated_json(draw, seed: Any, max_mutations: int = 4) -> Any:
    """A copy of the JSON tree ``seed`` with 0..``max_mutations`` nested elements deleted,
    replaced, retyped, nulled, truncated, extended, swapped or duplicated."""
    root = [copy.deepcopy(seed)]
    for _ in range(draw(st.integers(0, max_mutations))):
        path, op = draw(_mutation(seed))
        _apply(draw, root, path, op)
    return root[0]


# --- text and bytes ----------------------------------------------------------------------

_JSONISH = st.sampled_from(list('[]{},:"\\ 0123456789.eE-+') + ["null", "NaN", "Infinity",
                                                                  "true", ",,", "[,", ")]}'"])


@st.composite
def mutated_text(draw, text: str, max_edits: int = 3) -> str:
    """``text`` truncated, with spans deleted, duplicated or replaced by JSON-ish noise."""
    for _ in range(draw(st.integers(0, max_edits))):
        n = len(text)
        i = draw(st.integers(0, n))
        j = draw(st.integers(i, min(n, i + 64)))
        op = draw(st.sampled_from(["truncate", "delete", "insert", "replace", "duplicate"]))
        if op == "truncate":
            text = text[:i]
        elif op == "delete":
            text = text[:i] + text[j:]
        elif op == "duplicate":
            text = text[:j] + text[i:j] + text[j:]
        else:
            noise = draw(st.one_of(_JSONISH, st.text(max_size=8)))
            text = text[:i] + noise + (text[i:] if op == "insert" else text[j:])
    return text


@st.composite
def mutated_bytes(draw, data: bytes, max_edits: int = 4) -> bytes:
    """``data`` truncated, bit-flipped, with bytes overwritten, inserted or deleted."""
    buf = bytearray(data)
    for _ in range(draw(st.integers(0, max_edits))):
        n = len(buf)
        op = draw(st.sampled_from(["truncate", "flip", "overwrite", "insert", "delete"]))
        i = draw(st.integers(0, max(0, n - 1)))
        if op == "truncate":
            del buf[i:]
        elif op == "flip" and n:
            buf[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "overwrite" and n:
            chunk = draw(st.binary(min_size=1, max_size=8))
            buf[i:i + len(chunk)] = chunk
        elif op == "insert":
            buf[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete":
            del buf[i:i + draw(st.integers(1, 16))]
    return bytes(buf)


def nesting_bombs() -> st.SearchStrategy[str]:
    """Deeply nested JSON arrays and objects (deeper than Python's recursion limit)."""
    return st.builds(
        lambda n, opener, closer: opener * n + closer * n,
        st.sampled_from([50, 1000, 3000, 100_000]),
        st.sampled_from(["[", '{"a":', '{"type":"Feature","geometry":', "[1,"]),
        st.sampled_from(["]", "}", ""]),
    )


def long_numbers() -> st.SearchStrategy[str]:
    """Numbers that Python refuses to convert (more than 4300 digits) or overflow floats."""
    return st.sampled_from(["9" * 5000, "-" + "1" * 4301, "1e999", "-1e400", "1" * 400 + ".5"])


TEXT = st.text(alphabet=st.characters(codec="utf-8"), max_size=200)
PRINTABLE = st.text(alphabet=string.printable, max_size=80)


# --- recorded replies (../shared) ---------------------------------------------------------


def _streetlevel(name: str) -> Any:
    return json.loads((shared_dir() / "fixtures/streetview/streetlevel" / name).read_text())


PHOTOMETA_FILES = ("find_by_id.json", "nepal_links.json", "missing_link_direction.json",
                   "places.json", "missing_date.json", "missing_historical_date.json",
                   "missing_level_name.json", "street_names.json", "ari_with_uuid_in_12.json",
                   "ari_with_timestamp_in_12.json", "coverage_tile.json")
SEARCH_CASSETTES = ("TestPanoidsOnBelgravia.test_that_panoids_are_unique.yaml",
                    "TestPanodsOnLocations.test_that_panoids_are_unique[location0].yaml",
                    "test_search_where_there_are_no_results.yaml")
TILE_CASSETTES = ("test_on_image_that_throws_UnidentifiedImageError_2.yaml",
                  "test_that_first_tile_can_be_saved.yaml",
                  "test_that_panorama_downloads_successfully.yaml")


@cache
def recorded_photometa() -> tuple:
    """The recorded photometa/v1 replies (JSON trees)."""
    return tuple(_streetlevel(name) for name in PHOTOMETA_FILES)


@cache
def recorded_search_bodies() -> tuple[str, ...]:
    """The recorded SingleImageSearch reply bodies, as sent (JSONP text)."""
    return tuple(load_cassette(CASSETTES(shared_dir()) / name)[0]["response"]["body"]["string"]
                 for name in SEARCH_CASSETTES)


@cache
def recorded_searches() -> tuple:
    """The recorded SingleImageSearch replies (JSON trees), with streetlevel's find.json."""
    return tuple(unwrap_jsonp(b) for b in recorded_search_bodies()) + (
        _streetlevel("find.json"),)


@cache
def recorded_tiles() -> tuple[bytes, ...]:
    """The recorded tile JPEGs (one black 1 KB tile, the rest 50 KB of imagery)."""
    out = []
    for name in TILE_CASSETTES:
        out += [it["response"]["body"]["string"]
                for it in load_cassette(CASSETTES(shared_dir()) / name)]
    return tuple(out)


@cache
def recorded_depth_payload() -> str:
    """The depth payload of the recorded Belgravia search (double base64, 512x256 grid)."""
    return recorded_searches()[0][1][5][0][5][1][2]


def recorded(loader) -> st.SearchStrategy:
    """One of ``loader()``'s recorded values; loaded on first use, so a missing ../shared
    skips (or fails, with PERLOC_REQUIRE_SHARED=1) the test rather than its collection."""
    return st.deferred(lambda: st.sampled_from(loader()))


def write_json(path: Path, value: Any) -> Path:
    path.write_text(json.dumps(value))
    return path
