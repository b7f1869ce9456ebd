"""Recall@K against hand-computed cases."""

from __future__ import annotations

import numpy as np

from perloc.evaluate.recall import (
    MethodResult,
    disagreements,
    evaluate_ranking,
    results_csv,
    results_markdown,
)

DB = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0], [300.0, 0.0]])


def test_recall_at_k_by_hand():
    queries = np.array([[5.0, 0.0],     # near image 0
                        [195.0, 10.0],  # near image 2 (distance 11.2 m)
                        [300.0, 30.0],  # 30 m from image 3: answerable at 25 m, not at 20
                        [600.0, 0.0]])  # nothing near
    ranked = np.array([[0, 1, 2],       # correct at rank 1
                       [3, 1, 2],       # correct at rank 3
                       [3, 0, 1],       # image 3 is 30 m away
                       [0, 1, 2]])
    r = evaluate_ranking("m", ranked, DB, queries, (1, 2, 3), threshold=20.0)
    assert r.recall == {1: 0.25, 2: 0.25, 3: 0.5}
    assert list(r.first_rank) == [1, 3, 0, 0]
    assert r.unanswerable == 2
    r25 = evaluate_ranking("m", ranked, DB, queries, (1, 2, 3), threshold=31.0)
    assert r25.recall == {1: 0.5, 2: 0.5, 3: 0.75}
    assert r25.unanswerable == 1


def test_tables_have_every_method_and_k():
    queries = DB[:2] + 1.0
    a = evaluate_ranking("raw", np.array([[0], [0]]), DB, queries, (1,), 20.0)
    b = evaluate_ranking("w-norm", np.array([[0], [1]]), DB, queries, (1,), 20.0)
    md = results_markdown([a, b], (1,))
    assert "| raw | 50.0 |" in md and "| w-norm | 100.0 |" in md
    rows = results_csv([a, b], (1,)).splitlines()
    assert rows[0].startswith("method,recall@1") and rows[2].startswith("w-norm,1.0000")


def test_best_view_per_panorama():
    from perloc.evaluate.recall import best_per_panorama

    panorama = np.array([0, 0, 0, 1, 1, 2])
    ranked = np.array([[1, 0, 4, 2, 5, 3], [5, 4, 3, 2, 1, 0]])
    got = best_per_panorama(ranked, panorama)
    assert got.tolist() == [[1, 4, 5, -1, -1, -1], [5, 4, 2, -1, -1, -1]]
    # padded lists still evaluate: -1 is never correct
    queries = np.array([[0.0, 0.0], [0.0, 0.0]])
    pos = np.array([[500.0, 0], [0, 0], [500, 0], [500, 0], [500, 0], [500, 0]])
    r = evaluate_ranking("m", got, pos, queries, (1, 3), 20.0)
    assert r.recall == {1: 0.5, 3: 0.5}  # query 1: panorama 0 is represented by image 2
    r = evaluate_ranking("m", ranked, pos, queries, (1, 6), 20.0)
    assert r.recall == {1: 0.5, 6: 1.0}


def test_disagreements_first_show_what_only_ours_finds():
    def result(name, first):
        return MethodResult(name, {1: 0.0}, np.array(first), 0)

    base = result("raw", [1, 2, 1, 0, 3, 1, 5])
    ours = result("ours", [1, 1, 2, 1, 1, 1, 1])
    # only ours at rank 1: queries 1, 3, 4, 6; only raw: 2; both: 0, 5
    assert disagreements(base, ours, 4) == [(1, "only ours"), (3, "only ours"), (2, "only raw"),
                                            (0, "both")]
    # with fewer than the quota in one group the others fill the figure
    ours = result("ours", [1, 2, 2, 0, 3, 1, 5])
    assert disagreements(base, ours, 4) == [(2, "only raw"), (0, "both"), (5, "both")]
