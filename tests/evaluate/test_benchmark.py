"""perloc benchmark: settings frozen on a tuning city, refused on a test city; the tiny run."""

from __future__ import annotations

import csv

import pytest

from perloc.cli import main
from perloc.evaluate.benchmark import BenchmarkConfig, BenchmarkError, FrozenSettings


def test_settings_chosen_on_a_test_city_are_refused(tmp_path):
    with pytest.raises(BenchmarkError, match="also a test seed"):
        BenchmarkConfig(tuning_seed=2, test_seeds=(1, 2)).validate()
    frozen = FrozenSettings(3, {"fv128": {}})
    path = frozen.save(tmp_path / "settings.json")
    again = FrozenSettings.load(path)
    assert again.tuning_seed == 3
    with pytest.raises(BenchmarkError, match="which is a test city"):
        again.check((1, 3))
    again.check((1, 2))


def test_tiny_benchmark_runs_the_whole_path(tmp_path, capsys):
    out = tmp_path / "bench"
    assert main(["benchmark", "--tiny", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Pooled over 1 cities" in printed and "McNemar p" in printed
    frozen = FrozenSettings.load(out / "settings.json")
    assert frozen.tuning_seed == 100 and set(frozen.per_encoding) == {"bow1k", "fv128"}
    with open(out / "benchmark.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    methods = {r["method"] for r in rows}
    assert {"FV128 raw", "FV128 w-norm", "BOW1K raw", "BOW1K p-value"} <= methods
    for r in rows:
        assert float(r["recall@1_low"]) <= float(r["recall@1"]) <= float(r["recall@1_high"])
    # a rerun reuses the cities, models and evaluations
    assert main(["benchmark", "--tiny", "-o", str(out)]) == 0
    assert "Pooled over 1 cities" in capsys.readouterr().out
    # the settings of one tuning city are not reused for another
    assert main(["benchmark", "--tiny", "--tuning-seed", "7", "-o", str(out)]) == 2
    assert "chosen on city 100" in capsys.readouterr().err
