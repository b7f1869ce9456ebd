"""The same kernels on every x86-64 CPU: the numeric libraries' code paths pinned to AVX2.

OpenBLAS (numpy's, scipy's, OpenCV's and faiss' copies), numpy's own loops, faiss and
OpenCV pick their code at load time by the CPU they find: on an AVX-512 machine other
kernels than on an AVX2 one, which sum in another order. The results differ in the last
bits, and an EM fit amplifies that: the same descriptors gave three different FV128
encoders (PCA components and GMM means up to 0.2 apart) under OpenBLAS' Haswell,
SandyBridge and Nehalem kernels on one machine, and no tolerance or fixed iteration count
of the EM made them agree (docs/reliability.md). So perloc asks every library for its
AVX2 path, which every x86-64 server CPU of the last decade has, before any of them
loads. The same instructions give the same bits on any CPU that runs them, except the few
whose results the instruction set leaves to the CPU (``rsqrtps``, ``rcpps``: OpenCV and
pycolmap have them): an AVX-512 machine (AMD Zen 5) with the pin still gave 4 of the 46
pinned session-city numbers of an AVX2 one differently (docs/reliability.md), cause not
shown.

:func:`pin` applies it, with the other process settings (idle library threads that sleep,
freed memory kept: perloc/allocator.py), and must run before numpy is first imported:
the ``perloc`` command does it first, the tests' conftest before any test module, a
library user or script calls ``perloc.cpu.pin()`` before importing numpy (``import
perloc`` itself changes nothing). The settings are environment variables, so the processes
perloc starts (Dask workers, the render pool, subprocesses) inherit them; a Dask cluster
perloc starts pins its workers even where the caller did not. A variable the user set is
left as it is; a pin after numpy was imported warns that this process keeps its CPU's
kernels (its results agree with other machines to rounding, not bit for bit). Not on
x86-64, or without AVX2 and FMA, nothing is pinned.
"""

from __future__ import annotations

import os
import platform
import sys
import warnings
from collections.abc import MutableMapping

from perloc.allocator import keep_freed_memory

# numpy's AVX-512 targets (numpy 2.4's names; it warns about a name it does not dispatch
# on or a feature the CPU lacks, an ImportWarning), each with the flags that mark it
_SKX = {"avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl"}
_NUMPY_AVX512 = {"X86_V4": _SKX, "AVX512_ICL": _SKX | {"avx512_vbmi2"},
                 "AVX512_SPR": _SKX | {"avx512_fp16"}}
# OpenCV warns about a feature it is asked to disable that the CPU lacks: its AVX-512
# groups, each with the Linux flags OpenCV requires of it
_OPENCV_AVX512 = {
    "AVX512F": {"avx512f"},
    "AVX512-COMMON": {"avx512f", "avx512cd"},
    "AVX512-KNL": {"avx512f", "avx512cd", "avx512er", "avx512pf"},
    "AVX512-SKX": {"avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl"},
    "AVX512-CLX": {"avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl", "avx512_vnni"},
    "AVX512-CNL": {"avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl", "avx512ifma",
                   "avx512vbmi"},
}


def cpu_flags(path: str = "/proc/cpuinfo") -> set[str]:
    """The CPU's feature flags as Linux lists them (empty where it cannot tell)."""
    try:
        with open(path, encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def avx2_paths(flags: set[str]) -> dict[str, str]:
    """Each library's switch to its AVX2 code on a CPU with these flags ({} if it cannot
    run AVX2 code)."""
    if not {"avx2", "fma"} <= flags:
        return {}
    # faiss: FAISS_OPT_LEVEL picks one of an older wheel's per-level modules; faiss-cpu
    # 1.16.1 (constraints.txt) is one library that dispatches at run time and reads
    # FAISS_SIMD_LEVEL (with the old variable alone it ran its AVX512_VPOPCNT code on an
    # AVX-512 CPU, and the session city's FV128 and BOW1K recalls differed from an AVX2
    # CPU's: tests/pinned.json)
    paths = {"OPENBLAS_CORETYPE": "Haswell", "FAISS_OPT_LEVEL": "AVX2",
             "FAISS_SIMD_LEVEL": "AVX2"}
    numpy = [name for name, needs in _NUMPY_AVX512.items() if needs <= flags]
    if numpy:
        paths["NPY_DISABLE_CPU_FEATURES"] = " ".join(numpy)
    opencv = [name for name, needs in _OPENCV_AVX512.items() if needs <= flags]
    if opencv:
        paths["OPENCV_CPU_DISABLE"] = ",".join(opencv)
    return paths


def pin_avx2_paths(environ: MutableMapping[str, str] | None = None) -> dict[str, str]:
    """Set the variables of :func:`avx2_paths` that are not set yet; the ones it set."""
    env = os.environ if environ is None else environ
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return {}
    pinned = {k: v for k, v in avx2_paths(cpu_flags()).items() if k not in env}
    env.update(pinned)
    return pinned


# A library thread with nothing to do sleeps at once instead of spinning: OpenMP's (faiss)
# and OpenBLAS' worker threads busy-wait for the next call by default (OpenBLAS 2^28
# cycles, about 0.1 s), which is free on an idle many-core machine but takes a core from
# perloc's Dask worker processes and render pool on a small one: 1.1 CPU-seconds spun over
# ten products each followed by a sleep, 0.001 with these. The tiny benchmark alone: 183
# CPU-seconds against 190-195 without (one run, within the machine's noise); the test
# suite: 29.9 CPU-minutes against 33.1 (docs/reliability.md). Only the waiting changes,
# not what is computed (the same results tables).
IDLE_THREADS_SLEEP = {"OMP_WAIT_POLICY": "PASSIVE", "OPENBLAS_THREAD_TIMEOUT": "4"}


def idle_threads_sleep(environ: MutableMapping[str, str] | None = None) -> dict[str, str]:
    """Set :data:`IDLE_THREADS_SLEEP`'s variables that are not set yet (before the
    libraries load: they read them then); the ones it set."""
    env = os.environ if environ is None else environ
    chosen = {k: v for k, v in IDLE_THREADS_SLEEP.items() if k not in env}
    env.update(chosen)
    return chosen


def pin(warn_late: bool = True) -> dict[str, str]:
    """perloc's process settings, for this process (as far as it can still take them) and
    the ones it starts: the numeric libraries' AVX2 paths (:func:`pin_avx2_paths`), idle
    library threads that sleep (:func:`idle_threads_sleep`) and freed memory kept
    (:func:`perloc.allocator.keep_freed_memory`). The variables it set; a variable already
    set is left as it is. Called after numpy was imported, it warns (unless not
    ``warn_late``): this process keeps the kernels numpy's libraries chose."""
    late = "numpy" in sys.modules
    paths = pin_avx2_paths()
    if late and paths and warn_late:
        warnings.warn("perloc.cpu.pin() after numpy was imported: this process keeps its "
                      "CPU's numeric kernels (call it before importing numpy; the processes "
                      "it starts are pinned)", RuntimeWarning, stacklevel=2)
    return {**paths, **idle_threads_sleep(), **keep_freed_memory()}
