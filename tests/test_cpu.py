"""perloc/cpu.py: every numeric library on its AVX2 code, set before any of them loads."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest

from perloc.cpu import (
    IDLE_THREADS_SLEEP,
    avx2_paths,
    cpu_flags,
    idle_threads_sleep,
    pin_avx2_paths,
)

AVX2 = {"sse4_2", "avx", "avx2", "fma"}
SKYLAKE_X = AVX2 | {"avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl"}


def test_the_paths_follow_the_cpus_flags():
    assert avx2_paths({"sse2", "avx"}) == {}  # no AVX2: nothing to pin
    paths = avx2_paths(AVX2)
    assert paths["OPENBLAS_CORETYPE"] == "Haswell" and paths["FAISS_OPT_LEVEL"] == "AVX2"
    assert paths["FAISS_SIMD_LEVEL"] == "AVX2"  # faiss' run-time dispatch (faiss-cpu 1.16)
    # numpy and OpenCV warn about a feature they are asked to disable that the CPU lacks
    assert "NPY_DISABLE_CPU_FEATURES" not in paths and "OPENCV_CPU_DISABLE" not in paths
    skylake = avx2_paths(SKYLAKE_X)
    assert skylake["NPY_DISABLE_CPU_FEATURES"] == "X86_V4"
    assert skylake["OPENCV_CPU_DISABLE"].split(",") == ["AVX512F", "AVX512-COMMON", "AVX512-SKX"]


def test_a_variable_the_user_set_is_kept(monkeypatch):
    if platform.machine().lower() not in ("x86_64", "amd64") or \
            not {"avx2", "fma"} <= cpu_flags():
        pytest.skip("not an x86-64 CPU with AVX2 and FMA: perloc pins nothing here")
    env = {"OPENBLAS_CORETYPE": "SandyBridge"}
    pinned = pin_avx2_paths(env)
    assert env["OPENBLAS_CORETYPE"] == "SandyBridge" and "OPENBLAS_CORETYPE" not in pinned
    assert env["FAISS_OPT_LEVEL"] == "AVX2" == pinned["FAISS_OPT_LEVEL"]


def test_the_pin_puts_every_openblas_and_faiss_on_the_same_kernels():
    if platform.machine().lower() not in ("x86_64", "amd64") or \
            not {"avx2", "fma"} <= cpu_flags():
        pytest.skip("not an x86-64 CPU with AVX2 and FMA: perloc pins nothing here")
    env = {k: v for k, v in os.environ.items()
           if k not in ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES", "FAISS_OPT_LEVEL",
                        "FAISS_SIMD_LEVEL", "OPENCV_CPU_DISABLE")}
    code = ("import perloc.cpu; perloc.cpu.pin()\n"
            "import numpy, scipy.linalg, cv2, faiss, json\n"
            "from threadpoolctl import threadpool_info\n"
            "simd = getattr(faiss, 'SIMDConfig', None)\n"
            "print(json.dumps([sorted({i.get('architecture') for i in threadpool_info()"
            " if i['internal_api'] == 'openblas'}),"
            " simd.get_level_name() if simd else 'AVX2']))")
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0 and run.stderr == "", run.stderr
    # numpy's, scipy's, OpenCV's and faiss' OpenBLAS copies, each on Haswell's kernels
    # (without the pin, they pick by the CPU: Zen, SkylakeX, ...)
    # faiss' run-time dispatch on its AVX2 code (without FAISS_SIMD_LEVEL: AVX512_VPOPCNT on
    # an AVX-512 CPU; an older faiss that has no SIMDConfig is pinned by FAISS_OPT_LEVEL)
    assert json.loads(run.stdout) == [["Haswell"], "AVX2"]


# ten matrix products, each followed by 0.3 s of sleep: the CPU the process took while asleep
SPIN = ("import time, resource, numpy as np\n"
        "a = np.random.default_rng(0).random((400, 400))\n"
        "def cpu():\n"
        "    r = resource.getrusage(resource.RUSAGE_SELF)\n"
        "    return r.ru_utime + r.ru_stime\n"
        "asleep = 0.0\n"
        "for _ in range(10):\n"
        "    a @ a\n"
        "    c = cpu(); time.sleep(0.3); asleep += cpu() - c\n"
        "print(asleep)\n")


def test_library_threads_sleep_when_they_have_no_work():
    if (os.cpu_count() or 1) < 2:
        pytest.skip("one core: OpenBLAS runs one thread, no thread waits")
    env = {k: v for k, v in os.environ.items()
           if k not in IDLE_THREADS_SLEEP and k != "OPENBLAS_NUM_THREADS"}

    def asleep(setup: str, extra: dict) -> float:
        run = subprocess.run([sys.executable, "-c", setup + SPIN], env={**env, **extra},
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stderr
        return float(run.stdout)

    spinning = asleep("", {})
    # OpenBLAS' threads spin about 0.1 s after each product by default (on an idle machine:
    # 1.1 s in all; on a busy one the spinning thread gets little of a core); not after
    # perloc.cpu.pin(), nor in a process it starts (the variables)
    bound = max(0.05, spinning / 5)
    assert asleep("import perloc.cpu; perloc.cpu.pin()\n", {}) < bound, spinning
    assert asleep("", IDLE_THREADS_SLEEP) < bound, spinning
    mine = {"OMP_WAIT_POLICY": "ACTIVE"}
    assert idle_threads_sleep(mine) == {"OPENBLAS_THREAD_TIMEOUT": "4"}
    assert mine["OMP_WAIT_POLICY"] == "ACTIVE"  # the user's choice kept


PROCESS_SETTINGS = ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES", "FAISS_OPT_LEVEL",
                    "FAISS_SIMD_LEVEL", "OPENCV_CPU_DISABLE", *IDLE_THREADS_SLEEP)


def _unpinned_env() -> dict:
    return {k: v for k, v in os.environ.items()
            if k not in PROCESS_SETTINGS and not k.startswith("MALLOC_")}


def test_import_perloc_changes_neither_the_environment_nor_the_allocator():
    # (the libraries perloc's steps load have their own: OpenCV sets LD_LIBRARY_PATH,
    # scikit-learn KMP_DUPLICATE_LIB_OK)
    code = ("import os, json; e = dict(os.environ); import perloc\n"
            "print(json.dumps(dict(os.environ) == e))")
    run = subprocess.run([sys.executable, "-c", code], env=_unpinned_env(),
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and json.loads(run.stdout) is True, run.stderr


def test_the_command_pins_first_and_a_late_pin_says_so():
    if platform.machine().lower() not in ("x86_64", "amd64") or \
            not {"avx2", "fma"} <= cpu_flags():
        pytest.skip("not an x86-64 CPU with AVX2 and FMA: perloc pins nothing here")
    code = ("import os, json; import perloc.cli\n"
            "print(json.dumps(os.environ.get('OPENBLAS_CORETYPE')))")
    run = subprocess.run([sys.executable, "-c", code], env=_unpinned_env(),
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout) == "Haswell"
    late = ("import warnings, numpy; import perloc.cpu\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always'); perloc.cpu.pin()\n"
            "print(w[0].message if w else '')")
    run = subprocess.run([sys.executable, "-c", late], env=_unpinned_env(),
                         capture_output=True, text=True, timeout=120)
    assert "after numpy was imported" in run.stdout, (run.stdout, run.stderr)
