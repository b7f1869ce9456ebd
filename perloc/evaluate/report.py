"""``perloc report``: one self-contained HTML page with the results table and the figures.

Images are embedded as data URIs, so the page can be mailed or archived alone.
A small script marks on the page how many of its images decoded, which is what
the browser test reads.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

from perloc.evaluate.figures import memory_vs_recall, rank_changes, recall_curves
from perloc.evaluate.localization import VERIFIED_SUFFIX, summary_markdown
from perloc.evaluate.recall import DEFAULT_KS, MethodResult
from perloc.io import atomic_write_text

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 70em; color: #222; }
table { border-collapse: collapse; margin: 1em 0; }
th, td { border: 1px solid #ccc; padding: 0.3em 0.7em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
td.best { font-weight: bold; background: #eef7ee; }
figure { display: inline-block; margin: 1em; vertical-align: top; }
figcaption { font-size: 0.9em; max-width: 36em; }
img { max-width: 36em; }
figure.wide img, figure.wide figcaption { max-width: 100%; }
"""

_CHECK = """
<script>
window.addEventListener('load', function () {
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) {
    if (imgs[i].complete && imgs[i].naturalWidth > 0) { ok++; }
  }
  document.body.setAttribute('data-images', imgs.length);
  document.body.setAttribute('data-images-loaded', ok);
});
</script>
"""


def _data_uri(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode()


def results_html(results: list[MethodResult], ks=DEFAULT_KS) -> str:
    best = {k: max(r.recall[k] for r in results) for k in ks}
    head = "".join(f"<th>recall@{k}</th>" for k in ks)
    rows = []
    for r in results:
        cells = "".join(
            f'<td class="{"best" if r.recall[k] == best[k] else ""}">{100 * r.recall[k]:.1f}</td>'
            for k in ks)
        rows.append(f"<tr><td>{html.escape(r.method)}</td>{cells}"
                    f"<td>{r.query_ms:.2f}</td><td>{r.bytes_per_image:.0f}</td></tr>")
    return (f'<table id="results"><thead><tr><th>method</th>{head}<th>ms / query</th>'
            f"<th>bytes / image</th></tr></thead><tbody>{''.join(rows)}</tbody></table>")


def write_report(results: list[MethodResult], out: str | Path, title: str = "perloc report",
                 ks=DEFAULT_KS, extra_figures: list[tuple[Path, str]] | None = None,
                 localization: list[dict] | None = None) -> Path:
    """Draw the figures into ``out`` and write ``out/report.html``.

    Without ``extra_figures``, the score maps and calibration figures already in
    ``out`` (from ``perloc evaluate``) are included.
    """
    out = Path(out)
    if extra_figures is None:
        captions = {"map": "calibrated scores over the map for one query (thesis fig. 1.2).",
                    "calibration": "p-value calibration of one database image (figs. 4.1, 5.5).",
                    "contributions": "feature contributions to one classifier (fig. 5.5).",
                    "examples": "example queries and the top matches of the raw descriptor and "
                                "of the classifiers, framed green (correct) or red (figs. "
                                "5.9-5.11)."}
        extra_figures = [(f, f"{f.stem.split('-', 1)[1].upper()}: {caption}")
                         for kind, caption in captions.items()
                         for f in sorted(out.glob(f"{kind}-*.png"))]
    ks = tuple(k for k in ks if k in results[0].recall)
    figures = [(recall_curves(results, out / "recall.png"),
                "Recall@K of every method (thesis figs. 5.4, 5.12).")]
    figures.append((memory_vs_recall(results, out / "memory.png"),
                    "Recall@1 against the memory per database image (thesis fig. 5.13)."))
    for base, ours in _pairs(results):
        path = rank_changes(base, ours, out / f"ranks-{len(figures)}.png")
        figures.append((path, f"Rank of the first correct image: {html.escape(base.method)} "
                              f"against {html.escape(ours.method)} (thesis figs. 5.14, 5.15)."))
    figures += list(extra_figures)
    unanswerable = results[0].unanswerable
    body = [f"<h1>{html.escape(title)}</h1>",
            f"<p>{len(results[0].first_rank)} queries; {unanswerable} of them have no database "
            "image within the distance threshold and count as failures for every method.</p>",
            results_html(results, ks)]
    for path, caption in figures:
        wide = ' class="wide"' if Path(path).name.startswith("examples-") else ""
        body.append(f'<figure{wide}><img src="{_data_uri(Path(path))}" alt="{caption}">'
                    f"<figcaption>{caption}</figcaption></figure>")
    for summary in localization or []:
        body += _localization_html(summary)
    return atomic_write_text(out / "report.html", page_html(title, body))


def page_html(title: str, body: list[str]) -> str:
    """A whole page in the report's style from its body's parts (HTML)."""
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}"
            f"</title><style>{_STYLE}</style></head><body>{''.join(body)}{_CHECK}"
            "</body></html>\n")


def _localization_html(summary: dict) -> list[str]:
    """The answers of ``perloc localize``: tables (from markdown) and their figures."""
    body = [f"<h2>Localization with {html.escape(summary['method'])}: where, which way, "
            "and how sure</h2>"]
    for block in summary_markdown(summary).split("\n\n"):
        lines = [ln for ln in block.strip().splitlines() if ln]
        if lines and lines[0].startswith("|"):
            head = [c.strip() for c in lines[0].strip("|").split("|")]
            rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines[2:]]
            body.append("<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head)
                        + "</tr>" + "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>"
                                                            for c in r) + "</tr>" for r in rows)
                        + "</table>")
        elif lines:
            text = " ".join(ln.lstrip("#").strip() for ln in lines)
            body.append(f"<p>{html.escape(text)}</p>")
    captions = {"error_cdf": "Position error of the answers (share of all queries).",
                "precision_recall": "Answer or abstain: precision against recall for the "
                                    "perloc probability and the confidence baselines.",
                "reliability": "Reliability of the perloc probability on held-out queries.",
                "examples": "Confident and right, confident and wrong, and rejected queries, "
                            "with the inlier matches of the best view."}
    for stem, caption in captions.items():
        path = Path(summary["folder"]) / f"{stem}.png"
        if path.is_file():
            wide = ' class="wide"' if stem == "examples" else ""
            body.append(f'<figure{wide}><img src="{_data_uri(path)}" alt="{caption}">'
                        f"<figcaption>{caption}</figcaption></figure>")
    return body


def _pairs(results: list[MethodResult]) -> list[tuple[MethodResult, MethodResult]]:
    """(raw, best calibrated) of each encoding, for the rank-change figures."""
    pairs = []
    for r in results:
        if r.method.endswith(" raw"):
            enc = r.method[:-4]
            ours = [o for o in results if o.method.startswith(enc)
                    and not o.method.endswith(VERIFIED_SUFFIX)  # other query order
                    and ("w-norm" in o.method or "p-value" in o.method)]
            if ours:
                pairs.append((r, max(ours, key=lambda o: o.recall[min(o.recall)])))
    return pairs
