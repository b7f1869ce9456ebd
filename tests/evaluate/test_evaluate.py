"""``perloc evaluate`` on a crawled synthetic city: every method, the table and the figure."""

from __future__ import annotations

import csv

import cv2
import h5py
import numpy as np

from perloc.cli import main
from perloc.learn.train import train
from tests.learn.conftest import SMALL_TRAIN
from tests.pinned import check_pinned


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
    check_pinned("evaluate: the session city, bow1k and fv128, SMALL_TRAIN",
                 {f"{r['method']} r@{k}": float(r[f"recall@{k}"]) for r in rows
                  for k in (1, 5, 10)}, one=1 / 24)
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
    # a second run reuses the suppressed database; --no-confusers leaves the baseline out
    cache = out / "cache" / "confusers-bow1k.npz"
    stamp = cache.stat().st_mtime_ns
    capsys.readouterr()
    assert main(["evaluate", str(models[0]), str(queries), "-o", str(out)]) == 0  # QUERIES.csv
    again = capsys.readouterr().out
    row = next(line for line in printed.splitlines() if "| BOW1K conf. supp. |" in line)
    assert row.split("|")[2:7] == next(
        line for line in again.splitlines() if "| BOW1K conf. supp. |" in line).split("|")[2:7]
    assert cache.stat().st_mtime_ns == stamp
    assert main(["evaluate", str(models[0]), "--queries", str(queries), "--no-confusers",
                 "-o", str(tmp_path / "eval2")]) == 0
    assert "conf. supp." not in capsys.readouterr().out
    assert main(["evaluate", str(models[0]), "--queries", str(tmp_path / "none.csv")]) == 2
    assert main(["evaluate", str(models[0])]) == 2
    assert "which queries?" in capsys.readouterr().err
    assert main(["evaluate", str(models[0]), "--queries", str(queries), "--streets",
                 str(tmp_path / "none.geojson"), "-o", str(out)]) == 2


def open_in_chromium(page) -> str:
    """The DOM of ``page`` after its scripts ran, from headless Chromium."""
    import shutil
    import subprocess

    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    assert browser, "Debian's chromium is needed (installed by make test)"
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


def test_demo_recognition_half_reuses_what_is_done(city_dataset, tmp_path, capsys):
    import shutil

    from perloc.layout import LOCK_FILE
    from perloc.pipeline.demo import run_recognition

    queries = city_dataset.parent / "city" / "queries.csv"
    # a copy: the run's shared dataset is read by other processes' tests, never written
    dataset = tmp_path / "dataset"
    shutil.copytree(city_dataset, dataset, ignore=shutil.ignore_patterns("models", LOCK_FILE))
    city_dataset = dataset
    report = run_recognition(city_dataset, queries, encodings=("bow1k", "fv128"))
    printed = capsys.readouterr().out
    assert "| FV128 w-norm |" in printed and "| BOW1K p-value |" in printed
    check_report_in_browser(report)
    manifests = sorted((city_dataset / "models").glob("*/manifest.json"))
    assert len(manifests) == 2
    stamps = [m.stat().st_mtime_ns for m in manifests]
    results = city_dataset.parent / "evaluation" / "results.csv"
    evaluated = results.stat().st_mtime_ns
    run_recognition(city_dataset, queries, encodings=("bow1k", "fv128"))
    assert [m.stat().st_mtime_ns for m in manifests] == stamps  # nothing was retrained
    # nor evaluated again: the same models and queries, the stored tables printed
    assert results.stat().st_mtime_ns == evaluated
    def tables(text: str) -> list[str]:
        return [line for line in text.splitlines() if line.startswith("|")]
    assert tables(capsys.readouterr().out) == tables(printed) != []


def _tiny_image(path) -> np.ndarray:
    """A descriptor computed outside perloc: the zero-mean 16x12 grey thumbnail."""
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    tiny = cv2.resize(image, (16, 12), interpolation=cv2.INTER_AREA).astype(np.float32)
    return (tiny - tiny.mean()).ravel()


def test_imported_descriptor_with_and_without_classifiers(city_dataset, tmp_path, capsys):
    import shutil

    from perloc.features.images import list_images
    from perloc.layout import LOCK_FILE

    city = city_dataset.parent / "city"
    # a copy: the run's shared dataset is read by other processes' tests, never written
    dataset = tmp_path / "dataset"
    shutil.copytree(city_dataset, dataset, ignore=shutil.ignore_patterns(LOCK_FILE))
    root, names = list_images(dataset)
    with h5py.File(tmp_path / "tiny.h5", "w") as h5:  # database: HDF5 keyed by image name
        for n in names:
            h5[n] = _tiny_image(root / n)
    qroot, qnames = list_images(city / "queries")  # queries: .npy and a names file
    np.save(tmp_path / "tiny-queries.npy", np.stack([_tiny_image(qroot / n) for n in qnames]))
    (tmp_path / "tiny-queries.txt").write_text("\n".join(reversed(qnames)))
    assert main(["encode", str(dataset), "--import", str(tmp_path / "tiny.h5"),
                 "--name", "tiny"]) == 0
    # rows in another order than the folder's: matched by name
    q = np.load(tmp_path / "tiny-queries.npy")[::-1]
    np.save(tmp_path / "tiny-queries.npy", q)
    assert main(["encode", str(dataset), "--import", str(tmp_path / "tiny-queries.npy"),
                 "--names", str(tmp_path / "tiny-queries.txt"), "--queries",
                 str(city / "queries"), "--name", "tiny"]) == 0
    imported = np.load(dataset / "encodings/tiny/queries/database.npy")
    assert np.allclose(imported[0], q[-1] / np.linalg.norm(q[-1]), atol=1e-6)
    model = train(dataset / "encodings" / "tiny", tmp_path / "tiny", SMALL_TRAIN,
                  n_workers=0, progress=False)
    capsys.readouterr()
    out = tmp_path / "eval"
    assert main(["evaluate", str(model), "--queries", str(city / "queries.csv"), "-o",
                 str(out)]) == 0
    printed = capsys.readouterr().out
    for method in ("TINY raw", "TINY SVM no calib", "TINY w-norm", "TINY p-value"):
        assert f"| {method} |" in printed
    assert (out / "examples-tiny.png").is_file()
    # a descriptor of another dimension is refused, in one line
    np.save(tmp_path / "short.npy", q[:, :10])
    assert main(["encode", str(dataset), "--import", str(tmp_path / "short.npy"),
                 "--names", str(tmp_path / "tiny-queries.txt"), "--queries",
                 str(city / "queries"), "--name", "tiny"]) == 2
    assert "10-dimensional descriptors for a 192-dimensional" in capsys.readouterr().err
