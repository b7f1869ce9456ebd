"""Interrupting perloc steps for real: a ``perloc`` process, a signal at a random moment
after a chosen point of its work, then the same command again."""

from __future__ import annotations

import hashlib
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from perloc.io import TMP_SUFFIX
from perloc.layout import LOCK_FILE

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}

Ready = Callable[[], bool]


def digest(folder: Path, skip: Iterable[str] = ()) -> dict[str, str]:
    """SHA-256 of every file under ``folder`` but the lock and the ``skip`` names."""
    skip = {LOCK_FILE, *skip}
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name not in skip}


def leftovers(folder: Path) -> list[Path]:
    """Temporary files and unfinished parts left under ``folder``."""
    return [p for p in folder.rglob("*")
            if p.name.endswith(TMP_SUFFIX) or p.name.endswith(".parts")]


def exists(*paths: Path) -> Ready:
    return lambda: all(p.exists() for p in paths)


def glob(folder: Path, pattern: str) -> Ready:
    return lambda: folder.is_dir() and any(folder.glob(pattern))


def interrupt(args: list[str], kills: list[tuple[signal.Signals, Ready, float]],
              rng: random.Random, timeout: float = 300.0) -> list[int]:
    """Run ``perloc ARGS`` once per kill ``(signal, ready, seconds)``: wait until
    ``ready()``, then a random time of up to ``seconds``, then send the signal. The exit
    codes (-9 for a kill, 130 for an interrupt; 0 if the run finished first)."""
    codes = []
    for sig, ready, seconds in kills:
        proc = subprocess.Popen([sys.executable, "-m", "perloc.cli", *args], env=ENV,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        end = time.time() + timeout
        while not ready() and proc.poll() is None and time.time() < end:
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, seconds))
        proc.send_signal(sig)
        try:
            _, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise AssertionError(f"perloc {' '.join(args)} did not stop on {sig.name}") from None
        if sig == signal.SIGINT and proc.returncode == 130:
            assert err.rstrip().endswith("perloc: interrupted"), err[-2000:]
        codes.append(proc.returncode)
    return codes


def timed_run(args: list[str]) -> float:
    """``perloc ARGS`` to completion in a process of its own; its wall time."""
    t0 = time.perf_counter()
    run = subprocess.run([sys.executable, "-m", "perloc.cli", *args], env=ENV,
                         capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    return time.perf_counter() - t0


def disk_full_run(args: list[str], max_bytes: int) -> str:
    """``perloc ARGS`` where no file may grow past ``max_bytes`` (RLIMIT_FSIZE: a write
    beyond it fails as on a full disk); asserts the one-line error and exit code 2, and
    returns that line."""
    import resource

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (max_bytes, max_bytes))

    run = subprocess.run([sys.executable, "-m", "perloc.cli", *args], env=ENV,
                         preexec_fn=limit, capture_output=True, text=True, timeout=600)
    assert run.returncode == 2, run.stderr[-3000:]
    assert "Traceback" not in run.stderr, run.stderr[-3000:]
    line = [line for line in run.stderr.splitlines() if line.strip()][-1]
    assert line.startswith("perloc: error: ") and "cannot write (File too large)" in line, line
    return line
