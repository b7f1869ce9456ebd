"""A confidence map with no labelled photos: tuning photos cut from the dataset's own
panoramas, each localized without its panorama's views."""

from __future__ import annotations

import csv
import json
from dataclasses import asdict, replace

import cv2
import numpy as np
import pytest

from perloc.cli import main
from perloc.geo.naming import to_utm
from perloc.geo.prior import Prior
from perloc.geo.views import read_views
from perloc.localize import ConfidenceMap, LocalizeError, Localizer
from perloc.localize.batch import (
    fit_self_confidence,
    localize_photos,
    panorama_exclusions,
    read_query_table,
)
from perloc.localize.confidence import CONFIDENCE_FILE, EVIDENCE
from perloc.localize.self_tuning import (
    GPS_ERROR,
    GpsError,
    SelfTuningConfig,
    make_tuning_photos,
)
from tests.conftest import fv128_copy

FEW = SelfTuningConfig(photos=24, seed=3)


@pytest.fixture(scope="module")
def model(fv128_source):
    return fv128_copy(fv128_source, "self_tuning")


def test_tuning_photos_are_deterministic_and_kept(city_dataset, tmp_path):
    a = make_tuning_photos(city_dataset, tmp_path / "a", FEW)
    # cut on two Dask workers: the same table and the same bytes
    b = make_tuning_photos(city_dataset, tmp_path / "b", FEW, n_workers=2)
    assert a.read_text() == b.read_text()
    rows = list(csv.DictReader(open(a)))
    assert len(rows) == FEW.photos
    for r in rows:
        pa = (tmp_path / "a" / r["file"]).read_bytes()
        assert pa == (tmp_path / "b" / r["file"]).read_bytes()
        image = cv2.imread(str(tmp_path / "a" / r["file"]))
        assert image.shape[:2] == (int(r["height"]), int(r["width"]))
    conditions = {r["condition"] for r in rows}
    assert "day" in conditions and conditions & {"night", "dusk"}
    assert len({r["pano_id"] for r in rows}) > FEW.photos // 2  # spread over the city
    # each photo is taken metres off its panorama (free space on its depth model), at the
    # position its row gives
    from perloc.geo.naming import to_utm

    panos = {p["pano_id"]: p for p in csv.DictReader(open(city_dataset / "panoramas.csv"))}
    moved = 0
    for r in rows:
        p = panos[r["pano_id"]]
        off = np.hypot(float(r["offset_east"]), float(r["offset_north"]))
        assert off <= FEW.offset[1] + 1e-6
        here = to_utm(float(r["lat"]), float(r["lng"]))
        assert abs(here.easting - float(p["utm_east"]) - float(r["offset_east"])) < 0.05
        assert abs(here.northing - float(p["utm_north"]) - float(r["offset_north"])) < 0.05
        moved += off >= 1.0
    assert moved > FEW.photos // 2
    # a rerun keeps the photos on disk (their times do not change)
    first = tmp_path / "a" / rows[0]["file"]
    pa = first.read_bytes()
    stamp = first.stat().st_mtime_ns
    (tmp_path / "a" / "tuning.csv").unlink()
    make_tuning_photos(city_dataset, tmp_path / "a", FEW)
    assert first.stat().st_mtime_ns == stamp
    # another recipe starts afresh: not one photo of the old one stays
    make_tuning_photos(city_dataset, tmp_path / "a", replace(FEW, seed=4))
    assert first.read_bytes() != pa or rows[0]["pano_id"] != \
        next(csv.DictReader(open(tmp_path / "a" / "tuning.csv")))["pano_id"]


def test_the_left_out_panorama_is_never_in_the_shortlist(model, city_dataset, tmp_path):
    table = make_tuning_photos(city_dataset, tmp_path / "t", replace(FEW, photos=12))
    loc = Localizer(model)
    rows = read_query_table(table)
    exclusions = panorama_exclusions(loc, rows)
    views = {v["file"]: v["pano_id"] for v in read_views(city_dataset)}
    names = loc.model.database.names
    own = [float(r["left_out"]) == 0 for r in rows]
    assert any(own) and not all(own)  # some photos are of places left out of the database
    for r, ex, alone in zip(rows, exclusions, own, strict=True):
        pano_views = {i for i, n in enumerate(names) if views[n] == r["pano_id"]}
        if alone:  # only its own panorama's views
            assert ex and set(ex) == pano_views
            continue
        at = to_utm(float(r["lat"]), float(r["lng"]))
        d = np.hypot(loc.positions[:, 0] - at.easting, loc.positions[:, 1] - at.northing)
        assert set(ex) == pano_views | set(np.flatnonzero(d <= float(r["left_out"])).tolist())
        assert len(ex) > len(pano_views)  # the other capture dates of the place too
    answers = localize_photos(loc, [r["path"] for r in rows], n_workers=0,
                              exclusions=exclusions)
    for a, ex in zip(answers, exclusions, strict=True):
        assert a.shortlist and not set(a.shortlist) & set(ex)
        assert not {s.image for s in a.supports} & {names[i] for i in ex}
    # without the exclusion the photo finds its own panorama's views
    plain = localize_photos(loc, [r["path"] for r in rows], n_workers=0)
    assert sum(bool(set(a.shortlist) & set(ex))
               for a, ex in zip(plain, exclusions, strict=True)) >= len(rows) // 2


