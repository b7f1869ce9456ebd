"""The Python API in scripts: Dask-backed steps with and without the ``__main__`` guard."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from perloc.features.store import FeatureStore

ROOT = Path(__file__).resolve().parents[1]

EXTRACT = """
from perloc.features.extract import extract_features
from perloc.features.sift import SiftConfig
names = sorted(p.name for p in __import__("pathlib").Path({images!r}).glob("*.png"))
extract_features({images!r}, names, {out!r}, SiftConfig(max_keypoints=300), n_workers=2,
                 progress=False)
print("done")
"""


@pytest.fixture(scope="module")
def images(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("images")
    rng = np.random.default_rng(3)
    for i in range(6):
        noise = cv2.GaussianBlur(rng.integers(0, 255, (160, 200), dtype=np.uint8), (0, 0), 2)
        cv2.imwrite(str(folder / f"img{i}.png"), cv2.equalizeHist(noise))
    return folder


def _run(code: str, tmp_path: Path, how: str = "file") -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    kw = {"env": env, "capture_output": True, "text": True, "timeout": 300, "cwd": tmp_path}
    if how == "file":
        script = tmp_path / "script.py"
        script.write_text(code)
        return subprocess.run([sys.executable, str(script)], **kw)
    if how == "stdin":
        return subprocess.run([sys.executable, "-"], input=code, **kw)
    return subprocess.run([sys.executable, "-c", code], **kw)


def _features(path: Path) -> dict[str, np.ndarray]:
    with FeatureStore(path) as store:
        return {name: np.concatenate([k.ravel(), d.ravel()]) for name, k, d in store.items()}


def test_script_without_main_guard_works_on_threads_and_says_so(images, tmp_path):
    unguarded = _run(EXTRACT.format(images=str(images), out=str(tmp_path / "a.h5")), tmp_path)
    assert unguarded.returncode == 0, unguarded.stderr
    assert unguarded.stdout.count("done") == 1  # the script ran once, not once per worker
    warnings = [line for line in unguarded.stderr.splitlines() if "warning" in line]
    script = tmp_path / "script.py"
    assert warnings == [f"perloc: warning: {script}:5 starts Dask workers outside 'if "
                        "__name__ == \"__main__\":'; they run as threads of this process. "
                        "Put the call under the guard to run them as processes."]
    assert "Traceback" not in unguarded.stderr and "Nanny" not in unguarded.stderr

    guarded_code = ("if __name__ == '__main__':\n"
                    + textwrap.indent(EXTRACT.format(images=str(images),
                                                     out=str(tmp_path / "b.h5")), "    "))
    guarded = _run(guarded_code, tmp_path)
    assert guarded.returncode == 0, guarded.stderr
    assert "warning" not in guarded.stderr
    a, b = _features(tmp_path / "a.h5"), _features(tmp_path / "b.h5")
    assert a.keys() == b.keys() and len(a) == 6
    assert all(np.array_equal(a[k], b[k]) for k in a)  # threads = processes, bit for bit


def test_code_without_a_main_file(images, tmp_path):
    """``python -c`` (as a notebook): nothing to import again, worker processes work. A
    script on stdin cannot be imported again: threads, and a warning."""
    run = _run(EXTRACT.format(images=str(images), out=str(tmp_path / "c.h5")), tmp_path, "-c")
    assert run.returncode == 0, run.stderr
    assert "warning" not in run.stderr and run.stdout.count("done") == 1
    assert len(_features(tmp_path / "c.h5")) == 6
    run = _run(EXTRACT.format(images=str(images), out=str(tmp_path / "d.h5")), tmp_path,
               "stdin")
    assert run.returncode == 0, run.stderr
    assert "perloc: warning: a script read from <stdin> cannot be imported" in run.stderr
    assert "Traceback" not in run.stderr
    assert _features(tmp_path / "d.h5").keys() == _features(tmp_path / "c.h5").keys()


def test_unguarded_script_renders_query_photos_in_this_process(tmp_path):
    code = textwrap.dedent(f"""
        from perloc.sim.build import build_city
        from perloc.sim.city import CityConfig
        build_city(CityConfig(seed=5, blocks=(1, 1)), {str(tmp_path / 'city')!r},
                   n_queries=2, query_pano_width=512, progress=False, workers=2)
        print("done")
    """)
    run = _run(code, tmp_path)
    assert run.returncode == 0, run.stderr
    assert run.stdout.count("done") == 1
    assert "starts render processes outside" in run.stderr
    assert len(list((tmp_path / "city" / "queries").glob("*.jpg"))) == 2


@pytest.mark.parametrize(("source", "guarded"), [
    ("if __name__ == '__main__':\n    x = 1\n", True),
    ("if '__main__' == __name__:\n    x = 1\n", True),
    ("x = 1\n", False),
    ("if __name__ != '__main__':\n    x = 1\n", False),
    ("def f():\n    x = 1\n", False),
])
def test_guard_detection(source, guarded, tmp_path):
    from perloc.parallel import _guarded_lines

    path = tmp_path / "s.py"
    path.write_text(source)
    lines = _guarded_lines(str(path), path.stat().st_mtime)
    assert any(a <= 2 <= b for a, b in lines) == guarded


def _process_tree(pid: int) -> list[int]:
    kids = [int(k) for k in subprocess.run(["pgrep", "-P", str(pid)], capture_output=True,
                                           text=True).stdout.split()]
    return kids + [g for k in kids for g in _process_tree(k)]


HOLDS_WORKERS = """
import os, time
from perloc.parallel import make_client
if __name__ == "__main__":
    client, cluster = make_client(n_workers=2)
    client.wait_for_workers(2)
    print(os.getpid(), flush=True)
    time.sleep(600)
