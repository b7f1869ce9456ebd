"""``perloc build`` on a tiny city served on loopback: killed once in each step and rerun,
it writes what an uninterrupted build writes; a rerun does nothing; a changed training
setting redoes training and what follows it, not the crawl, features or encoding."""

from __future__ import annotations

import json
import random
import shutil
import signal
import subprocess
import sys

import h5py
import numpy as np
import pytest

from perloc.cli import main
from perloc.layout import BUILD_PAGE, BUILD_RECORD, DENSE_GRIDS, FEATURES, TRAIN_TIMINGS
from perloc.sim.build import build_city
from perloc.sim.city import CityConfig
from perloc.sim.server import StreetViewServer
from tests.interrupt import ENV, digest, exists, glob, interrupt, leftovers

# what differs between two builds by design: timings, the crawl's own state (timestamps)
# and the HDF5 container's layout (its contents are compared instead)
TIMED = [BUILD_RECORD, BUILD_PAGE, TRAIN_TIMINGS, "crawl_state.sqlite", FEATURES, DENSE_GRIDS]


def _same_features(a, b) -> bool:
    """Two features.h5 files hold the same images with the same arrays."""
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        def arrays(f):
            out = {}
            f.visititems(lambda k, v: out.__setitem__(k, np.asarray(v))
                         if isinstance(v, h5py.Dataset) else None)
            return out
        x, y = arrays(fa), arrays(fb)
        return x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)


@pytest.fixture(scope="module")
def tiny_server(tmp_path_factory):
    city_dir = tmp_path_factory.mktemp("buildcity")
    city = build_city(CityConfig(seed=3, blocks=(1, 1)), city_dir, n_queries=0)
    with StreetViewServer(city, cache_dir=city_dir / "cache") as server:
        x0, y0, x1, y1 = city.extent
        lat, lng = city.to_latlng((x0 + x1) / 2, (y0 + y1) / 2)
        yield server.url, f"{lat},{lng},60"


def _args(url: str, circle: str, out, *extra: str) -> list[str]:
    # in-process steps (--workers 0): ten runs would start ten Dask clusters, and the
    # resumption of Dask's steps after a kill is tested beside each step (tests/*/test_interrupt)
    return ["build", "--circle", circle, "--base", url, "--max-panoramas", "16", "--zoom", "1",
            "--yaws", "4", "--pitches", "8", "--size", "320x240", "--encoding", "fv128",
            "--negative-radius", "25", "--sample-images", "60", "--photos", "12",
            "--check-photos", "10", "--workers", "0", "-o", str(out), *extra]


def test_build_killed_in_every_step_resumes_to_the_same_model(tiny_server, tmp_path, capsys):
    url, circle = tiny_server
    out = tmp_path / "build"
    args = _args(url, circle, out)
    assert main(args) == 0
    printed = capsys.readouterr().out
    record = json.loads((out / BUILD_RECORD).read_text())
    assert [s["step"] for s in record["steps"]] == ["collect", "features", "encode", "train",
                                                    "confidence", "check"]
    assert f"perloc serve {out / record['model']}" in printed
    check = record["check"]
    assert check["photos"] == 10 and 0 <= check["right"] <= 1 and 0 <= check["ece"] <= 1
    assert (out / BUILD_PAGE).read_text().count("<table>") == 3

    reference = tmp_path / "reference"  # the same path for both builds: paths recorded agree
    shutil.move(out, reference)
    data = out / "dataset"
    steps = [exists(data / "crawl_state.sqlite"), glob(data, "features.h5*"),
             exists(data / "encodings"), exists(data / "models" / "fv128"),
             exists(data / "models" / "fv128" / "self_tuning"), exists(out / "check")]
    seconds = [max(s["seconds"], 1.0) for s in record["steps"]]
    codes = interrupt(args, [(signal.SIGKILL if i % 2 == 0 else signal.SIGINT, ready, 0.8 * s)
                             for i, (ready, s) in enumerate(zip(steps, seconds, strict=True))],
                      random.Random(25), timeout=900)
    assert codes.count(0) < len(codes), codes
    assert main(args) == 0
    assert digest(out, TIMED) == digest(reference, TIMED)
    for name in (FEATURES, DENSE_GRIDS):
        assert _same_features(data / name, reference / "dataset" / name), name
    assert not leftovers(out)

    # a rerun does nothing; a changed training setting redoes training and after, only
    encoding = data / "encodings" / "fv128" / "manifest.json"
    before = {p: p.stat().st_mtime_ns for p in (encoding, data / FEATURES)}
    model_manifest = (data / "models" / "fv128" / "manifest.json").read_bytes()
    run = subprocess.run([sys.executable, "-m", "perloc.cli", *args], env=ENV,
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    assert (data / "models" / "fv128" / "manifest.json").read_bytes() == model_manifest
    assert main(_args(url, circle, out)[:-2] + ["--negative-radius", "30", "-o", str(out)]) == 0
    assert {p: p.stat().st_mtime_ns for p in before} == before
    manifest = json.loads((data / "models" / "fv128" / "manifest.json").read_text())
    assert manifest["parameters"]["negatives"]["radius"] == 30
    fitted = json.loads((data / "models" / "fv128" / "confidence.json").read_text())
    assert fitted["fitted_on"]["model_checksum"] != json.loads(
        (reference / "dataset" / "models" / "fv128" / "confidence.json").read_text()
    )["fitted_on"]["model_checksum"]


def test_build_refuses_bad_input_in_one_line(tmp_path, capsys):
    assert main(["build", "-o", str(tmp_path / "b")]) == 2
    assert "give the area to build" in capsys.readouterr().err
    bad = tmp_path / "settings.json"
    bad.write_text("{}")
    assert main(["build", "--circle", "50.087,14.42,50", "--settings", str(bad),
                 "-o", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("perloc: error: ") and "settings" in err and "\n" not in err
    assert not (tmp_path / "b" / "dataset").exists()  # said before any crawl
    assert main(["build", "--circle", "50.087,14.42,50", "--encoding", "bow3",
                 "-o", str(tmp_path / "c")]) == 2
    assert "no frozen settings for encoding 'bow3'" in capsys.readouterr().err
