"""Dask for the steps that fan out: a local cluster sized to the machine, or a scheduler.

:class:`Runner` maps a module-level function over argument tuples on the
cluster, in order of completion with a progress bar, and hands the results
back by index; ``n_workers=0`` runs them in this process instead (tests,
notebooks, small jobs).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from typing import Any

from tqdm import tqdm


def make_client(scheduler: str | None = None, n_workers: int | None = None):
    """(client, cluster): on ``scheduler`` if given (cluster None), else on a new local
    cluster of ``n_workers`` single-threaded worker processes."""
    from dask.distributed import Client, LocalCluster

    if scheduler:
        return Client(scheduler), None
    cluster = LocalCluster(n_workers=n_workers or os.cpu_count() or 1, threads_per_worker=1,
                           processes=True, dashboard_address=None,
                           silence_logs=logging.CRITICAL)
    return Client(cluster), cluster


def close_client(client, cluster) -> None:
    """Close a client and its local cluster without the shutdown chatter of dying workers."""
    quiet = logging.getLogger("distributed")
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)
    try:
        client.close()
        if cluster is not None:
            cluster.close()
    finally:
        quiet.setLevel(level)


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
        bar = tqdm(total=len(args_list), desc=desc, unit="chunk", disable=not progress)
        results: list = [None] * len(args_list)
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
        bar.close()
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
