from __future__ import annotations

import csv

import numpy as np
import pytest

from perloc.cli import main
from perloc.collect.local import read_position, write_gpano_jpeg
from perloc.sim.render import render_panorama
from perloc.sim.street import street_scene


@pytest.fixture(scope="module")
def panoramas(tmp_path_factory):
    """Four camera panoramas: two places, each captured in two months; and one broken file."""
    folder = tmp_path_factory.mktemp("camera")
    scene = street_scene(seed=5)
    spots = [(0.0, -20.0, "2024-05"), (0.0, 20.0, "2024-05"), (0.8, -19.5, "2025-01"),
             (-0.5, 20.4, "2025-01")]
    lat0, lng0 = 48.8566, 2.3522
    for k, (x, y, date) in enumerate(spots):
        image, _ = render_panorama(scene, (x, y, 2.0), 10.0 * k, 512, 256)
        lat = lat0 + y / 111_195.0
        lng = lng0 + x / (111_195.0 * np.cos(np.radians(lat0)))
        write_gpano_jpeg(folder / f"pano_{k}.jpg", image, lat, lng, 10.0 * k, date)
    (folder / "broken.jpg").write_bytes(b"not a jpeg")
    return folder


def test_positions_headings_and_dates_come_from_exif_and_xmp(panoramas):
    pano = read_position(panoramas / "pano_1.jpg")
    assert pano.lat == pytest.approx(48.8566 + 20 / 111_195.0, abs=1e-7)
    assert pano.heading == pytest.approx(10.0) and (pano.year, pano.month) == (2024, 5)


def test_from_folder_builds_the_dataset_with_temporal_groups(panoramas, tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(["collect", "--from-folder", str(panoramas), "--yaws", "4", "--pitches", "0",
                 "--size", "64x48", "-o", str(out)]) == 0
    summary = capsys.readouterr().out
    assert "4 panoramas" in summary and "1 skipped" in summary and "broken.jpg" in summary
    with open(out / "panoramas.csv") as f:
        rows = {r["pano_id"]: r for r in csv.DictReader(f)}
    assert len(rows) == 4
    for row in rows.values():
        # each panorama has exactly one temporal neighbour: the same place in the other month
        (other,) = row["history"].split()
        assert rows[other]["date"] != row["date"]
        assert abs(float(rows[other]["lat"]) - float(row["lat"])) < 2e-5
    assert len(list((out / "views").glob("@*.jpg"))) == 16


def test_from_folder_with_a_positions_csv(panoramas, tmp_path):
    positions = tmp_path / "positions.csv"
    positions.write_text("file,lat,lng,heading,date\npano_0.jpg,1.0,2.0,90,2020-01\n")
    out = tmp_path / "ds"
    assert main(["collect", "--from-folder", str(panoramas), "--positions", str(positions),
                 "--no-views", "-o", str(out)]) == 0
    with open(out / "panoramas.csv") as f:
        (row,) = list(csv.DictReader(f))
    assert row["lat"].startswith("1.0") and row["date"] == "2020-01"


def test_from_folder_errors(tmp_path, capsys):
    assert main(["collect", "--from-folder", str(tmp_path / "none"), "-o", str(tmp_path)]) == 2
    assert "not a folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["collect", "--from-folder", str(tmp_path / "empty"), "-o", str(tmp_path)]) == 2
    assert "no panorama images" in capsys.readouterr().err