"""


def test_worker_processes_end_with_a_killed_parent(tmp_path):
    script = tmp_path / "hold.py"
    script.write_text(HOLDS_WORKERS)
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        pid = int(proc.stdout.readline())
        tree = _process_tree(pid)
        assert len(tree) >= 2  # the two workers (and multiprocessing's resource tracker)
    finally:
        proc.kill()
        proc.wait()
    deadline = time.time() + 10
    while time.time() < deadline and any(Path(f"/proc/{p}").exists() for p in tree):
        time.sleep(0.1)
    assert not [p for p in tree if Path(f"/proc/{p}").exists()]


INTERRUPTED_WHILE_STARTING = """
import signal, sys, time
from perloc.parallel import make_client
if __name__ == "__main__":
    # as from a terminal, also when the suite runs in the background (``make test &``
    # starts it with SIGINT ignored, which Python would inherit)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        client, cluster = make_client(n_workers=2)
        print("started", flush=True)
        time.sleep(600)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
"""


def _ignores_sigint(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    ignored = int(next(line.split()[1] for line in status.splitlines()
                       if line.startswith("SigIgn:")), 16)
    return bool(ignored & (1 << (signal.SIGINT - 1)))


def _spawned(pid: int) -> list[int]:
    """The worker processes under ``pid``: spawned, or forked by its fork server."""
    tree = _process_tree(pid)
    # (a forked worker has its server's command line)
    servers = {k for k in tree if b"multiprocessing.forkserver import main" in _cmdline(k)
               and _parent(k) == pid}
    return [k for k in tree if b"--multiprocessing-fork" in _cmdline(k) or _parent(k) in servers]


def _parent(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return None


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:  # it ended after it was listed
        return b""


@pytest.mark.parametrize("moment", ["workers starting", "workers running"])
def test_ctrl_c_to_the_whole_group_while_workers_start_ends_in_one_line(moment, tmp_path):
    """A terminal's Ctrl-C goes to every process of its group. Workers half-way through
    their start must neither print tracebacks nor make the cluster's close assert."""
    script = tmp_path / "start.py"
    script.write_text(INTERRUPTED_WHILE_STARTING)
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        deadline = time.time() + 60
        if moment == "workers running":
            assert proc.stdout.readline() == "started\n"
        else:  # both workers exist and have imported perloc, but are not up yet
            while time.time() < deadline:
                workers = _spawned(proc.pid)
                if len(workers) == 2 and all(_ignores_sigint(w) for w in workers):
                    break
                time.sleep(0.01)
            assert len(workers) == 2, "the workers never started ignoring SIGINT"
        tree = _process_tree(proc.pid)
        os.killpg(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    assert err.splitlines() == ["interrupted"], err
    deadline = time.time() + 10
    while time.time() < deadline and any(Path(f"/proc/{p}").exists() for p in tree):
        time.sleep(0.1)
    assert not [p for p in tree if Path(f"/proc/{p}").exists()]


def _square(x: int) -> int:
    return x * x


def test_steps_in_a_shared_cluster_start_their_workers_once():
    from perloc.parallel import Runner, release_shared_cluster, shared_cluster

    cores = os.cpu_count() or 1
    with shared_cluster():  # of the default size, one worker per core, as the steps ask
        with Runner() as first:
            address = first.client.scheduler.address
            workers = set(first.client.scheduler_info()["workers"])
            assert first.map(_square, [(2,), (3,)]) == [4, 9]
        with Runner(None, cores) as second:
            # the same scheduler and worker processes, a client of its own
            assert second.client.scheduler.address == address
            assert set(second.client.scheduler_info()["workers"]) == workers
            assert second.map(_square, [(4,)]) == [16]
            assert second.client is not first.client
        other_size = 1 if cores > 1 else 2
        with Runner(None, other_size) as other:  # another size: a cluster of its own
            assert other.client.scheduler.address != address
            assert len(other.client.scheduler_info()["workers"]) == other_size
        # released between a build's steps: the next step's workers are new processes
        release_shared_cluster()
        with Runner() as third:
            assert third.client.scheduler.address != address
            assert not set(third.client.scheduler_info()["workers"]) & workers
            assert third.map(_square, [(5,)]) == [25]
            fresh = third.client.scheduler.address
    from dask.distributed import Client

    for closed in (address, fresh):  # closed on release, and with the block
        with pytest.raises(OSError):
            Client(closed, timeout=2)


def _profiler_threads() -> list[str]:
    import threading

    return [t.name for t in threading.enumerate() if t.name == "Profile"]


def test_perlocs_workers_run_no_statistical_profiler():
    # Dask's profiler samples each of its processes' threads 100 times a second; perloc's
    # clusters serve no dashboard that would show it (perloc.parallel.CLUSTER_CONFIG)
    import dask.config

    from perloc.parallel import Runner

    with Runner(n_workers=2) as runner:
        assert runner.client.run(_profiler_threads) and \
            all(names == [] for names in runner.client.run(_profiler_threads).values())
        assert set(runner.client.run(dask.config.get, "distributed.worker.profile.enabled")
                   .values()) == {False}
    assert dask.config.get("distributed.worker.profile.enabled")  # the user's setting kept
