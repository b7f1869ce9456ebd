"""Freed memory kept for the next array: glibc's allocator told not to hand it back.

perloc's steps allocate and free arrays of a few megabytes at a high rate (images,
descriptor blocks, score blocks, the renderer's buffers, Dask's task results). glibc's
malloc serves an array above its threshold (which adapts, up to 32 MB) from fresh ``mmap``
pages and gives them back on ``free``, and hands back the freed top of a thread's heap, so
the next array of the same size faults in and zeroes every page again: the tiny benchmark
(``perloc benchmark --tiny``) took 19 million page faults and 58 of its 268 CPU-seconds in
the kernel. With the thresholds below, the same run took 1.0-1.2 million faults and
8-12 s in the kernel, 1.40x less CPU in all (the median of three paired runs, 1.09x to
1.41x), and wrote the same results (benchmarks/bench_allocator.py, docs/speed.md). The
cost is memory held between arrays, at most the thresholds per process (the run's largest
process: 960-1,075 MB, against 906-1,026 MB with glibc's defaults).

Setting any of glibc's variables turns off its own adaptive threshold, so all three are
set together, and none if the user set any of them. They are environment variables (read
by each process perloc starts, when its allocator starts) and ``mallopt`` calls (for the
process already running). Not glibc (macOS, musl, Windows): nothing is changed.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform
from collections.abc import MutableMapping

MIB = 1 << 20
# mallopt's parameter numbers (glibc's malloc.h) and perloc's values
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
KEPT = {
    "MALLOC_MMAP_THRESHOLD_": (_M_MMAP_THRESHOLD, 64 * MIB),  # larger arrays: their own pages
    "MALLOC_TRIM_THRESHOLD_": (_M_TRIM_THRESHOLD, 128 * MIB),  # free heap kept at its top
    "MALLOC_TOP_PAD_": (_M_TOP_PAD, 16 * MIB),  # extra asked of the kernel when it grows
}


def _glibc() -> ctypes.CDLL | None:
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "mallopt") else None


def keep_freed_memory(environ: MutableMapping[str, str] | None = None) -> dict[str, str]:
    """Set :data:`KEPT` for this process and the ones it starts, unless the user set any
    of glibc's ``MALLOC_*_`` variables; the variables it set ({} when nothing was done)."""
    env = os.environ if environ is None else environ
    libc = _glibc()
    if libc is None or any(k.startswith("MALLOC_") and k.endswith("_") for k in env):
        return {}
    for param, value in KEPT.values():
        libc.mallopt(param, value)
    kept = {name: str(value) for name, (_, value) in KEPT.items()}
    env.update(kept)
    return kept