def test_self_fitted_map_is_stored_loaded_and_refused_after_retraining(model, tmp_path, capsys):
    loc = Localizer(model)
    m = fit_self_confidence(loc, FEW)
    saved = json.loads((model / CONFIDENCE_FILE).read_text())
    recipe = saved["fitted_on"]["self_tuning"]
    assert recipe["seed"] == FEW.seed and recipe["photos"] == FEW.photos
    # and a share of them once more with a GPS prior drawn around them: the map knows priors
    rows = read_query_table(model / "self_tuning" / "tuning.csv")
    assert saved["fitted_on"]["priors"] == {**asdict(GPS_ERROR), "sigma": [5.0, 25.0]}
    drawn = GPS_ERROR.draw(rows)
    assert 0 < len(drawn) < FEW.photos
    assert saved["fitted_on"]["count"] == FEW.photos + len(drawn)
    # an answer's radius: its own sigma times a scale fitted on the right tuning answers
    assert set(m.radius_scale) <= {"pose", "view"} and all(v > 0 for v in
                                                          m.radius_scale.values())
    assert np.allclose(ConfidenceMap.load(model / CONFIDENCE_FILE).coef_, m.coef_)
    assert Localizer(model).confidence is not None
    # the command line: no CSV -> the dataset's own photos; fitted on the same inputs
    # already, the stored map is kept as it is
    conf = model / CONFIDENCE_FILE
    stamp = conf.stat().st_mtime_ns
    argv = ["fit-confidence", str(model), "--photos", str(FEW.photos), "--seed", str(FEW.seed)]
    assert main(argv) == 0
    assert "cut from the dataset's own panoramas" in capsys.readouterr().out
    assert conf.stat().st_mtime_ns == stamp
    # a damaged map is fitted again, to the same numbers
    conf.write_text("{not json")
    assert main(argv) == 0
    assert np.allclose(ConfidenceMap.load(conf).coef_, m.coef_)
    assert main(["fit-confidence", str(model), "--photos", "3"]) == 2
    assert "photos" in capsys.readouterr().err
    # retrained: the map belongs to another model and is refused, as a CSV-fitted one is
    manifest = model / "manifest.json"
    original = manifest.read_text()
    manifest.write_text(original.replace("{", "{ ", 1))
    try:
        with pytest.raises(LocalizeError, match="fitted for another model"):
            Localizer(model)
    finally:  # the module's other tests use the model as trained
        manifest.write_text(original)


