"""Dask for the steps that fan out: a local cluster sized to the machine, or a scheduler.

:class:`Runner` maps a module-level function over argument tuples on the
cluster, in order of completion with a progress bar, and hands the results
back by index; ``n_workers=0`` runs them in this process instead (tests,
notebooks, small jobs).
"""

from __future__ import annotations

import ast
import logging
import multiprocessing
import multiprocessing.forkserver
import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import lru_cache
from typing import Any

from tqdm import tqdm

from perloc.cpu import pin
from perloc.watchdog import PARENT_ENV, PRELOAD

# Learned state (a GMM's EM, k-means) depends on the thread count of the BLAS and OpenMP
# reductions it runs on: FV128's GMM of the demo took 53 EM iterations on one thread and 57
# on two, to other means. Every fit runs on this many threads, whatever the machine has,
# so that the same inputs give the same encoder (and recall) on a laptop and on 2-core CI.
FIT_THREADS = 2

def _is_main_test(test: ast.expr) -> bool:
    """``__name__ == "__main__"`` (either way round)."""
    if not (isinstance(test, ast.Compare) and len(test.ops) == 1
            and isinstance(test.ops[0], ast.Eq)):
        return False
    sides = [test.left, test.comparators[0]]
    return (any(isinstance(s, ast.Name) and s.id == "__name__" for s in sides)
            and any(isinstance(s, ast.Constant) and s.value == "__main__" for s in sides))


@lru_cache(maxsize=8)
def _guarded_lines(path: str, mtime: float) -> tuple[tuple[int, int], ...]:
    try:
        with open(path, encoding="utf-8") as f:
            tree = ast.parse(f.read(), path)
    except (OSError, SyntaxError, ValueError):
        return ((0, sys.maxsize),)  # cannot tell: assume guarded
    return tuple((node.lineno, node.end_lineno or node.lineno) for node in ast.walk(tree)
                 if isinstance(node, ast.If) and _is_main_test(node.test))


def unguarded_call() -> str | None:
    """``"script.py:LINE"`` when this call comes from a script's top-level code outside
    ``if __name__ == "__main__":``, ``"<stdin>"`` for a script read from standard input,
    None otherwise (a guarded script, a notebook, ``python -c``).

    Worker processes are spawned: each one imports the main script again, and an
    unguarded call in it would start a cluster inside every worker; a script without a
    file cannot be imported again at all."""
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    if not path:
        return None  # a notebook, python -c: nothing to import again
    if not os.path.isfile(path):
        return path
    frame = sys._getframe(1)
    while frame is not None and not (frame.f_code.co_name == "<module>"
                                     and frame.f_globals is vars(main)):
        frame = frame.f_back
    if frame is None:
        return None
    line = frame.f_lineno
    if any(a <= line <= b for a, b in _guarded_lines(path, os.path.getmtime(path))):
        return None
    return f"{path}:{line}"


def warn_if_unguarded(workers: str) -> str | None:
    """:func:`unguarded_call`, with a one-line warning on stderr when there is one: the
    caller then runs its ``workers`` as threads of this process instead."""
    where = unguarded_call()
    if where and ":" not in where:
        print(f"perloc: warning: a script read from {where} cannot be imported by {workers}; "
              "they run as threads of this process. Save it as a file to run them as "
              "processes.", file=sys.stderr)
    elif where:
        print(f"perloc: warning: {where} starts {workers} outside 'if __name__ == "
              "\"__main__\":'; they run as threads of this process. Put the call under the "
              "guard to run them as processes.", file=sys.stderr)
    return where


class _SharedSlot:
    """The local cluster of a :func:`shared_cluster` block, started by its first user."""

    def __init__(self, n_workers: int) -> None:
        self.n_workers = n_workers
        self.cluster = None


_SHARED: list[_SharedSlot] = []


@contextmanager
def shared_cluster(n_workers: int | None = None) -> Iterator[None]:
    """Within it, the local clusters the steps ask for (of this many workers: by default
    one per core) are one cluster, started when the first step needs it and closed at
    the end: a pipeline of a dozen Dask steps starts its worker processes once (each start
    costs about a second and the workers' imports), not once per step. Each step still has
    a client of its own, and closing it releases what the step left on the workers; a
    step that asks for another size (the scale run's one-worker check) starts its own."""
    slot = _SharedSlot(n_workers or os.cpu_count() or 1)
    _SHARED.append(slot)
    try:
        yield
    finally:
        _SHARED.remove(slot)
        if slot.cluster is not None:
            close_client(None, slot.cluster)


