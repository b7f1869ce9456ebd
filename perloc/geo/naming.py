"""UTM coordinates and the file-name convention of place-recognition datasets.

``@UTM_east@UTM_north@UTM_zone_number@UTM_zone_letter@lat@lon@pano_id@tile_num
@heading@pitch@roll@height@timestamp@note@.jpg``, as read by the standard
evaluation tools (Pittsburgh, Tokyo 24/7, the VPR dataset downloaders):
eastings and northings with two decimals zero-padded to width 10, latitude to
width 9 and longitude to width 10 with five decimals, heading and pitch as
integer degrees (three digits), timestamp as capture year and month.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

from pyproj import Transformer

_LETTERS = "CDEFGHJKLMNPQRSTUVWXX"


@dataclass(frozen=True)
class UTM:
    easting: float
    northing: float
    zone: int
    letter: str


def utm_zone(lat: float, lng: float) -> tuple[int, str]:
    """UTM zone number (with the Norway and Svalbard exceptions) and latitude band letter."""
    zone = int((lng + 180) // 6) + 1
    zone = min(zone, 60)
    if 56 <= lat < 64 and 3 <= lng < 12:
        zone = 32
    if 72 <= lat < 84 and lng >= 0:
        for limit, z in ((9, 31), (21, 33), (33, 35), (42, 37)):
            if lng < limit:
                zone = z
                break
    letter = _LETTERS[int((max(-80.0, min(lat, 83.999)) + 80) // 8)]
    return zone, letter


@lru_cache(maxsize=64)
def _transformer(zone: int, south: bool):
    crs = f"+proj=utm +zone={zone} {'+south ' if south else ''}+ellps=WGS84 +units=m"
    return Transformer.from_crs("EPSG:4326", crs, always_xy=True)


def to_utm(lat: float, lng: float) -> UTM:
    """UTM of a position; ValueError when it is not a latitude,longitude."""
    if not (-90 <= lat <= 90 and -180 <= lng <= 180):
        raise ValueError(f"{lat},{lng}: not a latitude,longitude")
    zone, letter = utm_zone(lat, lng)
    east, north = _transformer(zone, lat < 0).transform(lng, lat)
    return UTM(float(east), float(north), zone, letter)


def from_utm(east: float, north: float, zone: int, south: bool) -> tuple[float, float]:
    """(lat, lng) of UTM metres in ``zone`` (of the southern hemisphere when ``south``)."""
    lng, lat = _transformer(zone, south).transform(east, north, direction="INVERSE")
    return float(lat), float(lng)


def _coord(value: float, left: int, right: int) -> str:
    """``left`` integer digits (the sign counts as one), ``right`` decimals."""
    return f"{float(value):0={left + right + 1}.{right}f}"


def view_file_name(lat: float, lng: float, pano_id: str, tile_num: int,
                   heading: float | None, pitch: float | None, roll: float | None = None,
                   height: float | None = None, timestamp: str = "", note: str = "",
                   extension: str = ".jpg") -> str:
    utm = to_utm(lat, lng)

    def deg(v: float | None) -> str:
        return "" if v is None else f"{int(round(v)):03d}"

    return (f"@{_coord(utm.easting, 7, 2)}@{_coord(utm.northing, 7, 2)}@{utm.zone:02d}"
            f"@{utm.letter}@{_coord(lat, 3, 5)}@{_coord(lng, 4, 5)}@{pano_id}@{tile_num:02d}"
            f"@{deg(None if heading is None else heading % 360.0)}@{deg(pitch)}@{deg(roll)}"
            f"@{'' if height is None else f'{height:.2f}'}@{timestamp}@{note}@{extension}")


def parse_file_name(name: str) -> dict:
    """The fields of a file name in the convention above (strings, empty where absent)."""
    fields = ["utm_east", "utm_north", "utm_zone", "utm_letter", "lat", "lng", "pano_id",
              "tile_num", "heading", "pitch", "roll", "height", "timestamp", "note"]
    parts = name.split("@")
    if len(parts) < len(fields) + 2:
        raise ValueError(f"{name!r}: not an @UTM@... file name")
    return dict(zip(fields, parts[1:len(fields) + 1], strict=True))
