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


def exit_with_parent(interval: float = 0.5) -> None:
    """Exit this process (at once, no clean-up) when its parent process is gone."""
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(interval)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, daemon=True, name="perloc-exit-with-parent").start()


def dask_setup(*_args) -> None:
    """Dask's preload hook: runs in every worker process at start."""
    exit_with_parent()
