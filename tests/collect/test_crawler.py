from __future__ import annotations

import csv
import hashlib
import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from perloc.cli import main
from perloc.collect.area import Circle
from perloc.collect.client import ClientConfig
from perloc.collect.crawler import CrawlConfig, crawl
from perloc.collect.dataset import ViewConfig
from perloc.geo.naming import parse_file_name
from perloc.layout import LOCK_FILE
from tests.collect.conftest import area_of, reachable_inside

VIEWS = ViewConfig(yaws=4, pitches=(4.0,), size=(160, 120), depth=True)
ZOOM = 1


def dataset_digest(folder: Path) -> dict[str, str]:
    """sha256 of every dataset file (the crawl state is not part of the dataset)."""
    out = {}
    for path in sorted(folder.rglob("*")):
        if path.is_file() and not path.name.startswith(("crawl_state.sqlite", LOCK_FILE)):
            out[str(path.relative_to(folder))] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def set_faults(server, **kw) -> None:
    req = urllib.request.Request(f"{server.url}/_perloc/faults", data=json.dumps(kw).encode(),
                                 method="POST")
    urllib.request.urlopen(req).read()


def crawl_args(server, city, out: Path) -> list[str]:
    lat, lng, radius = area_of(city)
    return ["collect", "--seed", f"{lat},{lng}", "--circle", f"{lat},{lng},{radius}",
            "--history", "--zoom", str(ZOOM), "--yaws", "4", "--pitches", "4",
            "--size", "160x120", "--depth", "--base", server.url, "-o", str(out)]


@pytest.fixture(scope="module")
def reference(crawl_server, crawl_city, tmp_path_factory):
    """A fault-free crawl: the dataset every other crawl must reproduce byte for byte."""
    set_faults(crawl_server)
    out = tmp_path_factory.mktemp("reference") / "ds"
    assert main(crawl_args(crawl_server, crawl_city, out)) == 0
    return out


def test_crawl_finds_exactly_the_panoramas_inside(reference, crawl_city):
    lat, lng, radius = area_of(crawl_city)
    seed = crawl_city.nearest(lat, lng, 50)
    truth = reachable_inside(crawl_city, seed, lat, lng, radius, history=True)
    with open(reference / "panoramas.csv") as f:
        rows = {r["pano_id"]: r for r in csv.DictReader(f)}
    assert set(rows) == truth
    dates = {r["date"] for r in rows.values()}
    assert dates == {c.date for c in crawl_city.config.captures}  # every date, with --history
    for pid, row in rows.items():
        meta = crawl_city.metadata(pid)
        assert float(row["lat"]) == pytest.approx(meta.lat, abs=1e-7)
        assert float(row["heading"]) == pytest.approx(meta.heading, abs=1e-3)
        assert row["date"] == meta.date
        assert set(row["links"].split()) == {lk.pano_id for lk in meta.links}
        assert set(row["history"].split()) == {h.pano_id for h in meta.history}
        assert (reference / row["image"]).is_file() and (reference / row["depth"]).is_file()
        depth = np.load(reference / row["depth"])
        assert depth["labels"].shape == (256, 512) and depth["planes"].shape[1] == 4
    with open(reference / "views.csv") as f:
        views = list(csv.DictReader(f))
    assert len(views) == 4 * len(rows)
    fields = parse_file_name(Path(views[0]["file"]).name)
    assert fields["pano_id"] == views[0]["pano_id"] and fields["timestamp"].isdigit()
    assert len(fields["utm_east"]) == 10 and fields["pitch"] == "004"
    assert np.load(reference / views[0]["depth_file"]).dtype == np.float16
    manifest = json.loads((reference / "dataset.json").read_text())
    assert manifest["counts"]["panoramas"] == len(rows)
    geo = json.loads((reference / "panoramas.geojson").read_text())
    assert len(geo["features"]) == len(rows)


def test_faults_give_the_identical_dataset_and_a_slower_pace(reference, crawl_server,
                                                             crawl_city, tmp_path):
    req = urllib.request.Request(f"{crawl_server.url}/_perloc/log/clear", data=b"",
                                 method="POST")
    urllib.request.urlopen(req).read()
    set_faults(crawl_server, error_rate=0.1, drop_rate=0.02, truncate_rate=0.03,
               pushback_rps=15, pushback_seconds=1.0, seed=5)
    try:
        out = tmp_path / "faulty"
        assert main(crawl_args(crawl_server, crawl_city, out) + ["--retries", "12"]) == 0
    finally:
        set_faults(crawl_server)
    assert dataset_digest(out) == dataset_digest(reference)
    log = crawl_server.requests()
    faults = [e["fault"] for e in log]
    assert faults.count("error") > 5 and faults.count("drop") > 0
    assert "truncate" in faults and "pushback" in faults
    # the pace slowed down after the first push-back: a pause of a second, then half the
    # pace, so the two seconds after it saw fewer requests than the second before it (which
    # saw more than 15: the server pushes back above 15 a second)
    first = next(e["t"] for e in log if e["fault"] == "pushback")
    before = [e for e in log if first - 1.0 <= e["t"] < first]
    after = [e for e in log if first < e["t"] < first + 2.0]
    assert len(after) < len(before), (len(after), len(before))


