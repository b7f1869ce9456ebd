"""Street lines under the score maps: the synthetic city's GeoJSON, read back in UTM."""

from __future__ import annotations

import json

import numpy as np
import pytest

from perloc.evaluate.streets import StreetsError, default_streets, read_streets
from perloc.learn.database import load_database


def _distance_to_segments(points: np.ndarray, lines: list[np.ndarray]) -> np.ndarray:
    best = np.full(len(points), np.inf)
    for line in lines:
        for a, b in zip(line[:-1], line[1:], strict=True):
            t = np.clip(((points - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
            best = np.minimum(best, np.linalg.norm(points - (a + t[:, None] * (b - a)), axis=1))
    return best


def test_city_streets_lie_under_the_crawled_images(city_dataset):
    path = default_streets(city_dataset.parent / "city" / "queries.csv")
    assert path is not None
    lines = read_streets(path)
    assert len(lines) == 7  # 2 x 1 blocks: 3 north-south and 4 east-west segments
    db = load_database(city_dataset / "encodings" / "fv128")
    # panoramas are captured along the centre lines, a few metres of GPS noise aside
    assert _distance_to_segments(db.positions, lines).max() < 6.0


def test_multilinestrings_and_bad_files(tmp_path):
    path = tmp_path / "s.geojson"
    path.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "geometry": {"type": "MultiLineString", "coordinates": [
            [[14.42, 50.08], [14.421, 50.08]], [[14.42, 50.08], [14.42, 50.081]]]}},
        {"type": "Feature", "geometry": {"type": "Point", "coordinates": [14.42, 50.08]}}]}))
    lines = read_streets(path)
    assert len(lines) == 2
    east = lines[0][1] - lines[0][0]
    assert 60 < east[0] < 80 and abs(east[1]) < 2  # 0.001 deg of longitude at 50 N: ~71 m
    path.write_text("{not json")
    with pytest.raises(StreetsError, match="not a GeoJSON file"):
        read_streets(path)
    with pytest.raises(StreetsError, match="cannot read"):
        read_streets(tmp_path / "missing.geojson")
