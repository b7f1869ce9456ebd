"""Pinned results of the tiny worlds: numbers the pipeline gives on the session's crawled city
(recall@K of every method, localization recall and ECE). A change in them fails until the pin
is updated in the same commit, with the reason in the commit message:

    PERLOC_UPDATE_PINS=1 python -m pytest tests/evaluate/test_evaluate.py \\
        tests/localize/test_localizer.py -k "all_methods or localize_adds"

rewrites ``tests/pinned.json`` from the run (then ``git diff tests/pinned.json`` shows what
moved).

The results are pinned per numeric platform (:func:`numeric_platform`): the FV128 encoder's
EM fit turns the last bits of a BLAS kernel into other models, so a machine whose libraries
run other code gives other numbers from the same code (perloc/cpu.py pins x86-64 machines
to the AVX2 paths, which removes that where it works). ``PERLOC_UPDATE_PINS=1`` keeps only
this platform's set (the others are stale after an intended change); ``=add`` adds this
platform's set beside the others. The results must equal one of the recorded sets (a
warning says so when it is another platform's: the platform's name may not tell two
machines apart); a change of code still fails.
"""

from __future__ import annotations

import json
import os
import platform
import warnings
from pathlib import Path

from perloc.cpu import cpu_flags

PINS = Path(__file__).with_name("pinned.json")


def numeric_platform() -> str:
    """What decides the numeric code the libraries run: the CPU's vector class and whether
    perloc's AVX2 paths are in force."""
    flags = cpu_flags()
    vector = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "other"
    pinned = (os.environ.get("OPENBLAS_CORETYPE") == "Haswell"
              and os.environ.get("FAISS_OPT_LEVEL") == "AVX2")
    return (f"{platform.machine()}, {vector} CPU, "
            f"{'AVX2 paths pinned' if pinned else 'native paths'}")


def check_pinned(name: str, observed: dict[str, float], one: float | None = None) -> None:
    """``observed`` must equal this platform's pinned set. A platform without a set of its
    own (its set dropped by an intended change made on another machine) is held to another
    platform's set within ``one`` (one query's share of a recall, if given) on at most two
    numbers or a tenth of them: what two platforms' kernels were seen to differ by (4 of 46
    numbers, 2 of one set's 13, each by one query or less; docs/reliability.md)."""
    got = {k: round(float(v), 4) for k, v in sorted(observed.items())}
    pins = json.loads(PINS.read_text()) if PINS.is_file() else {}
    here = numeric_platform()
    update = os.environ.get("PERLOC_UPDATE_PINS")
    if update:
        pins[name] = {**(pins.get(name, {}) if update == "add" else {}), here: got}
        PINS.write_text(json.dumps(pins, indent=1, sort_keys=True) + "\n")
        return
    assert pins.get(name), (f"no pinned results for {name!r} in {PINS.name}: run with "
                            "PERLOC_UPDATE_PINS=1 and commit the file")
    sets = pins[name]
    same = [p for p, pinned in sets.items() if pinned == got]
    if same:
        if here not in same:
            warnings.warn(f"{name}: the results on {here!r} equal the set pinned for "
                          f"{same[0]!r}", stacklevel=2)
        return
    pinned = sets.get(here) or next(iter(sets.values()))
    moved = {k: (pinned.get(k), v) for k, v in got.items() if pinned.get(k) != v}
    moved.update({k: (v, None) for k, v in pinned.items() if k not in got})
    if here not in sets and one is not None and moved and len(moved) <= max(2, len(pinned) / 10) \
            and all(a is not None and b is not None and abs(a - b) <= one + 1e-4
                    for a, b in moved.values()):
        warnings.warn(f"{name}: no set pinned for {here!r}; within one query of "
                      f"{next(iter(sets))!r} on {len(moved)} numbers: {moved}", stacklevel=2)
        return
    assert not moved, (f"{name} on {here!r}: results moved (pinned, now): {moved} (pinned "
                       f"platforms: {list(sets)}); if intended, update {PINS.name} "
                       "(PERLOC_UPDATE_PINS=1) in the same commit with the reason")
