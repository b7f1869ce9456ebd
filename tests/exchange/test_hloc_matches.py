"""``perloc localize --matches``: hloc's matches.h5 in the verification. The "external
matcher" is perloc's own, written as hloc writes matches: the answers are perloc's own."""

from __future__ import annotations

import csv
import json
from dataclasses import asdict
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from perloc.cli import main
from perloc.exchange.hloc import HlocMatches, MatchesError
from perloc.features.matching import match_descriptors
from perloc.features.sift import extract
from perloc.localize import LocalizeConfig, Localizer
from perloc.localize.batch import localize_photos
from tests.conftest import fv128_copy, textured_photos


@pytest.fixture(scope="module")
def model(fv128_source):
    return fv128_copy(fv128_source, "hloc_matches")


@pytest.fixture(scope="module")
def photos(city_dataset) -> list[str]:
    table = city_dataset.parent / "city" / "queries.csv"
    rows = list(csv.DictReader(open(table)))
    paths = [str(table.parent / r["file"]) for r in rows]
    return [str(p) for p in textured_photos(paths)[:3]]


def _comparable(answer) -> dict:
    d = asdict(answer)
    d.pop("timings")
    return d


def write_hloc_files(loc: Localizer, photos: list[str], answers, out: Path) -> tuple[Path, Path]:
    """features.h5 and matches.h5 as hloc writes them, from perloc's own rootSIFT and
    matcher, for each photo's shortlist; every other pair stored the other way round
    (the view first), as hloc does when the pairs file lists it so."""
    cfg = loc.config
    names = loc.model.database.names
    features, matches = out / "features.h5", out / "matches.h5"
    with h5py.File(features, "w") as f, h5py.File(matches, "w") as m:
        for photo, answer in zip(photos, answers, strict=True):
            image = cv2.imread(photo)
            kps, desc = extract(image, loc.sift)
            kps, desc = kps[:cfg.query_features], desc[:cfg.query_features]
            q = Path(photo).name
            g = f.create_group(q)
            g["keypoints"], g["descriptors"] = kps[:, :2], desc.T
            for k, index in enumerate(answer.shortlist):
                view = names[index]
                vk, vd = loc.features.get(view)
                vk, vd = vk[:cfg.database_features], vd[:cfg.database_features]
                if view not in f:
                    v = f.create_group(view)
                    v["keypoints"], v["descriptors"] = vk[:, :2], vd.T
                pairs = match_descriptors(desc, vd, cfg.match)
                if k % 2 == 0:
                    first, second, matches0 = q, view, np.full(len(kps), -1, np.int32)
                    matches0[pairs[:, 0]] = pairs[:, 1]
                else:
                    first, second, matches0 = view, q, np.full(len(vk), -1, np.int32)
                    matches0[pairs[:, 1]] = pairs[:, 0]
                pair = m.require_group(first.replace("/", "-")).create_group(
                    second.replace("/", "-"))
                pair["matches0"] = matches0
                pair["matching_scores0"] = (matches0 >= 0).astype(np.float16)
    return features, matches


def test_hloc_matches_give_perlocs_own_answers(model, photos, tmp_path, capsys):
    # perloc's own rootSIFT matches (given matches replace perloc's matching, dense included)
    loc = Localizer(model, LocalizeConfig(dense_candidates=0))
    plain = localize_photos(loc, photos, n_workers=0)
    assert any(a.supports for a in plain)  # verified views: the matches are used
    features, matches = write_hloc_files(loc, photos, plain, tmp_path)
    source = HlocMatches(features=features, matches=matches)
    assert source.name_of(photos[0]) == Path(photos[0]).name
    assert source.pairs_of(photos[0]) == len(plain[0].shortlist)
    imported = localize_photos(loc.with_correspondences(source), photos, n_workers=0)
    assert [_comparable(a) for a in imported] == [_comparable(a) for a in plain]
    # a view hloc did not match has no correspondences: not verified
    first = loc.model.database.names[plain[0].shortlist[0]]
    qxy, dxy = source.between(photos[0], first)
    assert len(qxy) == len(dxy) > 0
    assert len(source.between(photos[0], "views/not-a-view.jpg")[0]) == 0

    # the command, its Dask worker included (the matches travel to it): the last photo's
    # pairs emptied, so that its answer shows the worker verified with these matches
    last = Path(photos[-1]).name
    with h5py.File(matches, "r+") as m:
        for first, group in m.items():
            for second, pair in group.items():
                if last in (first, second):
                    pair["matches0"][...] = -1
    assert plain[-1].supports
    assert main(["localize", str(model), *photos, "--matches", str(matches),
                 "--match-features", str(features), "--json", "--workers", "1"]) == 0
    cli = json.loads(capsys.readouterr().out)
    assert [(a["verdict"], a["lat"], a["lng"], a["probability"]) for a in cli[:-1]] == \
        [(a.verdict, a.lat, a.lng, a.probability) for a in plain[:-1]]
    assert cli[-1]["verdict"] == "unknown" and not cli[-1]["supports"]