def release_shared_cluster() -> None:
    """Close the workers of the innermost :func:`shared_cluster`, if they started: the next
    step that asks for workers starts them afresh. A build calls it before its steps that
    localize, so that what the earlier steps left in the workers (freed arrays, which
    perloc's allocator keeps; caches) does not stay under the localizers (the 2x2 build's
    self-check held 4.22 GiB with the workers of the steps before, 3.3 on fresh ones)."""
    if _SHARED and _SHARED[-1].cluster is not None:
        cluster, _SHARED[-1].cluster = _SHARED[-1].cluster, None
        close_client(None, cluster)


def make_client(scheduler: str | None = None, n_workers: int | None = None):
    """(client, cluster): on ``scheduler`` if given (cluster None), else on a new local
    cluster of ``n_workers`` single-threaded worker processes (inside
    :func:`shared_cluster`: a client of its cluster, and cluster None).

    Called from a script's top level without the ``__main__`` guard, the local workers
    are threads of this process instead (spawned processes would run the script again),
    with a one-line warning that names the fix."""
    from dask.distributed import Client

    if scheduler:
        return Client(scheduler), None
    workers = n_workers or os.cpu_count() or 1
    slot = _SHARED[-1] if _SHARED and _SHARED[-1].n_workers == workers else None
    if slot is None:
        return _local_cluster(workers)
    if slot.cluster is None:
        client, slot.cluster = _local_cluster(workers)
        return client, None
    return Client(slot.cluster), None


# What every worker imports before its first task (Dask, numpy, scipy, OpenCV, faiss, h5py:
# about 2 CPU-s a worker when each one imports them anew), imported once by the process the
# workers are forked from (multiprocessing's fork server): it starts with this process'
# first cluster and serves every later one (a build's fresh workers, a command's
# one-worker check, the test suite's clusters). A fork from it is as clean as a spawn:
# the server runs no thread of this process and holds none of its locks, and it starts
# after the CPU pin and PARENT_ENV are set (its environment is the workers').
# (perloc first: a Ctrl-C while the server imports the rest is left to this process)
FORK_SERVER_IMPORTS = (PRELOAD, "distributed", "numpy", "scipy.sparse", "cv2", "faiss",
                       "h5py")


# What a worker needs in its environment before numpy loads: one thread for BLAS and
# OpenMP (a worker per core) and a fixed hash seed. Dask's nanny sets these (its
# pre-spawn environment) in this process before it starts a worker; a forked worker has
# the fork server's environment instead, so the server starts with them. A value already
# set is kept, as Dask keeps it.
WORKER_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
              "PYTHONHASHSEED": "6640"}


def fork_context() -> multiprocessing.context.BaseContext:
    """The context of processes forked by this process' fork server, which imports
    :data:`FORK_SERVER_IMPORTS` when it starts (a worker's environment is this process'
    at that time, :data:`WORKER_ENV` included: set the CPU pin and PARENT_ENV before)."""
    for name, value in WORKER_ENV.items():
        os.environ.setdefault(name, value)
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(FORK_SERVER_IMPORTS))
    return context


def _fork_workers() -> None:
    import dask.distributed

    dask.config.set({"distributed.worker.multiprocessing-method": "forkserver"})
    for name, value in dask.config.get("distributed.nanny.pre-spawn-environ").items():
        if value is not None:  # (the nanny's own rule: a value already set is kept)
            os.environ.setdefault(name, str(value))
    fork_context()
    # started now, with these imports: Dask sets its own list when it first starts a worker
    multiprocessing.forkserver.ensure_running()


# Dask's statistical profiler samples every thread of every scheduler, nanny and worker
# process 100 times a second (for its dashboard's profile page, which perloc's clusters do
# not serve): 3% of the test suite's samples under py-spy. Off in perloc's clusters
# (benchmarks/bench_startup.py measures it); a cluster of the user's keeps its own settings.
CLUSTER_CONFIG = {"distributed.worker.profile.enabled": False}


