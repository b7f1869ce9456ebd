"""Worker processes end with the process that started them, and leave Ctrl-C to it.

A ``kill -9`` of a perloc step must not leave its Dask workers or render processes
running on without it (they would go on burning CPU on tasks nobody collects). Each
such process watches its parent and exits as soon as it has been re-parented.

A Ctrl-C reaches every process of the terminal's process group: workers included.
Each would end with a traceback of its own (half-way through its imports, or from its
event loop) and a cluster being closed would assert on a worker that died starting.
So a worker process ignores SIGINT from its first import of perloc, and the process
that started it, which alone handles the interrupt, shuts it down.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

import psutil

PRELOAD = __name__  # the Dask worker preload that installs the watch
PARENT_ENV = "PERLOC_PARENT_PID"  # the pid a Dask worker's parent had when it started it


def exit_with_parent(parent: int | None = None, interval: float = 0.5) -> None:
    """Exit this process (at once, no clean-up) when its parent process is gone.

    ``parent``: the pid the parent had when it started this process (it may have died
    while this one was still starting); default, the present parent. A process forked by
    the parent's fork server (perloc.parallel.fork_context) watches that the server is
    still the parent's child."""
    parent = parent or os.getppid()
    server = os.getppid() if _parent_of(os.getppid()) == parent else None
    if server is not None:
        # forked by the parent's fork server, which lives as long as its children do: the
        # parent is gone when the server is re-parented
        def alive() -> bool:
            return os.getppid() == server and _parent_of(server) == parent
    else:
        def alive() -> bool:
            return os.getppid() == parent
    if not alive():
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(interval)
            if not alive():
                os._exit(1)

    threading.Thread(target=watch, daemon=True, name="perloc-exit-with-parent").start()


def dask_setup(*_args) -> None:
    """Dask's preload hook: runs in every worker process at start."""
    exit_with_parent(int(os.environ.get(PARENT_ENV, 0)) or None)


def _parent_of(pid: int) -> int | None:
    try:
        return psutil.Process(pid).ppid()
    except psutil.Error:
        return None


def _is_fork_server() -> bool:
    """This process is multiprocessing's fork server (its command imports it)."""
    return any("multiprocessing.forkserver import main" in a
               for a in getattr(sys, "orig_argv", ()))


def leave_interrupts_to_parent() -> bool:
    """Ignore SIGINT if this process is a worker a perloc process spawned (a
    multiprocessing child whose parent set ``PERLOC_PARENT_PID`` to its own pid).

    Called when perloc is first imported, which in a spawned worker is early: while
    multiprocessing re-imports the parent's main module. True if it ignores SIGINT."""
    # a fork server's children keep the handler it had after its imports (this one)
    spawned = "--multiprocessing-fork" in getattr(sys, "orig_argv", ()) or _is_fork_server()
    if not spawned or os.environ.get(PARENT_ENV) != str(os.getppid()):
        return False
    if threading.current_thread() is not threading.main_thread():
        return False
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    return True
