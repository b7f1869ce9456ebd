"""Pinned results of the tiny worlds: numbers the pipeline gives on the session's crawled city
(recall@K of every method, localization recall and ECE). A change in them fails until the pin
is updated in the same commit, with the reason in the commit message:

    PERLOC_UPDATE_PINS=1 python -m pytest tests/evaluate/test_evaluate.py \\
        tests/localize/test_localizer.py -k "all_methods or localize_adds"

rewrites ``tests/pinned.json`` from the run (then ``git diff tests/pinned.json`` shows what
moved)."""

from __future__ import annotations

import json
import os
from pathlib import Path

PINS = Path(__file__).with_name("pinned.json")


def check_pinned(name: str, observed: dict[str, float]) -> None:
    got = {k: round(float(v), 4) for k, v in sorted(observed.items())}
    pins = json.loads(PINS.read_text()) if PINS.is_file() else {}
    if os.environ.get("PERLOC_UPDATE_PINS"):
        pins[name] = got
        PINS.write_text(json.dumps(pins, indent=1, sort_keys=True) + "\n")
        return
    assert name in pins, (f"no pinned results for {name!r} in {PINS.name}: run with "
                          "PERLOC_UPDATE_PINS=1 and commit the file")
    moved = {k: (pins[name].get(k), v) for k, v in got.items() if pins[name].get(k) != v}
    moved.update({k: (v, None) for k, v in pins[name].items() if k not in got})
    assert not moved, (f"{name}: results moved (pinned, now): {moved}; if intended, update "
                       f"{PINS.name} (PERLOC_UPDATE_PINS=1) in the same commit with the reason")