def test_bad_hloc_files_are_one_line(model, photos, tmp_path, capsys):
    loc = Localizer(model)
    plain = localize_photos(loc, photos[:1], n_workers=0)
    features, matches = write_hloc_files(loc, photos[:1], plain, tmp_path)

    def refused(*extra: str) -> str:
        assert main(["localize", str(model), photos[0], *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1, err
        return err

    assert "go together" in refused("--matches", str(matches))
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    assert "not an HDF5 file" in refused("--matches", str(junk), "--match-features",
                                         str(features))
    assert "no such file" in refused("--matches", str(tmp_path / "none.h5"),
                                     "--match-features", str(features))
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.create_group("elsewhere.jpg")["keypoints"] = np.zeros((3, 2), np.float32)
    assert "no keypoints of photo" in refused("--matches", str(matches),
                                              "--match-features", str(other))
    # matches0 that count other features than the file given: the answer says so
    view = loc.model.database.names[plain[0].shortlist[0]]  # stored photo first
    key = f"{Path(photos[0]).name}/{view.replace('/', '-')}"
    with h5py.File(matches, "r+") as m:
        del m[key]["matches0"]
        m[key]["matches0"] = np.zeros(5, np.int32)
    with pytest.raises(MatchesError, match="matches0 for the"):
        HlocMatches(matches, features).between(photos[0], view)
    answer = localize_photos(loc.with_correspondences(HlocMatches(matches, features)),
                             photos[:1], n_workers=0)[0]
    assert answer.verdict == "unknown" and "matches0 for the" in answer.reason


def test_a_map_fitted_on_hloc_matches_says_so(model, city_dataset, tmp_path, capsys):
    table = city_dataset.parent / "city" / "queries.csv"
    with open(table, newline="") as f:
        rows = list(csv.DictReader(f))
    loc = Localizer(model, LocalizeConfig(dense_candidates=0), confidence=False)
    answers = localize_photos(loc, [str(table.parent / r["file"]) for r in rows], n_workers=0)
    # tuning photos that get a shortlist (the pairs perloc export would list for them)
    kept = [(r, a) for r, a in zip(rows, answers, strict=True) if a.shortlist][:12]
    tuning = tmp_path / "tuning.csv"
    with open(tuning, "w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        for r, _ in kept:
            w.writerow({**r, "file": str(table.parent / r["file"])})
    photos = [str(table.parent / r["file"]) for r, _ in kept]
    features, matches = write_hloc_files(loc, photos, [a for _, a in kept], tmp_path)
    # the settings the map records are the same: only the matches differ
    hloc = ["--matches", str(matches), "--match-features", str(features),
            "--dense-candidates", "0"]
    stored = model / "confidence.json"

    # perloc's own rootSIFT matches, as written to the hloc files above
    assert main(["fit-confidence", str(model), str(tuning), "--dense-candidates", "0"]) == 0
    own = json.loads(stored.read_text())
    assert "matches" not in own["fitted_on"]
    capsys.readouterr()
    # localizing with other matches than the map's: a note says so
    assert main(["localize", str(model), photos[0], *hloc]) == 0
    assert "fitted on other matches" in capsys.readouterr().err
    assert main(["fit-confidence", str(model), str(tuning), *hloc]) == 0
    fitted = json.loads(stored.read_text())
    assert fitted["fitted_on"].pop("matches") == HlocMatches(matches, features).to_json()
    assert fitted == own  # the same answers, so the same map
    stamp = stored.stat().st_mtime_ns
    assert main(["fit-confidence", str(model), str(tuning), *hloc]) == 0
    assert stored.stat().st_mtime_ns == stamp  # fitted on these inputs already: kept
    capsys.readouterr()
    assert main(["localize", str(model), photos[0], *hloc]) == 0  # the map's own matches
    assert "note" not in capsys.readouterr().err
    # the photos cut from the dataset are in no hloc file
    assert main(["fit-confidence", str(model), *hloc]) == 2
    assert "needs the tuning photos as a CSV" in capsys.readouterr().err
