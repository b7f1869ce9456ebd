"""Shared test fixtures.

Tests that read the real data in ``../shared`` use the ``shared`` fixture: it
skips with a reason when the folder is absent (a user's fresh clone) and fails
instead when ``PERLOC_REQUIRE_SHARED=1`` (CI).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REQUIRE_SHARED = os.environ.get("PERLOC_REQUIRE_SHARED") == "1"


def _shared_dir() -> Path:
    if not SHARED.is_dir():
        message = f"needs the shared test data at {SHARED}"
        if REQUIRE_SHARED:
            pytest.fail(message + " (PERLOC_REQUIRE_SHARED=1)")
        pytest.skip(message)
    return SHARED


@pytest.fixture
def shared() -> Path:
    return _shared_dir()


def CASSETTES(shared: Path) -> Path:  # noqa: N802 - reads like a constant
    return shared / "fixtures/streetview/streetview"


def load_cassette(path: Path) -> list[dict]:
    """The interactions of a recorded vcrpy cassette."""
    yaml = pytest.importorskip("yaml")
    with open(path, encoding="utf-8") as f:
        return yaml.safe_load(f)["interactions"]


def unwrap_jsonp(body: str) -> object:
    return json.loads(body[body.index("(") + 1 : body.rindex(")")])


@pytest.fixture
def belgravia_search(shared: Path) -> object:
    """The recorded SingleImageSearch reply of pano z80QZ1_QgCbYwj7RrmlS0Q (with depth)."""
    path = CASSETTES(shared) / "TestPanoidsOnBelgravia.test_that_panoids_are_unique.yaml"
    return unwrap_jsonp(load_cassette(path)[0]["response"]["body"]["string"])


@pytest.fixture
def belgravia_depth_payload(belgravia_search: object) -> str:
    return belgravia_search[1][5][0][5][1][2]  # type: ignore[index]

