"""perloc benchmark: settings frozen on a tuning city, refused on a test city; the tiny run."""

from __future__ import annotations

import csv
import json

import pytest

from perloc.cli import main
from perloc.evaluate.tune import FrozenSettings, SettingsError
from perloc.pipeline.benchmark import BenchmarkConfig, BenchmarkError


def test_settings_chosen_on_a_test_city_are_refused(tmp_path):
    with pytest.raises(BenchmarkError, match="also a test seed"):
        BenchmarkConfig(tuning_seed=2, test_seeds=(1, 2)).validate()
    frozen = FrozenSettings(3, {"fv128": {}})
    path = frozen.save(tmp_path / "settings.json")
    again = FrozenSettings.load(path)
    assert again.tuning_seed == 3
    with pytest.raises(SettingsError, match="which is a test city"):
        again.check((1, 3))
    again.check((1, 2))


def test_settings_of_an_earlier_run_are_used_or_refused_with_one_line(tmp_path, capsys):
    from pathlib import Path

    shipped = Path(__file__).parents[2] / "perloc" / "pipeline" / "tuning100.json"
    frozen = FrozenSettings.load(shipped)  # the file the benchmark's test cities ran with
    assert frozen.tuning_seed == 100 and frozen.localize_encoding in frozen.per_encoding
    # written by the run that chose them, not by hand: its command, commit and checksum
    raw = json.loads(shipped.read_text())
    assert "perloc benchmark" in raw["written_by"]["command"]
    assert len(raw["written_by"]["commit"]) == 40 and len(raw["checksum"]) == 64
    # the real tuning worlds chose the localize encoding; the record says whether the
    # synthetic tuning city agreed
    assert frozen.localize_choice["chosen"] == frozen.localize_encoding
    assert "real tuning worlds" in frozen.localize_choice["by"]
    assert set(frozen.per_encoding) == set(BenchmarkConfig().encodings)
    # chosen on another city than this run's tuning city: refused before anything is built
    out = tmp_path / "bench"
    assert main(["benchmark", "--tuning-seed", "7", "--settings", str(shipped),
                 "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "chosen on city 100" in err, err
    assert not (out / "settings.json").exists()
    (tmp_path / "junk.json").write_text("[]")
    assert main(["benchmark", "--settings", str(tmp_path / "junk.json"), "-o", str(out)]) == 2
    assert "not a perloc settings file" in capsys.readouterr().err


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "bench"
    assert main(["benchmark", "--tiny", "-o", str(out)]) == 0
    return out


def test_tiny_benchmark_runs_the_whole_path(tiny_run, capsys):
    out = tiny_run
    frozen = FrozenSettings.load(out / "settings.json")
    assert frozen.tuning_seed == 100
    assert set(frozen.per_encoding) == {"bow1k", "fv128", "densevlad64", "fv128+densevlad64"}
    # localization's shortlist uses the encoding that did best on the tuning city
    best = max(frozen.chosen_on[n]["recall@1"] for n in frozen.per_encoding)
    assert frozen.chosen_on[frozen.localize_encoding]["recall@1"] == best
    refined = frozen.chosen_on["fv128"]["refined"]
    assert {"negative_radius", "extra_positives", "pvalue_k"} <= {k for r in refined for k in r}
    with open(out / "benchmark.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    methods = {r["method"] for r in rows}
    assert {"FV128 raw", "FV128 w-norm", "BOW1K raw", "BOW1K p-value", "DENSEVLAD64 raw",
            "FV128+DENSEVLAD64 w-norm"} <= methods
    # the verified row of the chosen encoding, under its model's own calibration
    verified = [m for m in methods if m.endswith(" + verification")]
    assert len(verified) == 1 and verified[0].startswith(frozen.localize_encoding.upper() + " ")
    for r in rows:
        assert float(r["recall@1_low"]) <= float(r["recall@1"]) <= float(r["recall@1_high"])
    text = (out / "benchmark.md").read_text()
    assert "Pooled over 1 cities" in text and "McNemar p" in text
    assert "Localization with the confidence map of city 100" in text
    confidence = json.loads((out / "confidence.json").read_text())
    assert confidence["fitted_on"]["tuning_seed"] == 100
    for figure in ("recall_curves.png", "recall_by_condition.png"):
        assert (out / figure).stat().st_size > 10_000
    # a rerun reuses the cities, models, evaluations and localizations
    before = (out / "city1" / "evaluation" / "localization" / "summary.json").stat().st_mtime_ns
    capsys.readouterr()
    assert main(["benchmark", "--tiny", "-o", str(out)]) == 0
    assert "Pooled over 1 cities" in capsys.readouterr().out
    after = (out / "city1" / "evaluation" / "localization" / "summary.json").stat().st_mtime_ns
    assert before == after
    # the settings of one tuning city are not reused for another
    assert main(["benchmark", "--tiny", "--tuning-seed", "7", "-o", str(out)]) == 2
    assert "chosen on city 100" in capsys.readouterr().err


@pytest.mark.shared
def test_tiny_benchmark_with_nordland(tiny_run, shared, capsys):
    source = shared / "data/nordland_seqslam_64x32/datasets/nordland_trimmed"
    assert main(["benchmark", "--tiny", "--nordland", str(source), "-o", str(tiny_run)]) == 0
    text = (tiny_run / "benchmark.md").read_text()
    assert "## Nordland (winter vs summer, 60 frames)" in text
    with open(tiny_run / "benchmark.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["city"].startswith("Nordland")]
    assert {r["method"] for r in rows} >= {"FV128 raw", "FV128 w-norm", "FV128 p-value"}
    # the images stay in ../shared: the world holds links
    link = next((tiny_run / "nordland" / "database").glob("images-*.png"))
    assert link.is_symlink() and link.resolve().is_relative_to(source.resolve())


@pytest.mark.shared
def test_tiny_benchmark_with_gardens_point_localizes_real_night_frames(tiny_run, shared):
    source = shared / "data/gardens_point_walking"
    assert main(["benchmark", "--tiny", "--gardens-point", str(source), "-o",
                 str(tiny_run)]) == 0
    text = (tiny_run / "benchmark.md").read_text()
    assert "## Gardens Point (night_right 050-099 vs day_right, reported)" in text
    with open(tiny_run / "benchmark.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["city"].startswith("Gardens Point")]
    methods = {r["method"] for r in rows}
    assert {"FV128 raw", "FV128 w-norm"} <= methods
    # perloc localize on the world's frames: its '+ verification' rows, in frames
    assert any(m.endswith("+ verification") for m in methods), methods
    world = tiny_run / "gardens_point_night"
    assert sorted(p.name for p in (world / "queries").iterdir())[0] == "Image050.jpg"
    assert (world / "queries" / "Image050.jpg").resolve().is_relative_to(source.resolve())


def test_an_imported_world_names_what_it_lacks(tmp_path, capsys):
    (tmp_path / "world").mkdir()
    assert main(["benchmark", "--tiny", "--imported", str(tmp_path / "world"),
                 "-o", str(tmp_path / "out")]) == 2
    assert "not an imported world (no world.json)" in capsys.readouterr().err


def test_the_localize_encoding_is_chosen_where_real_tuning_worlds_say():
    from perloc.evaluate.tune import choose_across_worlds

    synthetic = {"fv128+densevlad4096": 0.379, "densevlad4096": 0.350, "fv128": 0.321}
    night = {"fv128+densevlad4096": 0.50, "densevlad4096": 0.53, "fv128": 0.24}
    left = {"fv128+densevlad4096": 0.80, "densevlad4096": 0.81, "fv128": 0.60}
    alone = choose_across_worlds(synthetic, {})
    assert alone["chosen"] == "fv128+densevlad4096" and alone["real_choice"] is None
    both = choose_across_worlds(synthetic, {"night": night, "left": left})
    assert both["chosen"] == "densevlad4096" and both["agree"] is False
    assert both["synthetic_choice"] == "fv128+densevlad4096"
    assert both["scores"]["real mean"]["densevlad4096"] == pytest.approx(0.67)
    # a tie on the real worlds goes to the synthetic city's better one
    tie = choose_across_worlds(synthetic, {"night": {k: 0.5 for k in synthetic}})
    assert tie["chosen"] == "fv128+densevlad4096" and tie["agree"] is True
    # a world that lacks a candidate does not vote
    assert choose_across_worlds(synthetic, {"part": {"fv128": 0.9}})["real_choice"] is None
    frozen = FrozenSettings(100, {k: {} for k in synthetic},
                            {k: {"recall@1": v} for k, v in synthetic.items()})
    assert frozen.choose_localize_encoding("auto", {"night": night}) == "densevlad4096"
    assert frozen.localize_choice["by"] == "real tuning worlds: night"
    assert frozen.choose_localize_encoding("fv128") == "fv128"


def test_frozen_settings_carry_their_run_and_refuse_a_hand_edit(tmp_path):
    frozen = FrozenSettings(100, {"fv128": {"C1": 0.1}}, {"fv128": {"recall@1": 0.3}},
                            "fv128")
    path = frozen.save(tmp_path / "settings.json")
    written = json.loads(path.read_text())
    assert written["written_by"]["command"] and len(written["checksum"]) == 64
    assert FrozenSettings.load(path).per_encoding == {"fv128": {"C1": 0.1}}
    written["per_encoding"]["fv128"]["C1"] = 10.0  # edited by hand
    path.write_text(json.dumps(written))
    with pytest.raises(SettingsError, match="checksum"):
        FrozenSettings.load(path)
