"""``perloc train`` killed in each of its steps (negatives, verified positives, SVMs,
p-value tables) and interrupted once: the rerun gives the model of a run never stopped."""

from __future__ import annotations

import json
import random
import shutil
import signal

from perloc.cli import main
from perloc.layout import LOCK_FILE
from tests.interrupt import digest, disk_full_run, exists, interrupt, leftovers, timed_run
from tests.learn.conftest import SMALL_TRAIN


def _manifest(model):
    manifest = json.loads((model / "manifest.json").read_text())
    assert "timings_s" not in manifest  # wall times, the one thing that differs between runs,
    #                                     are in timings.json
    return manifest


def test_train_killed_in_every_step_resumes_to_the_same_model(city_dataset, tmp_path):
    dataset = tmp_path / "dataset"
    shutil.copytree(city_dataset, dataset, ignore=shutil.ignore_patterns("models", LOCK_FILE))
    args = ["train", str(dataset), "--encoding", "bow1k", "--workers", "2",
            "--negatives", str(SMALL_TRAIN.negatives.count), "--negative-radius",
            str(SMALL_TRAIN.negatives.radius), "--pvalue-k", str(SMALL_TRAIN.pvalue_k)]
    reference, model = tmp_path / "reference", tmp_path / "stopped"
    timed_run([*args, "-o", str(reference)])
    steps = [exists(model / LOCK_FILE),                # mining negatives
             exists(model / "negatives.json"),         # verifying extra positives
             exists(model / "svm" / "params.json"),    # the SVMs
             exists(model / "biases.npy")]             # the p-value tables
    disk_full_run([*args, "-o", str(model)], 64 << 10)
    # each kill lands soon after its step has started: the steps take a second or less here
    kills = [(signal.SIGKILL, step, 0.3) for step in steps]
    kills.insert(3, (signal.SIGINT, steps[2], 0.3))
    codes = interrupt([*args, "-o", str(model)], kills, random.Random(13))
    assert codes.count(0) <= 1, codes
    assert main([*args, "-o", str(model)]) == 0
    skip = ["timings.json"]  # the wall times; the manifest is compared byte for byte
    assert digest(model, skip) == digest(reference, skip)
    assert _manifest(model) == _manifest(reference)
    assert not leftovers(model)