def _wait_for_crawl_state(path, proc, timeout: float = 60.0) -> None:
    """Until the crawler has written its state (its tables), so that a kill interrupts a
    crawl, not Python's start-up."""
    end = time.time() + timeout
    while time.time() < end and proc.poll() is None:
        if path.is_file():
            try:
                with sqlite3.connect(path) as db:
                    if db.execute("SELECT name FROM sqlite_master WHERE name='panos'").fetchone():
                        return
            except sqlite3.Error:
                pass
        time.sleep(0.05)


def test_kill_minus_9_three_times_then_resume_gives_the_same_dataset(reference, crawl_server,
                                                                     crawl_city, tmp_path):
    out = tmp_path / "killed"
    rng = random.Random(7)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "perloc.cli"]
    set_faults(crawl_server, latency=0.4)  # slow enough that no killed run can finish
    for k in range(3):
        args = crawl_args(crawl_server, crawl_city, out) if k == 0 else \
            ["collect", "--resume", str(out)]
        proc = subprocess.Popen(cmd + args, env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        _wait_for_crawl_state(out / "crawl_state.sqlite", proc)  # a loaded machine starts late
        time.sleep(rng.uniform(1.0, 2.5))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    set_faults(crawl_server)
    with sqlite3.connect(out / "crawl_state.sqlite") as db:
        done_before = {p for (p,) in db.execute("SELECT pano_id FROM panos WHERE status='done'")}
        finished = db.execute("SELECT value FROM meta WHERE key='finished'").fetchone()[0]
    assert done_before and finished == "0"  # the killed runs made progress, and did not end
    t_resume = time.time()
    assert main(["collect", "--resume", str(out)]) == 0
    assert dataset_digest(out) == dataset_digest(reference)
    assert not list(out.rglob("*.perloc-tmp"))
    refetched = [e for e in crawl_server.requests() if e["t"] >= t_resume and e["kind"] == "tile"
                 and any(f"panoid={p}" in e["path"] for p in done_before)]
    assert not refetched  # finished panoramas were not fetched again


def test_python_api_with_limit_and_filters(crawl_server, crawl_city, tmp_path):
    lat, lng, radius = area_of(crawl_city)
    base = ClientConfig.for_base(crawl_server.url)
    summary = crawl(CrawlConfig(seeds=[f"{lat},{lng}"], area=Circle(lat, lng, radius),
                                history=True, max_panoramas=5, zoom=0, client=base,
                                date_from="2021", views=ViewConfig(enabled=False),
                                progress=False), tmp_path / "limited")
    assert summary.counts["done"] == 5
    with open(tmp_path / "limited" / "panoramas.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 5 and all(r["date"] >= "2021" for r in rows)
    assert len(list((tmp_path / "limited" / "panoramas").glob("*.jpg"))) == 5


@pytest.mark.parametrize("extra,needle", [
    (["--seed", "nowhere"], "neither a lat,lng nor a pano id"),
    (["--seed", "10.0,10.0", "--circle", "10.0,10.0,100"], "no panorama within"),
    (["--circle", "50.0,14.0,0"], "empty"),
    (["--box", "50.1,14.0,50.0,14.1"], "empty"),
])
def test_bad_crawl_inputs_are_one_line_exit_2(crawl_server, crawl_city, tmp_path, capsys,
                                              extra, needle):
    lat, lng, _ = area_of(crawl_city)
    args = ["collect", "--base", crawl_server.url, "-o", str(tmp_path / "o"), "--retries", "1"]
    if not any(a == "--seed" for a in extra):
        args += ["--seed", f"{lat},{lng}"]
    rc = main(args + extra)
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and err.count("\n") == 1


def test_unwritable_output_and_corrupt_state_lose_nothing(reference, crawl_server, crawl_city,
                                                          tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    rc = main(crawl_args(crawl_server, crawl_city, blocker / "sub"))
    err = capsys.readouterr().err
    assert rc == 2 and "not writable" in err and err.count("\n") == 1
    # a corrupt state file: refused, and the images already downloaded stay
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-r", str(reference), str(copy)], check=True)
    images_before = sorted(p.name for p in (copy / "panoramas").iterdir())
    (copy / "crawl_state.sqlite").write_bytes(b"this is not sqlite" * 100)
    for suffix in ("-wal", "-shm"):
        (copy / f"crawl_state.sqlite{suffix}").unlink(missing_ok=True)
    rc = main(["collect", "--resume", str(copy)])
    err = capsys.readouterr().err
    assert rc == 2 and "crawl state" in err and err.count("\n") == 1
    assert sorted(p.name for p in (copy / "panoramas").iterdir()) == images_before
    # starting a new crawl over an existing one is refused too
    rc = main(crawl_args(crawl_server, crawl_city, reference))
    assert rc == 2 and "--resume" in capsys.readouterr().err
    rc = main(["collect", "--resume", str(tmp_path / "nothing-here")])
    assert rc == 2 and "no crawl to resume" in capsys.readouterr().err


def test_resume_after_the_service_was_down_at_a_new_address(reference, crawl_server, crawl_city,
                                                             tmp_path):
    """A crawl whose server goes away fails its remaining panoramas; resumed against the
    same city served on another port (``moved``), with ``retry_failed``, it gives the
    reference dataset."""
    import threading

    from perloc.collect.crawler import resume
    from perloc.collect.state import CrawlState
    from perloc.sim.server import FaultConfig, StreetViewServer

    lat, lng, radius = area_of(crawl_city)
    quick = {"retries": 1, "backoff": 0.01, "timeout": 5.0}
    out = tmp_path / "ds"
    with StreetViewServer(crawl_city, faults=FaultConfig(latency=0.05)) as first:
        config = CrawlConfig(seeds=[f"{lat},{lng}"], area=Circle(lat, lng, radius),
                             history=True, zoom=ZOOM, views=VIEWS,
                             client=ClientConfig.for_base(first.url, **quick), progress=False)
        result = {}
        worker = threading.Thread(target=lambda: result.update(s=crawl(config, out)))
        worker.start()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # one panorama saved, then the server goes away
            path = out / "crawl_state.sqlite"
            if path.is_file():
                try:
                    if CrawlState(path).counts().get("done", 0) >= 1:
                        break
                except Exception:  # the crawler is still creating it
                    pass
            time.sleep(0.05)
    worker.join(120)
    summary = result["s"]
    assert summary.counts.get("failed", 0) >= 1 and summary.counts.get("done", 0) >= 1
    # without 'moved' the crawl keeps the address it was started with: nothing more saved
    again = resume(out, ClientConfig.for_base(crawl_server.url, **quick), progress=False,
                   retry_failed=True)
    assert again.counts.get("done", 0) == summary.counts.get("done", 0)
    done = resume(out, ClientConfig.for_base(crawl_server.url), progress=False, moved=True,
                  retry_failed=True)
    assert done.counts.get("failed", 0) == 0
    assert dataset_digest(out) == dataset_digest(reference)


@pytest.mark.parametrize("block", ["403", "sorry"])
def test_a_block_stops_the_crawl_with_its_queue_and_resume_completes_it(
        block, reference, crawl_server, crawl_city, tmp_path, capsys):
    out = tmp_path / "ds"
    set_faults(crawl_server, block=block, block_after=60)
    try:
        code = main(crawl_args(crawl_server, crawl_city, out) + ["--max-pause", "1.5"])
    finally:
        set_faults(crawl_server)
    err = capsys.readouterr().err.replace("\r", "\n").strip().splitlines()
    message = [line for line in err if line.startswith("perloc:")]  # the rest: progress
    assert code == 3 and len(message) == 1 and message == err[-1:]
    assert "blocked" in message[0] and f"perloc collect --resume {out}" in message[0]
    with sqlite3.connect(out / "crawl_state.sqlite") as db:
        statuses = dict(db.execute("SELECT status, count(*) FROM panos GROUP BY status"))
    assert statuses.get("queued", 0) > 0 and "failed" not in statuses  # nothing lost
    with open(out / "panoramas.csv") as f:  # what was saved is in the tables already
        assert sum(1 for _ in f) - 1 == statuses.get("done", 0)
    assert main(["collect", "--resume", str(out)]) == 0
    assert dataset_digest(out) == dataset_digest(reference)


def test_a_block_shorter_than_max_pause_is_only_a_pause(reference, crawl_server, crawl_city,
                                                        tmp_path):
    out = tmp_path / "ds"
    set_faults(crawl_server, block="consent", block_after=40, block_seconds=1.0)
    try:
        assert main(crawl_args(crawl_server, crawl_city, out)) == 0
        pushed = [r for r in crawl_server.requests() if r["fault"] == "block-consent"]
    finally:
        set_faults(crawl_server)
    assert pushed  # the block happened, and the crawl waited it out
    assert dataset_digest(out) == dataset_digest(reference)
