"""glibc keeps freed arrays' memory for the next one (perloc/allocator.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from perloc.allocator import KEPT, _glibc, keep_freed_memory

pytestmark = pytest.mark.skipif(_glibc() is None, reason="not glibc: perloc changes nothing")

# 20 arrays of 48 MB (above the largest size glibc's adaptive threshold reaches, 32 MB),
# each allocated, written and freed: the page faults it took
CHURN = ("import resource, numpy as np\n"
         "before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
         "for _ in range(20):\n"
         "    a = np.ones(6 << 20); del a\n"
         "print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)\n")


def _faults(env: dict, setup: str) -> int:
    run = subprocess.run([sys.executable, "-c", setup + CHURN], env=env, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    return int(run.stdout)


def _clean_env() -> dict:
    return {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}


def test_freed_arrays_are_reused_without_faulting_their_pages_again():
    plain = _faults(_clean_env(), "")
    # in the running process (mallopt) and in the processes it starts (the variables)
    running = _faults(_clean_env(), "import perloc\n")
    started = _faults({**_clean_env(), **{k: str(v) for k, (_, v) in KEPT.items()}}, "")
    # faulted in again for each array (fewer faults with the kernel's huge pages), and
    # with perloc's settings once
    assert running < plain / 5 and started < plain / 5, (plain, running, started)


def test_the_users_allocator_settings_are_kept():
    env = {"MALLOC_ARENA_MAX_": "2"}
    assert keep_freed_memory(env) == {} and env == {"MALLOC_ARENA_MAX_": "2"}
    code = "import os, json, perloc; print(json.dumps(dict(os.environ)))"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**_clean_env(), "MALLOC_TRIM_THRESHOLD_": "0"}, timeout=120)
    seen = json.loads(run.stdout)
    assert seen["MALLOC_TRIM_THRESHOLD_"] == "0" and "MALLOC_MMAP_THRESHOLD_" not in seen