def _local_cluster(workers: int):
    import dask.config
    from dask.distributed import Client, LocalCluster

    where = warn_if_unguarded("Dask workers")

    # worker processes exit with this one (their nannies live in it), even after kill -9
    preload = {} if where else {"preload": [PRELOAD]}
    os.environ[PARENT_ENV] = str(os.getpid())  # the workers inherit the environment
    pin(warn_late=False)  # and with it the CPU pin, whether or not this process has it
    if not where:
        _fork_workers()
    # The scheduler first, then the workers: a Ctrl-C while they start finds a cluster
    # this function holds, and can close. No dashboard, and the scheduler's HTTP server
    # (health, metrics) on a free loopback port, not 8787: two perloc jobs at once would
    # warn that the port is taken.
    client = cluster = None
    try:
        # (a nanny hands the configuration it was made under to its worker process)
        with dask.config.set(CLUSTER_CONFIG):
            cluster = LocalCluster(n_workers=0, threads_per_worker=1, processes=not where,
                                   dashboard_address=None,
                                   scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                                   silence_logs=logging.CRITICAL, **preload)
            client = Client(cluster)
            cluster.scale(workers)
            client.wait_for_workers(workers)
    except BaseException:
        close_client(client, cluster)
        raise
    return client, cluster


def close_client(client, cluster) -> None:
    """Close a client and its local cluster without the shutdown chatter of dying workers."""
    quiet = logging.getLogger("distributed")
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)
    try:
        if client is not None:
            client.close()
        if cluster is not None:
            _close_cluster(cluster)
    finally:
        quiet.setLevel(level)


def _close_cluster(cluster, patience: float = 60.0) -> None:
    # distributed refuses (AssertionError) to close a cluster whose workers are still
    # starting, as after a Ctrl-C in make_client: wait for them to come up, then close
    deadline = time.monotonic() + patience
    while True:
        try:
            cluster.close()
            return
        except AssertionError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


class Runner:
    """Maps chunk functions over a Dask cluster, or in this process with ``n_workers=0``.

    Use it as a context manager (or call :meth:`close`) so that a local cluster is shut
    down with the work.
    """

    def __init__(self, scheduler: str | None = None, n_workers: int | None = None) -> None:
        self.inline = n_workers == 0 and not scheduler
        self.client = self.cluster = None
        if not self.inline:
            self.client, self.cluster = make_client(scheduler, n_workers)

    def __enter__(self) -> Runner:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def scatter(self, obj: Any) -> Any:
        """A reference to ``obj`` on every worker (the object itself when inline)."""
        # hash=False: a key of its own, so that releasing an earlier scatter of the same
        # data (another step's) cannot cancel the work that holds this one
        return obj if self.inline else self.client.scatter(obj, broadcast=True, hash=False)

    def map(self, fn: Callable, args_list: list[tuple], desc: str = "", progress: bool = False,
            on_result: Callable[[int, Any], None] | None = None) -> list:
        """``[fn(*args) for args in args_list]``; ``on_result(i, result)`` as each finishes."""
        results: list = [None] * len(args_list)
        # closed on the way out of an interrupt too, so that the CLI's last line is its own
        with tqdm(total=len(args_list), desc=desc, unit="chunk", disable=not progress) as bar:
            if self.inline:
                for i, args in enumerate(args_list):
                    results[i] = fn(*args)
                    if on_result:
                        on_result(i, results[i])
                    bar.update(1)
            else:
                from dask.distributed import as_completed

                futures = [self.client.submit(fn, *args, pure=False) for args in args_list]
                index = {f.key: i for i, f in enumerate(futures)}
                for future in as_completed(futures):
                    i = index[future.key]
                    results[i] = future.result()
                    if on_result:
                        on_result(i, results[i])
                    future.release()
                    bar.update(1)
        return results

    def close(self) -> None:
        if self.client is not None:
            close_client(self.client, self.cluster)
            self.client = self.cluster = None


def local_runner(runner: Runner | None, scheduler: str | None = None,
                 n_workers: int | None = None) -> tuple[Runner, bool]:
    """(the given runner, False) or (a new one the caller must close, True)."""
    if runner is not None:
        return runner, False
    return Runner(scheduler, n_workers), True
