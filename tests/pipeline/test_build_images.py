"""``perloc build --images``: a person's own images to a served model. A tiny frame
sequence made here (a camera sliding along a painted wall), phone photos with EXIF GPS,
and the real Gardens Point frames where ../shared is present: the answers for held-out
images are right, in the world's units, as strict JSON; a build killed in every step
resumes to the same model; bad input gets one line."""

from __future__ import annotations

import json
import random
import shutil
import signal
from pathlib import Path

import cv2
import numpy as np
import pytest

from perloc.cli import main
from perloc.evaluate.importers import BenchmarkFormatError, folder_positions
from perloc.layout import BUILD_PAGE, BUILD_RECORD, DENSE_GRIDS, FEATURES, TRAIN_TIMINGS
from tests.interrupt import digest, exists, glob, interrupt, leftovers
from tests.pipeline.test_build import _same_features as same_features

FRAMES = 36
HELD_OUT = range(3, FRAMES - 3, 6)  # frames not in the build: the photos it must place
STEP = 36  # pixels the camera moves between frames


def _strict(text: str):
    def refuse(constant):
        raise ValueError(f"not JSON: {constant}")
    return json.loads(text, parse_constant=refuse)


def painted_wall(width: int, height: int, seed: int = 0) -> np.ndarray:
    """A wall painted with shapes, strokes and letters of many colours on a textured ground:
    every stretch of it unlike the others, as a street's facades are."""
    rng = np.random.default_rng(seed)
    noise = rng.normal(0, 1, (height // 8, width // 8, 3)).astype(np.float32)
    wall = cv2.resize(noise, (width, height), interpolation=cv2.INTER_CUBIC)
    wall = np.clip(110 + 40 * wall, 0, 255).astype(np.uint8)
    for _ in range(width // 6):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        kind = rng.integers(4)
        if kind == 0:
            cv2.circle(wall, (x, y), int(rng.integers(4, 30)), colour, -1)
        elif kind == 1:
            cv2.rectangle(wall, (x, y), (x + int(rng.integers(6, 50)),
                                         y + int(rng.integers(6, 50))), colour, -1)
        elif kind == 2:
            cv2.line(wall, (x, y), (x + int(rng.integers(-60, 60)),
                                    y + int(rng.integers(-60, 60))), colour, 3)
        else:
            cv2.putText(wall, chr(65 + int(rng.integers(26))), (x, y),
                        cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.6, 1.8)), colour, 2)
    return wall


def make_walk(folder: Path, frames=range(FRAMES), size=(320, 240)) -> list[Path]:
    """Frames ``frame_NNN.png`` of a camera sliding along the painted wall."""
    w, h = size
    wall = painted_wall(w + STEP * FRAMES, h)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in frames:
        path = folder / f"frame_{i:03d}.png"
        cv2.imwrite(str(path), wall[:, i * STEP:i * STEP + w])
        paths.append(path)
    return paths


def _args(images: Path, out: Path, *extra: str) -> list[str]:
    return ["build", "--images", str(images), "--sequence", "--photos", "16",
            "--check-photos", "10", "--workers", "0", "-o", str(out), *extra]


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    root = tmp_path_factory.mktemp("walk")
    make_walk(root / "frames", [i for i in range(FRAMES) if i not in HELD_OUT])
    held = make_walk(root / "held_out", HELD_OUT)
    return root, held


@pytest.fixture(scope="module")
def built(walk):
    """The sequence built once (the kill test rebuilds it in place, to the same bytes)."""
    root, _ = walk
    out = root / "build"
    assert main(_args(root / "frames", out)) == 0
    return out


def test_a_sequence_builds_into_a_model_that_places_its_held_out_frames(walk, built, capsys):
    from perloc.pipeline.steps import summary_text

    _, held = walk
    out = built
    record = json.loads((out / BUILD_RECORD).read_text())
    printed = summary_text(record, out)
    assert [s["step"] for s in record["steps"]] == ["positions", "features", "encode",
                                                    "train", "confidence", "check"]
    # each step's peak memory, its Dask workers' included (a Python process alone is 50 MB)
    assert all(s["peak_rss_mb"] > 50 for s in record["steps"]), record["steps"]
    assert "peak RSS" in printed
    scale = record["scale"]
    # frames 1 apart; right within 2 of them and negatives beyond 10, from the spacing
    assert scale["units"] == "frames" and scale["spacing"] == 1 and scale["right"] == 2
    assert scale["sources"]["right"] == "spacing"
    assert scale["sources"]["negative_radius"].startswith("10 spacings")
    assert record["positions"] == {"source": "sequence", "images": FRAMES - len(HELD_OUT)}
    assert record["encoding"] == "densevlad4096"
    sizes = record["sizes"]  # the features and the dense grids are files, not folders
    assert 0 < sizes["features"] < sizes["dataset"] and 0 < sizes["dense_grids"] < sizes["dataset"]
    check = record["check"]
    assert check["photos"] == 10 and check["units"] == "frames" and 0 <= check["ece"] <= 1
    assert "right within 2 frames" in printed and f"perloc serve {out / record['model']}" \
        in printed
    assert (out / BUILD_PAGE).read_text().count("<table>") == 3

    model = out / record["model"]
    capsys.readouterr()
    assert main(["localize", str(model), *map(str, held), "--json"]) == 0
    answers = _strict(capsys.readouterr().out)
    right = 0
    for photo, a in zip(held, answers, strict=True):
        assert a["units"] == "frames" and a["lat"] is None
        if a["x"] is not None:
            right += abs(a["x"] - int(photo.stem[-3:])) <= 2
    # the held-out frames lie between two built ones, a frame from each: all are placed
    assert right == len(held), answers
    # a fitted map: each answer has a probability, and most of these are given
    assert all(a["probability"] is not None for a in answers)
    assert sum(a["verdict"] == "known" for a in answers) >= len(held) // 2, answers


def test_a_build_from_images_killed_in_every_step_resumes_to_the_same_model(walk, built,
                                                                            tmp_path):
    root, _ = walk
    out = built
    args = _args(root / "frames", out)
    record = json.loads((out / BUILD_RECORD).read_text())
    reference = tmp_path / "reference"
    shutil.copytree(out, reference, symlinks=True)
    shutil.rmtree(out)  # rebuilt in place: the paths recorded agree
    data = out / "dataset"
    model = data / "models" / "densevlad4096"
    steps = [exists(out / ".perloc.lock"), glob(data, "features.h5*"),
             exists(data / "encodings"), exists(model), exists(model / "self_tuning"),
             exists(out / "check")]
    seconds = [max(s["seconds"], 1.0) for s in record["steps"]]
    codes = interrupt(args, [(signal.SIGKILL if i % 2 == 0 else signal.SIGINT, ready, 0.8 * s)
                             for i, (ready, s) in enumerate(zip(steps, seconds, strict=True))],
                      random.Random(36), timeout=600)
    assert codes.count(0) < len(codes), codes
    assert main(args) == 0
    timed = [BUILD_RECORD, BUILD_PAGE, TRAIN_TIMINGS, FEATURES, DENSE_GRIDS]
    assert digest(out, timed) == digest(reference, timed)
    for name in (FEATURES, DENSE_GRIDS):
        assert same_features(data / name, reference / "dataset" / name), name
    assert not leftovers(out)


def test_positions_come_from_exif_utm_names_or_a_csv(tmp_path):
    from tests.localize.test_exif import with_gps

    wall = painted_wall(400, 120)
    phone = tmp_path / "phone"
    phone.mkdir()
    for i in range(3):
        with_gps(wall[:, i * 60:i * 60 + 160], phone / f"IMG_{i}.jpg", 50.0870 + i * 1e-4,
                 14.4210)
    rows, source = folder_positions(phone)
    assert source == "exif" and [r["file"] for r in rows] == ["IMG_0.jpg", "IMG_1.jpg",
                                                               "IMG_2.jpg"]
    # 1e-4 degrees of latitude is about 11 m north
    assert 10.5 < rows[1]["y"] - rows[0]["y"] < 11.7 and rows[0]["lat"].startswith("50.087")
    cv2.imwrite(str(phone / "screenshot.png"), wall[:, :100])  # one without a position
    with pytest.raises(BenchmarkFormatError, match="screenshot.png: no EXIF GPS"):
        folder_positions(phone, "exif")
    with pytest.raises(BenchmarkFormatError, match="give --positions CSV, or --sequence"):
        folder_positions(phone)
    vpr = tmp_path / "vpr"
    vpr.mkdir()
    name = "@0553393.12@5545183.32@17@T@40.4418@-79.9441@pano1@@90@@@@2011@@.jpg"
    cv2.imwrite(str(vpr / name), wall[:, :160])
    rows, source = folder_positions(vpr)
    assert source == "utm-names" and rows[0]["x"] == pytest.approx(553393.12)
    table = tmp_path / "positions.csv"
    table.write_text("file,x,y\nIMG_0.jpg,0,0\nIMG_1.jpg,5,0\n")
    with pytest.raises(BenchmarkFormatError, match="IMG_2.jpg: in .* but not in"):
        folder_positions(phone, csv_file=table)


def test_a_build_from_images_refuses_bad_input_in_one_line(walk, tmp_path, capsys):
    root, _ = walk
    cases = [
        (["--images", str(tmp_path / "none")], "not a folder"),
        (["--images", str(root / "frames"), "--circle", "50.08,14.42,50"], "not both"),
        (["--images", str(root / "frames"), "--positions", str(tmp_path / "p.csv")],
         "no such file"),
        (["--images", str(root / "frames")], "give --positions CSV, or --sequence"),
        (["--images", str(root / "frames"), "--sequence", "--right", "-1"], "positive"),
        (["--circle", "50.08,14.42,50", "--sequence"], "give --images DIR"),
    ]
    for extra, message in cases:
        assert main(["build", *extra, "-o", str(tmp_path / "b")]) == 2, extra
        err = capsys.readouterr().err.strip()
        assert err.startswith("perloc: error: ") and message in err and "\n" not in err, err


@pytest.mark.shared
def test_real_day_frames_build_into_a_model_that_places_night_photos(shared, tmp_path,
                                                                    capsys):
    """40 of Gardens Point's day_right frames (000-039) built with their positions as a CSV
    of frame numbers; night photos of the same stretch placed within 2 frames."""
    walk = shared / "data" / "gardens_point_walking"
    images = tmp_path / "day"
    images.mkdir()
    lines = ["file,x,y"]
    for i in range(40):
        (images / f"Image{i:03d}.jpg").symlink_to(walk / "day_right" / f"Image{i:03d}.jpg")
        lines.append(f"Image{i:03d}.jpg,{i},0")
    (tmp_path / "positions.csv").write_text("\n".join(lines) + "\n")
    night = tmp_path / "night.csv"
    night.write_text("file,x,y\n" + "".join(
        f"{walk / 'night_right' / f'Image{i:03d}.jpg'},{i},0\n" for i in range(3, 38, 4)))
    out = tmp_path / "build"
    assert main(["build", "--images", str(images), "--positions",
                 str(tmp_path / "positions.csv"), "--queries", str(night), "--photos", "20",
                 "--check-photos", "10", "-o", str(out)]) == 0
    record = json.loads((out / BUILD_RECORD).read_text())
    assert record["positions"]["source"] == "csv" and record["scale"]["units"] == "frames"
    queries = record["check"]["queries"]
    assert queries["photos"] == 9
    # 2026-12-24: 7 of 9 night photos right with the dense default
    assert queries["right"] >= 0.6, queries
    assert "queries: 9 labelled query photos" in capsys.readouterr().out
