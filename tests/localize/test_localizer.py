"""perloc localize end to end on a crawled synthetic city: answers, confidence, bad inputs."""

from __future__ import annotations

import csv
import json
import shutil

import cv2
import numpy as np
import pytest

from perloc.cli import main
from perloc.collect.cutouts import CutoutPlan, View
from perloc.geo.naming import to_utm
from perloc.localize import ConfidenceMap, LocalizeConfig, LocalizeError, Localizer
from perloc.localize.batch import (
    fit_confidence,
    localize_photos,
    position_errors,
    settings_unlike_map,
)
from perloc.localize.confidence import CONFIDENCE_FILE
from perloc.sim.build import write_queries
from perloc.sim.city import City, CityConfig
from tests.conftest import fv128_copy, textured_photos
from tests.pinned import check_pinned

# the rootSIFT verification the pinned results were measured with (the default verifies
# densely since real night frames chose it: tests/localize/test_dense_localize.py)
SPARSE = LocalizeConfig(shortlist=50, dense_candidates=0)


@pytest.fixture(scope="module")
def model(fv128_source):
    return fv128_copy(fv128_source, "localize")


@pytest.fixture(scope="module")
def queries(city_dataset):
    path = city_dataset.parent / "city" / "queries.csv"
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r["path"] = str(path.parent / r["file"])
    return path, rows


def _heading_error(a: float, b: float) -> float:
    return abs((a - b + 180) % 360 - 180)


def test_answers_have_a_pose_close_to_the_truth(model, queries):
    _, rows = queries
    loc = Localizer(model)
    answers = [loc.localize(cv2.imread(r["path"]), r["file"]) for r in rows]
    errors = position_errors(answers, rows)
    posed = [i for i, a in enumerate(answers) if a.position_source == "pose"]
    assert len(posed) >= 4
    # this city's views are small (320x240 of 1024-px panoramas): the demo's accuracy is
    # measured in benchmarks/bench_localize.py
    good = [i for i in posed if errors[i] < 2.0]
    assert len(good) >= 1
    assert max(_heading_error(answers[i].heading, float(rows[i]["yaw"])) for i in good) < 3.0
    a = answers[good[0]]
    assert a.supports and a.supports[0].inliers >= loc.config.pose.min_inliers
    assert set(a.timings) >= {"features", "shortlist", "verification", "pose"}
    # without a confidence map the answer says so and carries no probability
    assert a.probability is None and "fit-confidence" in a.reason
    # each answer its own radius: a 2-D Gaussian's 90% circle of its pose's covariance
    radii = [answers[i].error_radius for i in posed]
    assert len(set(radii)) > 1
    for i in posed:
        sigma = answers[i].evidence.position_sigma
        assert answers[i].error_radius == pytest.approx(2.146 * sigma)
    assert all(answers[i].error_radius < 5.0 for i in good)


def test_a_new_view_of_a_database_panorama_gives_its_pose(model, city_dataset):
    """A photo cut from a crawled panorama at a yaw, pitch and field of view of no database
    view: the pose recovers the panorama's position, the cut's heading and focal length."""
    with open(city_dataset / "panoramas.csv", newline="") as f:
        panoramas = list(csv.DictReader(f))
    loc = Localizer(model)
    good = 0
    for p in panoramas[5:50:15]:
        pano = cv2.imread(str(city_dataset / p["image"]))
        heading = float(p["heading"])
        view = View((heading + 40.0) % 360, 3.0, 65.0, 400, 300)
        photo = CutoutPlan(pano.shape[1], pano.shape[0]).cut_image(pano, heading, view)
        a = loc.localize(photo)
        if a.position_source != "pose":
            continue
        error = np.hypot(a.east - float(p["utm_east"]), a.north - float(p["utm_north"]))
        if error < 0.5:
            assert _heading_error(a.heading, view.yaw) < 1.0
            assert abs(a.pitch - view.pitch) < 1.0
            assert abs(a.focal / view.focal - 1) < 0.03
            good += 1
    assert good >= 2


