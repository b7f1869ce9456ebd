"""Recall@K (thesis section 5.2): a query is correct at K when at least one of its
top-K database images lies within the distance threshold of its true position.

The denominator is all queries. Queries without any database image within the
threshold cannot be answered by any method; they are counted and reported
separately (and stay in the denominator, as in the thesis' tables).
"""

from __future__ import annotations

import csv
import io
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from perloc.errors import PerlocError
from perloc.geo.naming import parse_file_name
from perloc.geo.views import read_views
from perloc.io import atomic_write_text
from perloc.layout import RANKS, RESULTS_CSV

DEFAULT_KS = (1, 2, 5, 10, 20)


def slug(method: str) -> str:
    """File name of a method's per-query ranks: ``FV128 w-norm`` -> ``fv128-w-norm``."""
    return re.sub(r"[^a-z0-9]+", "-", method.lower()).strip("-")


def correct_at(ranked: np.ndarray, db_positions: np.ndarray, query_positions: np.ndarray,
               threshold: float) -> np.ndarray:
    """(Q, K) bool: the database image at rank k is within ``threshold`` of the query."""
    d = db_positions[np.maximum(ranked, 0)] - query_positions[:, None, :]
    return ((d ** 2).sum(axis=2) <= threshold ** 2) & (ranked >= 0)  # -1 pads a short list


def first_correct_rank(ranked: np.ndarray, db_positions: np.ndarray,
                       query_positions: np.ndarray, threshold: float) -> np.ndarray:
    """1-based rank of the first correct database image per query; 0 if none in the list."""
    ok = correct_at(ranked, db_positions, query_positions, threshold)
    return np.where(ok.any(axis=1), ok.argmax(axis=1) + 1, 0)


def recall_from_ranks(first: np.ndarray, ks=DEFAULT_KS) -> dict[int, float]:
    """Fraction of all queries whose first correct rank is at most k, for each k."""
    n = max(len(first), 1)
    return {int(k): float(((first > 0) & (first <= k)).sum() / n) for k in ks}


def recall_at_k(ranked: np.ndarray, db_positions: np.ndarray, query_positions: np.ndarray,
                ks=DEFAULT_KS, threshold: float = 20.0) -> dict[int, float]:
    """Fraction of all queries with a correct image among their top k, for each k."""
    return recall_from_ranks(
        first_correct_rank(ranked, db_positions, query_positions, threshold), ks)


@dataclass
class MethodResult:
    method: str
    recall: dict[int, float]
    first_rank: np.ndarray  # 1-based rank of the first correct image, 0 if none in the list
    unanswerable: int
    query_ms: float = float("nan")
    bytes_per_image: float = float("nan")
    ranked: np.ndarray | None = field(default=None, repr=False)


def disagreements(base: MethodResult, ours: MethodResult, limit: int = 4
                  ) -> list[tuple[int, str]]:
    """Queries worth showing side by side (thesis figs. 5.9-5.11): first those ``ours``
    finds at rank 1 and ``base`` does not, then one the other way round, then one both
    find; (query index, what happened) in that order, at most ``limit``."""
    a, b = base.first_rank == 1, ours.first_rank == 1
    groups = [(np.flatnonzero(b & ~a), f"only {ours.method}"),
              (np.flatnonzero(a & ~b), f"only {base.method}"),
              (np.flatnonzero(a & b), "both")]
    quota = [max(limit - 2, 1), 1, 1]
    picked: list[tuple[int, str]] = []
    for (idx, label), n in zip(groups, quota, strict=True):
        picked += [(int(i), label) for i in idx[:n]]
    for idx, label in groups:  # fill from any group when one ran short
        picked += [(int(i), label) for i in idx if (int(i), label) not in picked]
    return picked[:limit]


def best_per_panorama(ranked: np.ndarray, panorama: np.ndarray) -> np.ndarray:
    """Keep, in each ranked list, only the best-ranked view of every panorama (the Tokyo 24/7
    protocol); lists are padded with -1 where fewer panoramas than ranks remain."""
    out = np.full_like(ranked, -1)
    for i, row in enumerate(ranked):
        _, first = np.unique(panorama[row], return_index=True)
        keep = row[np.sort(first)]
        out[i, :len(keep)] = keep
    return out


def panorama_ids(root: Path, names: list[str]) -> np.ndarray:
    """Panorama of each database image: views.csv's pano_id, else the @...@ name's field,
    else the image itself."""
    table = {r["file"]: r["pano_id"] for r in read_views(root) or []}
    out = []
    for n in names:
        if n in table:
            out.append(table[n])
            continue
        try:
            out.append(parse_file_name(Path(n).name)["pano_id"] or n)
        except ValueError:
            out.append(n)
    _, codes = np.unique(np.array(out), return_inverse=True)
    return codes


