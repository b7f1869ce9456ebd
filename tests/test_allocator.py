"""glibc keeps freed arrays' memory for the next one (perloc/allocator.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from perloc.allocator import KEPT, _glibc, keep_freed_memory

pytestmark = pytest.mark.skipif(_glibc() is None, reason="not glibc: perloc changes nothing")

# an array of 48 MB (above the largest size glibc's adaptive threshold reaches, 32 MB)
# written and freed: how much of it the process still holds (from /proc: page faults are
# no measure where the kernel gives huge pages)
CHURN = ("import os, numpy as np\n"
         "def resident():\n"
         "    return int(open('/proc/self/statm').read().split()[1]) * os.sysconf('SC_PAGESIZE')\n"
         "a = np.ones(6 << 20); held = resident(); del a\n"
         "print((resident() - held) / (48 << 20) + 1)\n")


def _kept(env: dict, setup: str) -> float:
    """The share of the freed array's memory the process keeps for the next one."""
    run = subprocess.run([sys.executable, "-c", setup + CHURN], env=env, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    return float(run.stdout)


def _clean_env() -> dict:
    return {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}


def test_freed_arrays_memory_is_kept_for_the_next_ones():
    plain = _kept(_clean_env(), "")
    # in the running process (mallopt) and in the processes it starts (the variables)
    running = _kept(_clean_env(), "import perloc.cpu; perloc.cpu.pin()\n")
    started = _kept({**_clean_env(), **{k: str(v) for k, (_, v) in KEPT.items()}}, "")
    # glibc hands the pages back (the next array faults them in and zeroes them again);
    # with perloc's settings the process keeps them
    assert plain < 0.1 and running > 0.9 and started > 0.9, (plain, running, started)


def test_the_users_allocator_settings_are_kept():
    env = {"MALLOC_ARENA_MAX_": "2"}
    assert keep_freed_memory(env) == {} and env == {"MALLOC_ARENA_MAX_": "2"}
    code = "import os, json, perloc.cpu; perloc.cpu.pin(); print(json.dumps(dict(os.environ)))"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**_clean_env(), "MALLOC_TRIM_THRESHOLD_": "0"}, timeout=120)
    seen = json.loads(run.stdout)
    assert seen["MALLOC_TRIM_THRESHOLD_"] == "0" and "MALLOC_MMAP_THRESHOLD_" not in seen
