"""A photo's EXIF GPS fix (perloc.geo.exif) and the prior made of it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from perloc.geo.exif import read_gps
from perloc.geo.prior import EXIF_PRIOR_DEFAULT, Prior


def _dms(value: float) -> tuple:
    value = abs(value)
    d = int(value)
    m = int((value - d) * 60)
    s = (value - d - m / 60) * 3600
    return (d, m, round(s, 4))


def with_gps(source, out: Path, lat: float, lng: float, accuracy: float | None = None
             ) -> Path:
    """A copy of ``source`` with an EXIF GPS fix (and horizontal error) written as a phone
    writes them."""
    img = Image.open(source) if not isinstance(source, np.ndarray) else Image.fromarray(source)
    exif = Image.Exif()
    gps = {1: "N" if lat >= 0 else "S", 2: _dms(lat), 3: "E" if lng >= 0 else "W",
           4: _dms(lng)}
    if accuracy is not None:
        gps[31] = accuracy
    exif[0x8825] = gps
    img.convert("RGB").save(out, exif=exif, quality=92)
    return out


def test_gps_fix_and_accuracy_are_read_back(tmp_path):
    pixels = np.full((48, 64, 3), 128, np.uint8)
    photo = with_gps(pixels, tmp_path / "a.jpg", -33.8688, 151.2093, 7.5)
    fix = read_gps(photo)
    assert abs(fix.lat + 33.8688) < 1e-5 and abs(fix.lng - 151.2093) < 1e-5
    assert fix.accuracy == 7.5
    assert read_gps(photo.read_bytes()) == fix
    prior = Prior.from_exif(photo)
    assert prior.radius == 22.5  # three times the stated error
    # no stated error: the default; no fix, no image: no prior
    bare = with_gps(pixels, tmp_path / "b.jpg", 50.087, 14.42)
    assert Prior.from_exif(bare).radius == EXIF_PRIOR_DEFAULT
    Image.fromarray(pixels).save(tmp_path / "c.jpg")
    assert read_gps(tmp_path / "c.jpg") is None and Prior.from_exif(tmp_path / "c.jpg") is None
    (tmp_path / "d.jpg").write_bytes(b"not an image")
    assert read_gps(tmp_path / "d.jpg") is None