def answerable(db_positions: np.ndarray, query_positions: np.ndarray,
               threshold: float) -> np.ndarray:
    """True for the queries with at least one database image within the threshold."""
    out = np.zeros(len(query_positions), bool)
    for s in range(0, len(query_positions), 256):
        d = query_positions[s:s + 256, None, :] - db_positions[None, :, :]
        out[s:s + 256] = ((d ** 2).sum(axis=2) <= threshold ** 2).any(axis=1)
    return out


def evaluate_ranking(method: str, ranked: np.ndarray, db_positions: np.ndarray,
                     query_positions: np.ndarray, ks=DEFAULT_KS, threshold: float = 20.0
                     ) -> MethodResult:
    first = first_correct_rank(ranked, db_positions, query_positions, threshold)
    recall = recall_from_ranks(first, ks)
    missing = int((~answerable(db_positions, query_positions, threshold)).sum())
    return MethodResult(method, recall, first, missing, ranked=ranked)


def results_markdown(results: list[MethodResult], ks=DEFAULT_KS) -> str:
    """The layout of the thesis' tables 5.1/5.2: methods x recall@K, plus time and memory."""
    head = "| method | " + " | ".join(f"r@{k}" for k in ks) + " | ms/query | bytes/image |"
    rows = [head, "|" + "---|" * (len(ks) + 3)]
    for r in results:
        cells = " | ".join(f"{100 * r.recall[k]:.1f}" for k in ks)
        rows.append(f"| {r.method} | {cells} | {r.query_ms:.2f} | {r.bytes_per_image:.0f} |")
    return "\n".join(rows) + "\n"


def results_csv(results: list[MethodResult], ks=DEFAULT_KS) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method", *[f"recall@{k}" for k in ks], "ms_per_query", "bytes_per_image",
                "unanswerable"])
    for r in results:
        w.writerow([r.method, *[f"{r.recall[k]:.4f}" for k in ks], f"{r.query_ms:.3f}",
                    f"{r.bytes_per_image:.0f}", r.unanswerable])
    return buf.getvalue()


def write_ranks(path: Path, query_names: list[str], db_names: list[str],
                result: MethodResult, keep: int = 5) -> None:
    """Per-query CSV: first correct rank (0: none in the list) and the top database images."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["query", "first_correct_rank", *[f"top{i + 1}" for i in range(keep)]])
    for q, first, row in zip(query_names, result.first_rank, result.ranked, strict=True):
        w.writerow([q, int(first), *[db_names[j] for j in row[:keep]]])
    atomic_write_text(path, buf.getvalue())


def load_results(folder: Path) -> list[MethodResult]:
    """The results that ``perloc evaluate`` wrote into ``folder`` (table and per-query ranks)."""
    path = Path(folder) / RESULTS_CSV
    if not path.is_file():
        raise PerlocError(f"{folder}: no results.csv; run 'perloc evaluate' first")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out = []
    for row in rows:
        ks = sorted(int(c.split("@")[1]) for c in row if c.startswith("recall@"))
        with open(Path(folder) / RANKS / f"{slug(row['method'])}.csv", newline="") as f:
            ranks = [r for r in csv.DictReader(f)]
        first = np.array([int(r["first_correct_rank"]) for r in ranks])
        out.append(MethodResult(row["method"], {k: float(row[f"recall@{k}"]) for k in ks},
                                first, int(row["unanswerable"]), float(row["ms_per_query"]),
                                float(row["bytes_per_image"]),
                                ranked=np.zeros((len(first), max(20, max(ks))), np.int64)))
    return out


def query_order(eval_dir: Path, results: list[MethodResult]) -> list[str]:
    with open(eval_dir / RANKS / f"{slug(results[0].method)}.csv", newline="") as f:
        return [r["query"] for r in csv.DictReader(f)]


def results_with_conditions(eval_dir: Path, queries_csv: Path
                            ) -> tuple[list[MethodResult], list[str]]:
    """The methods' results of one city (from its evaluation folder) and the conditions of
    its queries in the ranks' order."""
    results = load_results(eval_dir)
    with open(queries_csv, newline="") as f:
        cond = {Path(r["file"]).name: r.get("condition", "") for r in csv.DictReader(f)}
    names = query_order(eval_dir, results)
    return results, [cond.get(Path(n).name, "") for n in names]
