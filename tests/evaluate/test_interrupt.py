"""``perloc evaluate`` killed and interrupted at random moments: the rerun writes what an
uninterrupted run writes (timing columns apart)."""

from __future__ import annotations

import csv
import random
import shutil
import signal

from perloc.cli import main
from perloc.layout import LOCK_FILE
from tests.interrupt import digest, disk_full_run, exists, interrupt, leftovers, timed_run

TIMED = ["results.md", "results.csv", "report.html", "results_intervals.md"]


def _results(out):
    with open(out / "results.csv", newline="") as f:
        return [{k: v for k, v in row.items() if "ms" not in k} for row in csv.DictReader(f)]


def test_evaluate_killed_and_interrupted_resumes_to_the_same_results(city_dataset, tmp_path):
    dataset = tmp_path / "dataset"
    shutil.copytree(city_dataset, dataset, ignore=shutil.ignore_patterns("models", LOCK_FILE))
    model = dataset / "models" / "fv128"
    assert main(["train", str(dataset), "--encoding", "fv128", "-o", str(model), "--negatives",
                 "40", "--negative-radius", "40", "--pvalue-k", "100"]) == 0
    queries = str(city_dataset.parent / "city" / "queries.csv")
    reference, out = tmp_path / "reference", tmp_path / "stopped"
    seconds = timed_run(["evaluate", str(model), "--queries", queries, "-o", str(reference)])
    args = ["evaluate", str(model), "--queries", queries, "-o", str(out)]
    started = exists(out / LOCK_FILE)
    disk_full_run(args, 64 << 10)
    codes = interrupt(args, [(sig, started, 0.6 * seconds) for sig in
                             (signal.SIGKILL, signal.SIGINT, signal.SIGKILL, signal.SIGKILL)],
                      random.Random(14))
    assert codes.count(0) < len(codes), codes
    assert main(args) == 0
    assert digest(out, TIMED) == digest(reference, TIMED)
    assert _results(out) == _results(reference)
    assert not leftovers(out)
