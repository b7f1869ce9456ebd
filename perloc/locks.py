"""One writer per folder: an OS file lock that a crash releases.

Every step that writes a folder (a dataset, an encoding, a model, an evaluation)
holds :func:`writing` on it for as long as it writes. A second perloc process
that wants to write the same folder stops at once with one line naming the
holder, instead of interleaving its files with the first one's. Readers
(``query``, ``evaluate`` reading a model, ``serve``) take no lock and are never
blocked. The lock is ``flock`` on ``FOLDER/.perloc.lock``: the kernel drops it
when the holder exits, however it exits (``kill -9`` included), so a crash
never leaves a folder locked.

Holding the lock also makes it safe to clear what a killed writer left behind:
temporary files of :mod:`perloc.io` (``*.perloc-tmp``) in the folder and in its
sub-folders that are not folders of their own (no lock file of their own).
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from perloc.errors import PerlocError
from perloc.io import TMP_SUFFIX, OutputError
from perloc.layout import LOCK_FILE


class FolderBusy(PerlocError):
    """Another process is writing the folder."""

    exit_code = 3  # not a usage error: the same command works once the holder is done


_guard = threading.Lock()
_held: dict[str, list[int]] = {}  # real path -> [file descriptor, depth]


def _holder(fd: int) -> str:
    try:
        info = json.loads(os.pread(fd, 4096, 0).decode("utf-8") or "{}")
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info["since"]))
        return (f"'{info['step']}' (pid {info['pid']} on {info['host']}, since {since})")
    except (OSError, ValueError, KeyError, TypeError):
        return "another perloc process"


def _acquire(folder: Path, step: str) -> int:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(folder / LOCK_FILE, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        raise OutputError(f"{folder}: cannot write ({exc.strerror})") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _holder(fd)
        os.close(fd)
        raise FolderBusy(f"{folder}: being written by {holder}; wait until it has finished "
                         "or stop it (a stopped step resumes where it was)") from None
    info = {"step": step, "pid": os.getpid(), "host": socket.gethostname(),
            "since": time.time(), "argv": sys.argv[:8]}
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps(info).encode("utf-8"), 0)
    return fd


def clear_temporary(folder: Path) -> int:
    """Remove the temporary files a killed writer left in ``folder`` (and in its
    sub-folders that have no lock of their own); the number removed."""
    removed = 0
    for root, dirs, files in os.walk(folder):
        if Path(root) != folder and LOCK_FILE in files:
            dirs[:] = []  # a folder of its own: its writer clears it
            continue
        for name in files:
            if name.endswith(TMP_SUFFIX):
                try:
                    os.unlink(os.path.join(root, name))
                    removed += 1
                except OSError:
                    pass
    return removed


@contextmanager
def writing(folder: str | Path, step: str) -> Iterator[Path]:
    """Hold the write lock of ``folder`` (created if needed) for the ``with`` block.

    Re-entrant within a process (a step calling another step on the same folder).
    Raises :class:`FolderBusy` if another process holds it."""
    folder = Path(folder)
    key = os.path.realpath(folder)
    with _guard:
        entry = _held.get(key)
        if entry is None:
            entry = _held[key] = [_acquire(folder, step), 0]
            clear_temporary(folder)
        entry[1] += 1
    try:
        yield folder
    finally:
        with _guard:
            entry[1] -= 1
            if entry[1] == 0:
                del _held[key]
                # emptied, not removed: removing a lock file lets two writers hold two
                # inodes; empty, a finished folder's lock file is the same after any run
                os.ftruncate(entry[0], 0)
                fcntl.flock(entry[0], fcntl.LOCK_UN)
                os.close(entry[0])


def is_locked(folder: str | Path) -> bool:
    """Whether some process (this one included) holds ``folder``'s write lock."""
    key = os.path.realpath(folder)
    if key in _held:
        return True
    try:
        fd = os.open(Path(folder) / LOCK_FILE, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
