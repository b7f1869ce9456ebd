"""``perloc features`` and ``perloc encode`` stopped by a full disk, killed (SIGKILL) and
interrupted (SIGINT) at random moments: the rerun gives the bytes of a run never stopped."""

from __future__ import annotations

import random
import shutil
import signal

from perloc.cli import main
from perloc.layout import LOCK_FILE
from tests.interrupt import digest, disk_full_run, exists, glob, interrupt, leftovers, timed_run

FEATURES = ["--max-keypoints", "500", "--workers", "2"]
IMAGES = 100  # two part files of 64 images


def _copy(city_dataset, tmp_path, name, keep_features=False):
    skip = ["encodings", "models"] + ([] if keep_features else ["features.h5"])
    out = tmp_path / name
    shutil.copytree(city_dataset, out, ignore=shutil.ignore_patterns(*skip, LOCK_FILE))
    return out


def test_features_killed_three_times_and_interrupted_resume_to_the_same_file(city_dataset,
                                                                            tmp_path):
    reference = _copy(city_dataset, tmp_path, "reference")
    images = tmp_path / "images.csv"
    with open(reference / "views.csv") as f:
        images.write_text("".join(f.readline() for _ in range(IMAGES + 1)))
    seconds = timed_run(["features", str(reference), "--csv", str(images), *FEATURES])
    out = _copy(city_dataset, tmp_path, "stopped")
    args = ["features", str(out), "--csv", str(images), *FEATURES]
    parts = out / "features.h5.parts"
    started, extracting = exists(out / LOCK_FILE), glob(parts, "part-*.h5")
    disk_full_run(args, 1 << 20)
    # a rerun finds the first part on disk at once and has only the rest to extract: its
    # kill comes within the first 15% of an uninterrupted run's time, or it finishes first
    early, late = 0.6 * seconds, 0.15 * seconds
    codes = interrupt(args,
                      [(signal.SIGKILL, started, early), (signal.SIGKILL, extracting, late),
                       (signal.SIGINT, extracting, late), (signal.SIGKILL, extracting, late)],
                      random.Random(11))
    assert codes.count(-signal.SIGKILL) >= 2, codes  # the kills landed mid-run
    assert main(args) == 0
    assert (out / "features.h5").read_bytes() == (reference / "features.h5").read_bytes()
    assert not leftovers(out)


def test_encode_killed_and_interrupted_resumes_to_the_same_encoding(city_dataset, tmp_path):
    args = ["--method", "bow1k", "--sample-images", "60"]
    reference = _copy(city_dataset, tmp_path, "reference", keep_features=True)
    seconds = timed_run(["encode", str(reference), *args])
    out = _copy(city_dataset, tmp_path, "stopped", keep_features=True)
    started = exists(out / "encodings" / "bow1k" / LOCK_FILE)
    disk_full_run(["encode", str(out), *args], 64 << 10)
    codes = interrupt(["encode", str(out), *args],
                      [(sig, started, 0.6 * seconds)
                       for sig in (signal.SIGKILL, signal.SIGINT, signal.SIGKILL)],
                      random.Random(12))
    assert codes.count(0) < len(codes), codes
    assert main(["encode", str(out), *args]) == 0
    assert digest(out / "encodings") == digest(reference / "encodings")
    assert not leftovers(out)
