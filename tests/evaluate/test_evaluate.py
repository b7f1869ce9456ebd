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
                   "BOW1K conf. supp.",
                   "FV128 raw", "FV128 w-norm", "FV128 p-value", "FV128 PCA whitening",
                   "FV128 LDA"):
        assert f"| {method} |" in printed
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 11
    for r in rows:
        recalls = [float(r[f"recall@{k}"]) for k in (1, 2, 5, 10, 20)]
        assert recalls == sorted(recalls) and 0 <= recalls[0] and recalls[-1] <= 1
    with open(out / "ranks" / "fv128-w-norm.csv", newline="") as f:
        ranks = list(csv.DictReader(f))
    assert len(ranks) == 24 and all(int(r["first_correct_rank"]) >= 0 for r in ranks)
    for png in ("recall.png", "memory.png", "map-fv128.png", "map-bow1k.png",
                "calibration-fv128.png", "calibration-bow1k.png", "contributions-bow1k.png",
                "examples-fv128.png", "examples-bow1k.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    check_report_in_browser(out / "report.html")
    # the report is rebuilt from the saved results alone
    (out / "report.html").unlink()
    assert main(["report", str(out), "--title", "again"]) == 0
    check_report_in_browser(out / "report.html")
    assert main(["evaluate", str(models[0]), "--queries", str(tmp_path / "none.csv")]) == 2
    assert main(["evaluate", str(models[0]), "--queries", str(queries), "--streets",
                 str(tmp_path / "none.geojson"), "-o", str(out)]) == 2


def open_in_chromium(page) -> str:
    """The DOM of ``page`` after its scripts ran, from headless Chromium."""
    import shutil
    import subprocess

    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    assert browser, "Debian's chromium is needed (installed by .ci/run)"
    run = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu",
                          "--virtual-time-budget=10000", "--dump-dom", page.as_uri()],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    return run.stdout


def check_report_in_browser(page) -> None:
    import re

    dom = open_in_chromium(page)
    body = re.search(r"<body[^>]*>", dom).group(0)
    total = int(re.search(r'data-images="(\d+)"', body).group(1))
    loaded = int(re.search(r'data-images-loaded="(\d+)"', body).group(1))
    assert total >= 8 and loaded == total
    assert '<table id="results">' in dom and dom.count("<tr>") >= 3


def test_demo_recognition_half_reuses_what_is_done(city_dataset, capsys):
    from perloc.demo import run_recognition

    queries = city_dataset.parent / "city" / "queries.csv"
    report = run_recognition(city_dataset, queries, encodings=("bow1k", "fv128"))
    printed = capsys.readouterr().out
    assert "| FV128 w-norm |" in printed and "| BOW1K p-value |" in printed
    check_report_in_browser(report)
    manifests = sorted((city_dataset / "models").glob("*/manifest.json"))
    assert len(manifests) == 2
    stamps = [m.stat().st_mtime_ns for m in manifests]
    run_recognition(city_dataset, queries, encodings=("bow1k", "fv128"))
    assert [m.stat().st_mtime_ns for m in manifests] == stamps  # nothing was retrained
