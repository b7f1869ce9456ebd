"""One writer per folder: a second writer stops at once naming the holder; readers go on."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from perloc.cli import main
from perloc.io import TMP_SUFFIX
from perloc.layout import LOCK_FILE
from perloc.locks import FolderBusy, is_locked, writing

HOLD = """
import sys, time
from perloc.locks import writing
with writing(sys.argv[1], "perloc train"):
    print("locked", flush=True)
    time.sleep(600)
"""


def _hold(folder: Path) -> subprocess.Popen:
    """Another process holding ``folder``'s write lock (until killed)."""
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE,
                            text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != LOCK_FILE}


def test_second_writer_refused_naming_the_holder_and_released_by_kill(tmp_path):
    folder = tmp_path / "model"
    holder = _hold(folder)
    try:
        assert is_locked(folder)
        with pytest.raises(FolderBusy) as err:
            with writing(folder, "perloc train"):
                pass
        message = str(err.value)
        assert f"pid {holder.pid}" in message and "'perloc train'" in message
        assert "\n" not in message
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    # the kernel dropped the lock with the process: no stale lock after a crash
    assert not is_locked(folder)
    with writing(folder, "perloc train"):
        assert is_locked(folder)
    assert not is_locked(folder)


def test_reentrant_in_one_process_and_clears_a_killed_writers_temporary_files(tmp_path):
    folder = tmp_path / "encoding"
    (folder / "queries").mkdir(parents=True)
    own = tmp_path / "encoding" / "sub"  # a folder of its own writer: not touched
    own.mkdir()
    leftovers = [folder / f".names.txt.abc{TMP_SUFFIX}", folder / "queries" / f".x{TMP_SUFFIX}"]
    kept = own / f".y{TMP_SUFFIX}"
    for p in [*leftovers, kept]:
        p.write_bytes(b"partial")
    (own / LOCK_FILE).write_text("")
    with writing(folder, "perloc encode"):
        with writing(folder, "perloc encode --queries"):
            assert is_locked(folder)
        assert is_locked(folder)
    assert not is_locked(folder)
    assert not any(p.exists() for p in leftovers)
    assert kept.exists()


@pytest.mark.parametrize("command", [
    ["features", "{dataset}"],
    ["encode", "{dataset}", "--method", "fv128"],
    ["train", "{dataset}", "--encoding", "fv128", "-o", "{model}"],
    ["evaluate", "{model}", "--queries", "{queries}", "-o", "{evaluation}"],
    ["fit-confidence", "{model}", "{queries}"],
])
def test_cli_step_refuses_a_folder_being_written(command, city_dataset, tmp_path, capsys):
    model = tmp_path / "model"
    evaluation = tmp_path / "evaluation"
    train_args = ["train", str(city_dataset), "--encoding", "fv128", "-o", str(model),
                  "--negatives", "40", "--negative-radius", "40", "--no-pvalue"]
    if command[0] in ("evaluate", "fit-confidence"):
        assert main(train_args) == 0
    args = [a.format(dataset=city_dataset, model=model, evaluation=evaluation,
                     queries=city_dataset.parent / "city" / "queries.csv") for a in command]
    target = {"features": city_dataset, "encode": city_dataset / "encodings" / "fv128",
              "train": model, "evaluate": evaluation, "fit-confidence": model}[command[0]]
    before = _digest(city_dataset)
    holder = _hold(target)
    try:
        capsys.readouterr()
        t0 = time.perf_counter()
        assert main(args) == 3
        assert time.perf_counter() - t0 < 10  # at once, not after the work
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"perloc: error: {target}: being written by 'perloc train' "
                              f"(pid {holder.pid}")
        assert "\n" not in err
    finally:
        holder.kill()
        holder.wait()
    assert _digest(city_dataset) == before


def test_readers_are_not_blocked_by_a_writer(city_dataset, tmp_path, capsys):
    model = tmp_path / "model"
    assert main(["train", str(city_dataset), "--encoding", "fv128", "-o", str(model),
                 "--negatives", "40", "--negative-radius", "40", "--no-pvalue"]) == 0
    image = sorted((city_dataset.parent / "city" / "queries").glob("*.jpg"))[0]
    capsys.readouterr()
    assert main(["query", str(model), str(image), "--top", "3"]) == 0
    alone = capsys.readouterr().out
    holder = _hold(model)
    try:
        assert main(["query", str(model), str(image), "--top", "3"]) == 0
        assert capsys.readouterr().out == alone
    finally:
        holder.kill()
        holder.wait()


def test_a_step_holds_the_lock_while_it_writes(tmp_path):
    """A real second ``perloc`` process is refused while the first one works."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    out = tmp_path / "scale"
    first = subprocess.Popen([sys.executable, "-m", "perloc.cli", "scale", "--tiny", "-o",
                              str(out)], env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 60
        while not is_locked(out) and first.poll() is None and time.time() < deadline:
            time.sleep(0.05)
        assert is_locked(out)
        second = subprocess.run([sys.executable, "-m", "perloc.cli", "scale", "--tiny", "-o",
                                 str(out)], env=env, capture_output=True, text=True)
        assert second.returncode == 3, second.stderr
        assert f"being written by 'perloc scale' (pid {first.pid}" in second.stderr
    finally:
        first.kill()
        first.wait()
