"""Is a difference of recall real? Intervals over queries and paired tests.

- :func:`recall_intervals`: percentile bootstrap of recall@K over the queries (the
  queries are the sample: a city's other photos would give other numbers).
- :func:`mcnemar`: the exact McNemar test of two methods on the same queries (paired:
  only the queries where exactly one of them is right count), two-sided, from SciPy's
  exact binomial test.
- :func:`compare`: the verdict a results table prints, "better" or "worse" only where
  the interval of the difference excludes zero and the test rejects at ``alpha``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def recall_intervals(first_rank: np.ndarray, ks=(1, 5, 10, 20), n: int = 2000, seed: int = 0,
                     level: float = 0.95) -> dict[int, tuple[float, float]]:
    """(low, high) of recall@K for each K: ``first_rank`` is the 1-based rank of the first
    right database image per query, 0 when none is in the list."""
    first = np.asarray(first_rank)
    if first.size == 0:
        raise ValueError("no queries to bootstrap over")
    rng = np.random.default_rng(seed)
    samples = first[rng.integers(0, first.size, (n, first.size))]
    tail = 100 * (1 - level) / 2
    out = {}
    for k in ks:
        hits = ((samples > 0) & (samples <= k)).mean(axis=1)
        lo, hi = np.percentile(hits, [tail, 100 - tail])
        out[int(k)] = (float(lo), float(hi))
    return out


@dataclass(frozen=True)
class McNemar:
    only_a: int  # queries only method A gets right
    only_b: int  # queries only method B gets right
    p_value: float  # two-sided exact


def mcnemar(right_a: np.ndarray, right_b: np.ndarray) -> McNemar:
    """The exact McNemar test of two methods' right/wrong outcomes on the same queries."""
    a, b = np.asarray(right_a, bool), np.asarray(right_b, bool)
    if a.shape != b.shape:
        raise ValueError("the two methods must be scored on the same queries")
    only_a, only_b = int((a & ~b).sum()), int((b & ~a).sum())
    n = only_a + only_b
    from scipy.stats import binomtest  # (here: half a second of CPU to import)

    p = 1.0 if n == 0 else float(binomtest(only_a, n, 0.5).pvalue)
    return McNemar(only_a, only_b, p)


@dataclass(frozen=True)
class Comparison:
    difference: float  # recall of A minus recall of B (fraction)
    low: float  # bootstrap interval of the difference
    high: float
    test: McNemar
    verdict: str  # "better", "worse" or "no difference shown"


def compare(right_a: np.ndarray, right_b: np.ndarray, alpha: float = 0.05, n: int = 2000,
            seed: int = 0) -> Comparison:
    """A against B on the same queries: the paired difference of recall, its bootstrap
    interval, the McNemar test and the verdict both must agree on."""
    a, b = np.asarray(right_a, bool), np.asarray(right_b, bool)
    test = mcnemar(a, b)
    d = a.astype(np.float64) - b.astype(np.float64)
    rng = np.random.default_rng(seed)
    diffs = d[rng.integers(0, d.size, (n, d.size))].mean(axis=1)
    tail = 100 * alpha / 2
    lo, hi = (float(v) for v in np.percentile(diffs, [tail, 100 - tail]))
    verdict = "no difference shown"
    if test.p_value < alpha and lo > 0:
        verdict = "better"
    elif test.p_value < alpha and hi < 0:
        verdict = "worse"
    return Comparison(float(d.mean()), lo, hi, test, verdict)


def intervals_markdown(results: list, ks=(1, 5, 10, 20),
                       suffix_apart: str | None = " + verification") -> str:
    """recall@K with 95% intervals for every method, and recall@1 against the raw descriptor
    of the same encoding (paired difference, its interval, exact McNemar p, verdict).

    ``results`` are :class:`perloc.evaluate.recall.MethodResult` on the same queries; rows
    whose name ends with ``suffix_apart`` are scored on their own query order and are not
    paired (None: every row is in the same query order, all are paired)."""
    ks = [k for k in ks if k in results[0].recall]
    head = ["method"] + [f"r@{k} [95% CI]" for k in ks] + ["r@1 vs raw [95% CI]", "McNemar p",
                                                            "verdict"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    raw_of = _raw_of(results, suffix_apart)
    for r in results:
        ci = recall_intervals(r.first_rank, ks)
        cells = [r.method] + [f"{100 * r.recall[k]:.1f} [{100 * ci[k][0]:.1f}, "
                              f"{100 * ci[k][1]:.1f}]" for k in ks]
        base = raw_of(r)
        if base is None:
            cells += ["-", "-", "-"]
        else:
            c = compare(r.first_rank == 1, base.first_rank == 1)
            cells += [f"{100 * c.difference:+.1f} [{100 * c.low:+.1f}, {100 * c.high:+.1f}]",
                      f"{c.test.p_value:.3f}", c.verdict]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _raw_of(results: list, suffix_apart: str | None):
    """method result -> the raw descriptor's result of the same encoding (None for the raw
    rows themselves, rows of another query order, encodings without a raw row)."""
    raw = {r.method[: -len(" raw")]: r for r in results if r.method.endswith(" raw")}

    def base(r):
        if suffix_apart and r.method.endswith(suffix_apart):
            return None
        b = next((b for enc, b in raw.items() if r.method.startswith(enc + " ")), None)
        return None if b is r else b
    return base


def conditions_markdown(results: list, conditions: list[str],
                        suffix_apart: str | None = " + verification") -> str:
    """recall@1 with its 95% interval per query condition (``conditions``: one per query,
    in the results' query order), and for each classifier its paired difference to the
    raw descriptor of the same encoding on that condition's queries, with the McNemar p."""
    names = sorted(set(conditions) - {""})
    cond = np.asarray(conditions, dtype=object)
    counts = {c: int((cond == c).sum()) for c in names}
    head = ["method"] + [f"{c} ({counts[c]}): r@1 [95% CI], vs raw (p)" for c in names]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    raw_of = _raw_of(results, suffix_apart)
    for r in results:
        if suffix_apart and r.method.endswith(suffix_apart):
            continue  # its own query order: the conditions do not line up
        cells = [r.method]
        for c in names:
            first = r.first_rank[cond == c]
            lo, hi = recall_intervals(first, (1,))[1]
            cell = f"{100 * np.mean(first == 1):.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"
            base = raw_of(r)
            if base is not None:
                d = compare(first == 1, base.first_rank[cond == c] == 1)
                p = "<0.001" if d.test.p_value < 0.001 else f"{d.test.p_value:.3f}"
                cell += f", {100 * d.difference:+.1f} ({p})"
            cells.append(cell)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
