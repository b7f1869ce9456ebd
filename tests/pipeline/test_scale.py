"""perloc scale: every stage timed and weighed, reruns skip what is done, one worker = two."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import replace

import pytest

from perloc.cli import main
from perloc.pipeline.scale import ScaleConfig, ScaleError, StageLog, scale_table
from perloc.pipeline.steps import StageMonitor


def test_monitor_sees_memory_of_the_stage(tmp_path):
    # The memory is taken by a child process: this worker's own heap may hold freed
    # memory from earlier tests that a new block would reuse without growing RSS.
    hold = ("import sys, time, numpy as np; b = np.ones(300 * 2**20 // 8); b += 1; "
            "print(flush=True); time.sleep(1.0)")
    with StageMonitor(interval=0.05) as idle:
        time.sleep(0.3)
    with StageMonitor(interval=0.05) as busy:
        child = subprocess.Popen([sys.executable, "-c", hold], stdout=subprocess.PIPE)
        child.stdout.readline()  # the block is touched
        time.sleep(0.3)
        child.wait()
    assert busy.peak_rss - idle.peak_rss > 200 * 2**20
    assert busy.elapsed > idle.elapsed > 0


def test_an_interrupted_stage_adds_its_earlier_time(tmp_path):
    config = ScaleConfig(blocks=(1, 1))
    log = StageLog(tmp_path / "stages.json", config)
    # what a killed run leaves: the stage running, its heartbeat at 40 s
    log.update("features", status="running", seconds_before=0.0, seconds_running=40.0,
               runs=1, peak_rss=5 * 2**30)
    again = StageLog(tmp_path / "stages.json", config)
    again.run("features", lambda: {"images": 3}, progress=False)
    stage = json.loads((tmp_path / "stages.json").read_text())["stages"]["features"]
    assert stage["status"] == "done" and stage["runs"] == 2
    assert 40.0 <= stage["seconds"] < 45.0 and stage["peak_rss"] == 5 * 2**30
    calls = []
    again.run("features", lambda: calls.append(1), progress=False)
    assert not calls  # done: skipped
    with pytest.raises(ScaleError, match=r"other settings \(blocks\)"):
        StageLog(tmp_path / "stages.json", ScaleConfig(blocks=(2, 2)))
    # a setting only a stage not yet done reads may change (a default moved between two
    # sessions of a run); the record keeps what it was
    fewer = StageLog(tmp_path / "stages.json", replace(config, tuning_photos=7))
    assert fewer.data["config"]["tuning_photos"] == 7
    assert fewer.data["changed"] == [{"setting": "tuning_photos",
                                      "from": config.tuning_photos, "to": 7}]
    fewer.update("confidence map (self-tuning photos)", status="done")
    with pytest.raises(ScaleError, match="tuning_photos"):  # its stage is done now
        StageLog(tmp_path / "stages.json", replace(config, tuning_photos=9))
    table = scale_table({"1x1": again.data})
    assert "| features | 40 s" in table


def test_the_table_lists_stages_in_the_order_they_run_and_their_growth(tmp_path):
    def run(seconds: float) -> dict:
        names = ["city and query photos", "crawl with history and cut-outs",
                 "features (rootSIFT, Dask)", "encode bow100k", "encode fv128",
                 "train bow100k", "evaluate", "1 worker = 2 workers"]
        stages = {n: {"status": "done", "seconds": seconds, "peak_rss": 2**30} for n in names}
        return {"stages": dict(sorted(stages.items()))}  # as stages.json stores them
    table = scale_table({"3x4": run(60.0), "8x8": run(300.0)})
    rows = [line.split(" | ")[0].lstrip("| ") for line in table.splitlines()[2:]]
    assert rows == ["city and query photos", "crawl with history and cut-outs",
                    "features (rootSIFT, Dask)", "encode bow100k", "encode fv128",
                    "train bow100k", "evaluate", "1 worker = 2 workers", "**total**"]
    assert "| 1 min 00 s, 1.00 GiB | 5 min 00 s, 1.00 GiB | x5.0, x1.0 |" in table


def test_tiny_scale_run_every_stage(tmp_path, capsys):
    out = tmp_path / "scale"
    assert main(["scale", "--tiny", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    log = json.loads((out / "1x1" / "stages.json").read_text())
    stages = log["stages"]
    assert all(s["status"] == "done" and s["peak_rss"] > 0 for s in stages.values())
    assert {"features (rootSIFT, Dask)", "train fv128", "evaluate"} <= set(stages)
    check = stages["1 worker = 2 workers"]["notes"]
    assert check["all_identical"] and check["fv128"]["weights_identical"]
    assert check["features"]["identical"] == check["features"]["images"] > 0
    assert "| **total** |" in printed and "FV128 w-norm" in printed
    assert "recall@1 by query condition" in printed
    # every query localized with the fusion of the sparse and the dense encoding
    localized = stages["localize (fv128+densevlad64)"]["notes"]
    assert localized["method"].startswith("FV128+DENSEVLAD64")
    assert 0 <= localized["recall_before"]["1"] <= localized["recall_before"]["20"] <= 1
    assert "perloc localize (FV128+DENSEVLAD64" in printed and "| + verification |" in printed
    assert "DENSEVLAD64 raw" in printed
    # the radius: 25 m, or narrower where the city leaves an image fewer than 20 far images
    trained = stages["train fv128"]["notes"]
    assert 0 < trained["negative_radius"] <= 25.0
    assert trained["negatives"]["images_with_fewer"] == 0
    seconds = {k: s["seconds"] for k, s in stages.items()}
    assert main(["scale", "--tiny", "-o", str(out)]) == 0  # a rerun does nothing again
    again = json.loads((out / "1x1" / "stages.json").read_text())["stages"]
    assert {k: s["seconds"] for k, s in again.items()} == seconds
    assert main(["scale", "--tiny", "--queries", "0", "-o", str(out)]) == 2
    assert "--queries 0" in capsys.readouterr().err
