"""A photo's GPS fix from its EXIF: position and, where the phone wrote it, its horizontal
accuracy (GPSHPositioningError, metres)."""

from __future__ import annotations

import io
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

from PIL import Image, UnidentifiedImageError

GPS_IFD = 0x8825
LAT_REF, LAT, LNG_REF, LNG, H_ERROR = 1, 2, 3, 4, 31


@dataclass(frozen=True)
class GpsFix:
    lat: float
    lng: float
    accuracy: float | None  # metres, None when the photo does not say


def _number(value) -> float:
    if isinstance(value, tuple) and len(value) == 2:  # an EXIF rational as a pair
        return float(Fraction(int(value[0]), int(value[1])))
    return float(value)


def degrees(values, ref) -> float:
    """Degrees from EXIF's (degrees, minutes, seconds) and its N/S/E/W reference."""
    d, m, s = (_number(v) for v in values)
    return (-1 if ref in ("S", "W", b"S", b"W") else 1) * (d + m / 60 + s / 3600)


def read_gps(photo: str | Path | bytes) -> GpsFix | None:
    """The EXIF GPS fix of a photo (a path or its bytes); None without one or when it is
    not degrees of a latitude and longitude."""
    try:
        source = io.BytesIO(photo) if isinstance(photo, bytes) else photo
        with Image.open(source) as img:
            gps = img.getexif().get_ifd(GPS_IFD)
    except (OSError, UnidentifiedImageError, ValueError):
        return None
    if not gps or LAT not in gps or LNG not in gps:
        return None
    try:
        lat = degrees(gps[LAT], gps.get(LAT_REF, "N"))
        lng = degrees(gps[LNG], gps.get(LNG_REF, "E"))
        accuracy = _number(gps[H_ERROR]) if H_ERROR in gps else None
    except (TypeError, ValueError, ZeroDivisionError, IndexError):
        return None
    if not (-90 <= lat <= 90 and -180 <= lng <= 180):
        return None
    if accuracy is not None and not accuracy > 0:
        accuracy = None
    return GpsFix(lat, lng, accuracy)
