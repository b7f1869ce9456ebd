"""``perloc evaluate`` on a crawled synthetic city: every method, the table and the figure."""

from __future__ import annotations

import csv

from perloc.cli import main
from perloc.learn.train import train
from tests.learn.conftest import SMALL_TRAIN


def test_evaluate_all_methods(city_dataset, tmp_path, capsys):
    models = [train(city_dataset / "encodings" / e, tmp_path / e, SMALL_TRAIN, n_workers=0,
                    progress=False) for e in ("bow1k", "fv128")]
    out = tmp_path / "eval"
    queries = city_dataset.parent / "city" / "queries.csv"
    assert main(["evaluate", *map(str, models), "--queries", str(queries), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    for method in ("BOW1K raw", "BOW1K SVM no calib", "BOW1K w-norm", "BOW1K p-value",
                   "FV128 raw", "FV128 w-norm", "FV128 p-value", "FV128 PCA whitening",
                   "FV128 LDA"):
        assert f"| {method} |" in printed
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 10
    for r in rows:
        recalls = [float(r[f"recall@{k}"]) for k in (1, 2, 5, 10, 20)]
        assert recalls == sorted(recalls) and 0 <= recalls[0] and recalls[-1] <= 1
    with open(out / "ranks" / "fv128-w-norm.csv", newline="") as f:
        ranks = list(csv.DictReader(f))
    assert len(ranks) == 24 and all(int(r["first_correct_rank"]) >= 0 for r in ranks)
    assert (out / "recall.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["evaluate", str(models[0]), "--queries", str(tmp_path / "none.csv")]) == 2
