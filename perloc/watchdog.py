"""Worker processes end with the process that started them.

A ``kill -9`` of a perloc step must not leave its Dask workers or render processes
running on without it (they would go on burning CPU on tasks nobody collects). Each
such process watches its parent and exits as soon as it has been re-parented.
"""

from __future__ import annotations

import os
import threading
import time

PRELOAD = __name__  # the Dask worker preload that installs the watch
PARENT_ENV = "PERLOC_PARENT_PID"  # the pid a Dask worker's parent had when it started it


def exit_with_parent(parent: int | None = None, interval: float = 0.5) -> None:
    """Exit this process (at once, no clean-up) when its parent process is gone.

    ``parent``: the pid the parent had when it started this process (it may have died
    while this one was still starting); default, the present parent."""
    parent = parent or os.getppid()
    if os.getppid() != parent:
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(interval)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, daemon=True, name="perloc-exit-with-parent").start()


def dask_setup(*_args) -> None:
    """Dask's preload hook: runs in every worker process at start."""
    exit_with_parent(int(os.environ.get(PARENT_ENV, 0)) or None)
