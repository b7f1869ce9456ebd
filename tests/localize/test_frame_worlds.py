"""A world of frames, not of streets: real night photos of a walk (Gardens Point, in
../shared) localized against its day frames, the answers in frames, strict JSON."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

import perloc.localize.verification as verification
from perloc.cli import main
from perloc.features.dense import DenseConfig
from perloc.layout import DENSE_GRIDS
from perloc.localize import LocalizeConfig, Localizer

FRAMES = range(0, 60)  # the database: day_right frames 000-059
NIGHT = (6, 18, 30, 42, 54)  # the photos: night_right frames within them


def _strict(text: str):
    """JSON as a strict parser reads it: NaN and Infinity refused."""
    def refuse(constant):
        raise ValueError(f"not JSON: {constant}")
    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    from tests.conftest import shared_dir

    source = shared_dir() / "data" / "gardens_point_walking"
    root = tmp_path_factory.mktemp("walk")
    db = root / "db"
    db.mkdir()
    for i in FRAMES:
        (db / f"Image{i:03d}.jpg").symlink_to(source / "day_right" / f"Image{i:03d}.jpg")
    assert main(["import-positions", "sequence", str(db), "-o", str(root / "pos")]) == 0
    assert main(["features", str(db), "--workers", "0"]) == 0
    assert main(["encode", str(db), "--method", "densevlad", "--workers", "0"]) == 0
    model = root / "model"
    assert main(["train", str(db), "--encoding", "densevlad4096", "--positions",
                 str(root / "pos" / "positions.csv"), "--negative-radius", "10",
                 "--negatives", "20", "--workers", "0", "-o", str(model)]) == 0
    return model, [str(source / "night_right" / f"Image{i:03d}.jpg") for i in NIGHT]


def test_night_photos_of_a_walk_are_answered_in_frames_as_strict_json(walk, capsys):
    model, photos = walk
    capsys.readouterr()
    dense = ["--shortlist", "30", "--dense-candidates", "30"]  # what the real frames chose
    assert main(["localize", str(model), *photos, "--json", *dense]) == 0
    answers = _strict(capsys.readouterr().out)
    assert len(answers) == len(photos)
    right = 0
    for photo, a in zip(photos, answers, strict=True):
        frame = int(Path(photo).stem[-3:])
        assert a["units"] == "frames" and a["lat"] is None and a["heading"] is None
        if a["x"] is not None:
            assert a["y"] == 0 and a["error_radius"] > 0
            right += abs(a["x"] - frame) <= 2  # the protocol's "within 2 frames"
            assert all(s["lat"] is None and s["x"] is not None for s in a["supports"])
        # without a confidence map, "known" says what it rests on
        assert a["verdict"] == "unknown" or "matches verified the best view" in a["reason"]
    # 3 of 5 on 2026-12-24 (the dense verification; rootSIFT alone: 1 of 5)
    assert right >= 3, answers
    assert main(["localize", str(model), photos[2]]) == 0
    line = capsys.readouterr().out
    assert "frames" in line and "nan" not in line, line


def test_the_cached_dense_grid_finds_the_same_best_views(walk, monkeypatch):
    model, photos = walk
    cached = Localizer(model, LocalizeConfig(shortlist=30, dense_candidates=30))
    fresh = cached.with_config(dense_cache_mb=0)  # each view's grid from its image, float32
    warm_answers = []
    for photo in photos:
        image = cv2.imread(photo)
        cached.localize(image, photo)  # the views' grids now in memory
        warm, cold = cached.localize(image, photo), fresh.localize(image, photo)
        warm_answers.append(warm)
        assert warm.best_view == cold.best_view
        # the same views verified (near ties may swap places in their order)
        assert {s.image for s in warm.supports} == {s.image for s in cold.supports}
        # float16 moves a match or two of hundreds (RANSAC's inliers then by up to 15%:
        # 194 against 208 of 241 matches on 2026-12-24)
        by_image = {c.image: c for c in cold.supports}
        for w in warm.supports:
            c = by_image[w.image]
            assert abs(w.matches - c.matches) <= max(2, c.matches // 50), (w, c)
            assert abs(w.inliers - c.inliers) <= 3 + 0.15 * c.inliers, (w, c)
    assert cached.verifier._dense_cache  # the cache was used
    assert cached.verifier.stored_grids(cached.config.dense) is None

    # the dataset's stored grids (dense.h5) are the cache's float16 ones: the same matches
    # and inliers, and no view's grid made again
    assert main(["features", str(cached.dataset), "--grids", "--workers", "0"]) == 0
    try:
        made, real = [], verification.dense_sift
        monkeypatch.setattr(verification, "dense_sift",
                            lambda *a, **k: made.append(1) or real(*a, **k))
        stored = Localizer(model, cached.config)
        assert stored.verifier.stored_grids(stored.config.dense) is not None
        for photo, warm in zip(photos, warm_answers, strict=True):
            b = stored.localize(cv2.imread(photo), photo)
            assert b.best_view == warm.best_view
            assert [(s.image, s.matches, s.inliers) for s in b.supports] == \
                [(s.image, s.matches, s.inliers) for s in warm.supports]
        assert len(made) == len(photos)  # each photo's own grid; no view's made again
        # grids of another setting are not read: the view's own grid is made instead
        other = stored.with_config(dense=DenseConfig(sizes=(6,), step=8))
        assert other.verifier.stored_grids(other.config.dense) is None
    finally:
        (Path(cached.dataset) / DENSE_GRIDS).unlink()  # the module's other tests make them


def test_a_sure_dense_view_ends_the_verification(walk):
    model, photos = walk
    day = str(Path(photos[0]).parents[1] / "day_left" / "Image030.jpg")  # a viewpoint shift
    full = Localizer(model, LocalizeConfig(dense_sure_inliers=0, dense_refine=0))
    stopped = full.with_config(dense_sure_inliers=60)
    fewer = 0
    for photo in (day, *photos):
        image = cv2.imread(photo)
        a, b = full.localize(image, photo), stopped.localize(image, photo)
        assert b.shortlist == a.shortlist  # the views not verified stay in the shortlist
        assert sorted(b.ranking) == sorted(a.ranking)
        if len(b.supports) < len(a.supports):
            fewer += 1
            # it stopped at a view of at least 60 inliers, and answers with the best one
            assert max(s.inliers for s in b.supports) >= 60
            assert b.supports[0].inliers >= 60
    assert fewer >= 1  # the day photo's first views are that sure (2026-12-24: 1 of 30)


def test_a_coarse_pass_matches_few_views_with_the_whole_grid(walk, monkeypatch):
    model, photos = walk
    full = Localizer(model, LocalizeConfig(dense_refine=0))
    coarse = full.with_config(dense_refine=LocalizeConfig().dense_refine)  # the default
    refine = coarse.config.dense_refine
    grids = []  # (view, points of the photo's grid) of each dense match made
    made = verification.Verifier.dense_matches
    monkeypatch.setattr(verification.Verifier, "dense_matches",
                        lambda self, cfg, name, grid, *rest: grids.append((name, len(grid[0])))
                        or made(self, cfg, name, grid, *rest))
    same = 0
    for photo in photos:
        image = cv2.imread(photo)
        grids.clear()
        a = full.localize(image, photo)
        whole = grids[0][1]
        assert [n for _, n in grids] == [whole] * full.config.dense_candidates
        grids.clear()
        b = coarse.localize(image, photo)
        # every dense candidate on a quarter of the grid, then the most matched on all of it
        refined = {name for name, n in grids if n == whole}
        assert len(refined) == refine and len(grids) == full.config.dense_candidates + refine
        assert all(abs(n - whole / 4) < whole / 8 for _, n in grids if n != whole)
        assert b.shortlist == a.shortlist
        # a refined view is verified as without the coarse pass
        by_image = {s.image: s for s in a.supports}
        for s in b.supports:
            if s.image in refined:
                assert (s.matches, s.inliers) == (by_image[s.image].matches,
                                                  by_image[s.image].inliers)
        same += b.best_view == a.best_view
    assert same >= len(photos) - 1  # 2026-12-25: 4 of 5 (night 54: 058 against 054)
    with pytest.raises(Exception, match="set one of them"):
        full.with_config(dense_refine=5, dense_sure_inliers=60)