def test_a_position_prior_restricts_the_shortlist_and_the_answer(model, city_dataset,
                                                                  tmp_path, capsys,
                                                                  monkeypatch):
    from perloc.geo.naming import from_utm, to_utm
    from perloc.localize import verification

    table = make_tuning_photos(city_dataset, tmp_path / "t", replace(FEW, photos=10, night=0,
                                                                     dusk=0, occluded=0))
    rows = read_query_table(table)
    loc = Localizer(model)
    near = [Prior(float(r["lat"]), float(r["lng"]), 30.0) for r in rows]
    made = []  # the dense matches made, one entry each
    match = verification.Verifier.dense_matches
    monkeypatch.setattr(verification.Verifier, "dense_matches",
                        lambda self, *args: made.append(1) or match(self, *args))
    remade = fresh_made = 0
    for k, (r, prior) in enumerate(zip(rows, near, strict=True)):
        image = cv2.imread(r["path"])
        if k < 3:  # localized without the prior first: its features and matches are kept
            loc.localize(image, r["file"])
        before = len(made)
        a = loc.localize(image, r["file"], near=prior)
        remade += (len(made) - before) if k < 3 else 0
        inside = set(range(len(loc.positions))) - set(prior.outside(loc.positions))
        assert a.shortlist and set(a.shortlist) <= inside
        assert a.evidence.prior_radius == 30.0
        if k < 3:  # ... and the answer is that of a localizer that never saw the photo
            before = len(made)
            fresh = loc.with_config().localize(image, r["file"], near=prior)
            fresh_made += len(made) - before
            assert json.dumps(fresh.to_json() | {"timings": 0}) == json.dumps(
                a.to_json() | {"timings": 0})
    assert remade < fresh_made  # the prior's views verified before: not matched again
    # a prior 500 m away from the photo: nothing near it matches, so nothing is answered
    r = rows[0]
    utm = to_utm(float(r["lat"]), float(r["lng"]))
    lat, lng = from_utm(utm.easting + 500.0, utm.northing, utm.zone, float(r["lat"]) < 0)
    far = loc.localize(cv2.imread(r["path"]), r["file"], near=Prior(lat, lng, 30.0))
    assert far.verdict == "unknown"
    # the command line: --near, and a bad one is one line naming the flag
    assert main(["localize", str(model), r["path"], "--json", "--near",
                 f"{r['lat']},{r['lng']},30"]) == 0
    said = json.loads(capsys.readouterr().out)[0]
    assert "position prior of 30 m" in said["reason"] or "outside its radius" in said["reason"]
    assert main(["localize", str(model), r["path"], "--near", "1,2"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--near" in err, err
    # --near exif: the photo's own GPS fix (here written 4 m accuracy: a 20 m prior); a
    # photo without one keeps no prior
    from tests.localize.test_exif import with_gps

    tagged = with_gps(r["path"], tmp_path / "tagged.jpg", float(r["lat"]), float(r["lng"]), 4.0)
    assert main(["localize", str(model), str(tagged), r["path"], "--json", "--near",
                 "exif"]) == 0
    said = json.loads(capsys.readouterr().out)
    assert said[0]["evidence"]["prior_radius"] == 20.0
    assert said[1]["evidence"]["prior_radius"] is None


def test_drawn_priors_hold_their_photos_and_the_evidence_names_the_prior(model, city_dataset,
                                                                         tmp_path):
    from perloc.geo.naming import to_utm

    table = make_tuning_photos(city_dataset, tmp_path / "t", replace(FEW, photos=12))
    rows = read_query_table(table)
    errors = GpsError(share=1.0, sigma=(5.0, 5.0), seed=1)
    drawn = errors.draw(rows)
    assert [i for i, _ in drawn] == list(range(len(rows)))
    assert drawn == errors.draw(rows)  # seeded: the same priors for the same rows
    for i, prior in drawn:
        truth, fix = to_utm(float(rows[i]["lat"]), float(rows[i]["lng"])), to_utm(prior.lat,
                                                                                  prior.lng)
        off = np.hypot(truth.easting - fix.easting, truth.northing - fix.northing)
        assert prior.radius == 20.0 and off < prior.radius  # 3 sigma: the EXIF rule
    assert GpsError(share=0.0).draw(rows) == []
    loc = Localizer(model, confidence=False)
    answers = localize_photos(loc, [r["path"] for r in rows[:4]], n_workers=0,
                              near=[p for _, p in drawn[:4]])
    plain = localize_photos(loc, [r["path"] for r in rows[:4]], n_workers=0)
    for a, b in zip(answers, plain, strict=True):
        if a.evidence:  # the share of the database the prior left out
            assert 0 < a.evidence.prior_excluded < 1
        assert b.evidence is None or b.evidence.prior_excluded == 0.0


def test_a_map_from_before_priors_reads_with_the_prior_weighing_nothing(model, tmp_path):
    m = fit_self_confidence(Localizer(model), FEW)
    old = m.to_json()
    assert old["evidence"] == list(EVIDENCE) and EVIDENCE[-1] == "prior_excluded"
    old = {**old, "evidence": old["evidence"][:-1], "mean": old["mean"][:-1],
           "scale": old["scale"][:-1], "coef": old["coef"][:-1]}
    before = ConfidenceMap.from_json(old)
    X = np.random.default_rng(0).normal(size=(20, len(EVIDENCE)))  # noqa: N806
    other = X.copy()
    other[:, -1] += 1.0  # another prior: the old map's probabilities do not move
    assert np.allclose(before.predict_proba(X), before.predict_proba(other))
    assert before.coef_[-1] == 0.0 and np.allclose(before.coef_[:-1], m.coef_[:-1])
    with pytest.raises(Exception, match="not a confidence map"):
        ConfidenceMap.from_json({**old, "evidence": old["evidence"][:-2]})