def test_confidence_map_is_fitted_stored_and_used(model, queries, tmp_path, capsys):
    path, rows = queries
    loc = Localizer(model, SPARSE)  # the map the pinned test reads (its verification)
    m = fit_confidence(loc, path, n_workers=0)
    assert (model / CONFIDENCE_FILE).is_file()
    assert m.fitted_on["count"] == len(rows) and m.fitted_on["model_checksum"]
    p = m.predict_proba(np.zeros((1, len(m.coef_))))
    assert 0 < p[0] < 1
    assert m.threshold(0.5) <= m.threshold(0.99)
    again = ConfidenceMap.load(model / CONFIDENCE_FILE)
    assert np.allclose(again.coef_, m.coef_)
    assert settings_unlike_map(Localizer(model, SPARSE)) == []
    loc = Localizer(model)
    assert loc.confidence is not None
    # the defaults verify densely: not what this map was fitted with, and it says so
    assert settings_unlike_map(loc) == ["shortlist", "dense_candidates"]
    assert settings_unlike_map(loc.with_config(precision=0.5, dense_cache_mb=1)) == \
        ["shortlist", "dense_candidates"]
    capsys.readouterr()
    assert main(["localize", str(model), rows[0]["path"]]) == 0
    assert "fitted with other settings (shortlist, dense_candidates)" in capsys.readouterr().err
    assert main(["localize", str(model), rows[0]["path"], "--shortlist", "50",
                 "--dense-candidates", "0"]) == 0
    assert "other settings" not in capsys.readouterr().err
    first = textured_photos([r["path"] for r in rows])[0]
    answer = loc.localize(cv2.imread(first), first)
    assert answer.probability is not None and 0 <= answer.probability <= 1
    # a photo of a place that is not in the database: another city
    other = City(CityConfig(seed=99, blocks=(1, 1)))
    unknown_csv = write_queries(other, tmp_path, 3, folder="unknown", query_pano_width=2048,
                                progress=False)
    with open(unknown_csv) as f:
        photos = [str(tmp_path / r["file"]) for r in csv.DictReader(f)]
    strict = loc.with_config(precision=0.99)
    answers = localize_photos(strict, photos, n_workers=0)
    # the threshold decides: below it "unknown" with the reason; 24 tuning answers put the
    # 99% threshold where one photo of another city can pass it (on one numeric platform
    # of two: tests/pinned.py), so most, not all, of them are refused
    threshold = m.threshold(0.99)
    for a in answers:
        if a.probability is not None and a.probability < threshold:
            assert a.verdict == "unknown" and "below" in a.reason, a
        assert a.verdict == "unknown" or a.probability >= threshold, a
    assert sum(a.verdict == "unknown" for a in answers) >= 2, answers


def test_json_output_and_one_line_errors(model, queries, city_dataset, tmp_path, capsys):
    _, rows = queries
    assert main(["localize", str(model), rows[0]["path"], rows[1]["path"], "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out) == 2
    for a in out:
        assert {"photo", "verdict", "reason", "lat", "lng", "heading", "error_radius",
                "probability", "position_source", "best_view", "supports", "evidence",
                "timings"} <= set(a)
        assert a["verdict"] in ("known", "unknown")
    assert main(["localize", str(model), rows[0]["path"]]) == 0
    line = capsys.readouterr().out.strip()
    assert len(line.splitlines()) == 1 and rows[0]["path"] in line

    def fails(argv, text):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and text in err, err

    garbage = tmp_path / "garbage.jpg"
    garbage.write_bytes(b"not a jpeg")
    fails(["localize", str(model), str(garbage)], "not a readable image")
    fails(["localize", str(model), str(tmp_path / "none.jpg")], "no such file")
    fails(["localize", str(model), rows[0]["path"], "--shortlist", "0"], "--shortlist 0")
    fails(["localize", str(model), rows[0]["path"], "--precision", "2"], "--precision 2")
    fails(["localize", str(model), rows[0]["path"], "--dense-refine", "-1"], "--dense-refine -1")
    # a blank photo has no features: unknown, with the reason
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640, 3), 128, np.uint8))
    assert main(["localize", str(model), str(blank)]) == 0
    assert "too few features" in capsys.readouterr().out
    # a dataset without its local features
    bare = tmp_path / "bare"
    shutil.copytree(city_dataset, bare, ignore=shutil.ignore_patterns("features.h5", "views"))
    fails(["localize", str(model), rows[0]["path"], "--dataset", str(bare)], "no local features")


