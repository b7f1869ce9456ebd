"""Rendering a city in a pool of processes, one per core.

Each worker process builds its own copy of the city from its configuration (the
city is deterministic in it), so nothing large is pickled; tasks are module-level
functions that take the worker's city as their first argument.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor

import cv2

from perloc.cpu import pin
from perloc.parallel import fork_context, warn_if_unguarded
from perloc.sim.city import City, CityConfig
from perloc.watchdog import PARENT_ENV, exit_with_parent

_WORKER_CITY: City | None = None


def _start_worker(config: dict, parent: int | None = None) -> None:
    global _WORKER_CITY
    if parent:
        exit_with_parent(parent)  # not left rendering after a kill -9 of the server's process
    cv2.setNumThreads(1)
    _WORKER_CITY = City(CityConfig.from_json(config))


def run_in_worker(task: Callable, *args):
    """``task(city, *args)`` with the worker's city (submit this to a :func:`city_pool`)."""
    return task(_WORKER_CITY, *args)


def city_pool(config: CityConfig, workers: int) -> Executor:
    """``workers`` processes, each holding the city of ``config``.

    Forked by the fork server (:func:`perloc.parallel.fork_context`), not by this
    process: the server is threaded, and a lock forked from it can stay locked.
    Called from a script's top level without the ``__main__`` guard, one thread of this
    process instead (a spawned process would run the script again).
    """
    if warn_if_unguarded("render processes"):
        return ThreadPoolExecutor(1, initializer=_start_worker, initargs=(config.to_json(),))
    os.environ[PARENT_ENV] = str(os.getpid())  # they leave Ctrl-C to this process
    pin(warn_late=False)  # (the fork server's environment is the workers')
    return ProcessPoolExecutor(workers, mp_context=fork_context(),
                               initializer=_start_worker,
                               initargs=(config.to_json(), os.getpid()))