def test_a_dataset_without_depth_falls_back_to_the_view_position(model, queries, city_dataset,
                                                                 tmp_path):
    _, rows = queries
    flat = tmp_path / "flat"
    shutil.copytree(city_dataset, flat, ignore=shutil.ignore_patterns("*_depth.npz"))
    loc = Localizer(model, dataset=flat)
    assert not loc.has_depth
    answers = [loc.localize(cv2.imread(r["path"]), r["file"]) for r in rows[:8]]
    found = [a for a in answers if a.position_source != "none"]
    assert found and all(a.position_source == "view" for a in found)
    assert all("no depth" in a.reason for a in found)
    truth = [to_utm(float(r["lat"]), float(r["lng"])) for r in rows[:8]]
    close = [np.hypot(a.east - t.easting, a.north - t.northing) < 20
             for a, t in zip(answers, truth, strict=True) if a.east is not None]
    assert any(close)


def test_settings_are_checked(model, tmp_path):
    for bad, name in ((dict(shortlist=0), "shortlist"), (dict(precision=1.5), "precision"),
                      (dict(dense_candidates=-1), "dense_candidates"),
                      (dict(dense_sure_inliers=-1), "dense_sure_inliers"),
                      (dict(dense_refine=-1), "dense_refine"),
                      (dict(dense_refine=5, dense_sure_inliers=60), "set one of them"),
                      (dict(dense_refine=0, dense_coarse_views=True), "needs the coarse pass"),
                      (dict(place_radius=0.0), "place_radius"),
                      (dict(correct_radius=-2.0), "correct_radius")):
        with pytest.raises(Exception, match=name):
            LocalizeConfig(**bad).validate()
    # a model whose dataset holds no local features cannot verify: LocalizeError says so
    with pytest.raises(LocalizeError, match="no local features"):
        Localizer(model, dataset=tmp_path)


def test_evaluate_localize_adds_a_verified_row_and_the_localization_report(model, queries,
                                                                          tmp_path, capsys):
    path, rows = queries
    if not (model / CONFIDENCE_FILE).is_file():
        fit_confidence(Localizer(model, SPARSE), path, n_workers=0)
    out = tmp_path / "eval"
    # the rootSIFT verification of the pins (dense grid verification is the default since
    # it was chosen on real frames; its own tests are in test_dense_localize.py)
    assert main(["evaluate", str(model), str(path), "--localize", "--no-lda", "--no-confusers",
                 "--dense-candidates", "0", "--shortlist", "50", "-o", str(out)]) == 0
    table = (out / "results.md").read_text()
    assert "+ verification |" in table
    summary = json.loads((out / "localization" / "summary.json").read_text())
    assert summary["count"] == len(rows)
    assert 0 <= summary["recall_after"]["1"] <= 1
    check_pinned("localize: the session city, fv128 w-norm, its own queries' map", {
        **{f"before r@{k}": v for k, v in summary["recall_before"].items()},
        **{f"after r@{k}": v for k, v in summary["recall_after"].items()},
        "ece": summary.get("ece", -1.0), "answered": summary["answered"]["share"],
        "right with a pose": summary["pose"]["share_of_queries"]}, one=1 / len(rows))
    assert {r["confidence"] for r in summary["abstain"]} >= {"perloc probability",
                                                             "inliers alone"}
    for figure in ("error_cdf", "precision_recall", "reliability"):
        assert cv2.imread(str(out / "localization" / f"{figure}.png")) is not None
    with open(out / "localization" / "answers.csv") as f:
        assert len(list(csv.DictReader(f))) == len(rows)
    assert "Localization with FV128" in (out / "report.html").read_text()
    assert main(["evaluate", str(model), str(path), "--unknown", str(path)]) == 2
    assert "--localize" in capsys.readouterr().err
