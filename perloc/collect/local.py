"""The local provider: a dataset from a folder of your own equirectangular panoramas.

Positions and headings come from the images (EXIF GPS; XMP GPano
``PoseHeadingDegrees``, else EXIF ``GPSImgDirection``; capture date from EXIF
``DateTimeOriginal`` or GPano's first-photo date) or from a CSV with columns
``file,lat,lng,heading[,date]``. No links are needed: positions define the
places, and panoramas of different capture months within ``same_place``
metres of each other become each other's temporal neighbours.
"""

from __future__ import annotations

import base64
import csv
import hashlib
import io
import math
import re
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from perloc.collect.area import haversine
from perloc.collect.dataset import ViewConfig, metadata_record, save_panorama, write_tables
from perloc.collect.panorama import check_equirectangular
from perloc.collect.streetview import HistoricalPano, PanoMetadata
from perloc.errors import PerlocError
from perloc.locks import writing

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
_GPANO_HEADING = re.compile(rb'GPano:PoseHeadingDegrees(?:="|>)\s*(-?[0-9.]+)')
_GPANO_DATE = re.compile(rb'GPano:FirstPhotoDate(?:="|>)\s*(\d{4})-(\d{2})')


class LocalError(PerlocError):
    """A folder of panoramas that cannot be used."""


@dataclass
class LocalPano:
    path: Path
    lat: float
    lng: float
    heading: float
    year: int | None
    month: int | None


def _ratio(value) -> float:
    try:
        return float(value)
    except TypeError:
        return value[0] / value[1]


def _date(year: int, month: int | None) -> tuple[int | None, int | None]:
    """A capture date; EXIF's "0000:00:00" and other impossible dates are no date."""
    if not 1 <= year <= 9999:
        return None, None
    return year, month if month is not None and 1 <= month <= 12 else None


def _checked(pano: LocalPano, where: str) -> LocalPano:
    """``pano`` when its position and heading are finite and a latitude,longitude."""
    if not (-90 <= pano.lat <= 90 and -180 <= pano.lng <= 180):
        raise LocalError(f"{where}: position {pano.lat},{pano.lng} is not a latitude,longitude")
    if not math.isfinite(pano.heading):
        raise LocalError(f"{where}: heading {pano.heading} is not a number of degrees")
    return pano


def read_position(path: Path) -> LocalPano:
    """Position, heading and date from a panorama's EXIF and XMP."""
    data = path.read_bytes()
    try:
        with Image.open(path) as img:
            exif = img.getexif()
            gps = exif.get_ifd(0x8825)
            sub = exif.get_ifd(0x8769)
    except OSError:
        raise LocalError(f"{path}: not a readable image") from None
    if not gps or 2 not in gps or 4 not in gps:
        raise LocalError(f"{path}: no GPS position in EXIF (give --positions CSV)")

    def dms(values, ref) -> float:
        d, m, s = (_ratio(v) for v in values)
        sign = -1 if ref in ("S", "W", b"S", b"W") else 1
        return sign * (d + m / 60 + s / 3600)

    try:
        lat, lng = dms(gps[2], gps.get(1, "N")), dms(gps[4], gps.get(3, "E"))
    except (TypeError, ValueError, ZeroDivisionError, IndexError):
        raise LocalError(f"{path}: EXIF GPS position is not degrees, minutes, seconds") from None
    match = _GPANO_HEADING.search(data)
    if match:
        try:
            heading = float(match.group(1))
        except ValueError:
            raise LocalError(f"{path}: XMP GPano:PoseHeadingDegrees "
                             f"{match.group(1).decode()[:20]!r} is not a number") from None
    elif 17 in gps:
        try:
            heading = _ratio(gps[17])
        except (TypeError, ValueError, ZeroDivisionError, IndexError):
            raise LocalError(f"{path}: EXIF GPSImgDirection is not a number") from None
    else:
        raise LocalError(f"{path}: no heading (XMP GPano:PoseHeadingDegrees or GPSImgDirection)")
    year = month = None
    stamp = sub.get(0x9003) or exif.get(0x0132)
    if isinstance(stamp, str) and re.match(r"\d{4}:\d{2}", stamp, re.ASCII):
        year, month = _date(int(stamp[:4]), int(stamp[5:7]))
    else:
        match = _GPANO_DATE.search(data)
        if match:
            year, month = _date(int(match.group(1)), int(match.group(2)))
    return _checked(LocalPano(path, lat, lng, heading % 360.0, year, month), str(path))


def read_positions_csv(csv_path: Path, folder: Path) -> dict[str, LocalPano]:
    try:
        with open(csv_path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise LocalError(f"{csv_path}: cannot read ({exc.strerror})") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise LocalError(f"{csv_path}: not a CSV text file ({exc})") from None
    out = {}
    for i, row in enumerate(rows, start=2):
        try:
            year = month = None
            if row.get("date"):
                year, month = _date(int(row["date"][:4]), int(row["date"][5:7] or 0) or None)
            pano = LocalPano(folder / row["file"], float(row["lat"]), float(row["lng"]),
                             float(row["heading"]) % 360.0, year, month)
        except (KeyError, ValueError, TypeError):
            raise LocalError(f"{csv_path}, line {i}: need file,lat,lng,heading[,date]") from None
        out[row["file"]] = _checked(pano, f"{csv_path}, line {i}")
    return out


def _pano_id(path: Path) -> str:
    digest = hashlib.sha256(path.read_bytes()).digest()[:16]
    return base64.urlsafe_b64encode(digest).decode()[:22]


def collect_folder(folder: str | Path, out: str | Path, positions: str | Path | None = None,
                   views: ViewConfig | None = None, same_place: float = 10.0) -> str:
    """Build a dataset from a folder of panoramas; return a one-paragraph summary."""
    folder, out = Path(folder), Path(out)
    views = views or ViewConfig()
    if not folder.is_dir():
        raise LocalError(f"{folder}: not a folder")
    files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise LocalError(f"{folder}: no panorama images ({', '.join(IMAGE_SUFFIXES)})")
    table = read_positions_csv(Path(positions), folder) if positions else None
    panos: list[tuple[str, LocalPano]] = []
    skipped: list[str] = []
    for path in files:
        rel = str(path.relative_to(folder))
        try:
            if table is not None:
                if rel not in table:
                    raise LocalError(f"{path}: not in {positions}")
                pano = table[rel]
            else:
                pano = read_position(path)
        except LocalError as exc:
            skipped.append(str(exc))
            continue
        panos.append((_pano_id(path), pano))
    with writing(out, "perloc collect --from-folder"):
        records = []
        plans: dict = {}
        for pano_id, pano in panos:
            history = []
            for other_id, other in panos:
                if (other.year, other.month) == (pano.year, pano.month):
                    continue
                if haversine(pano.lat, pano.lng, other.lat, other.lng) <= same_place:
                    history.append(HistoricalPano(other_id, other.year, other.month,
                                                  other.lat, other.lng))
            # only the nearest panorama of each other date is the same place
            nearest: dict = {}
            for h in history:
                key = (h.year, h.month)
                d = haversine(pano.lat, pano.lng, h.lat, h.lng)
                if key not in nearest or d < nearest[key][0]:
                    nearest[key] = (d, h)
            image = cv2.imread(str(pano.path), cv2.IMREAD_COLOR)
            if image is None:
                skipped.append(f"{pano.path}: not a readable image")
                continue
            try:
                check_equirectangular(image.shape[1], image.shape[0], str(pano.path))
            except PerlocError as exc:
                skipped.append(str(exc))
                continue
            meta = PanoMetadata(pano_id=pano_id, lat=pano.lat, lng=pano.lng, heading=pano.heading,
                                year=pano.year, month=pano.month,
                                image_sizes=[(image.shape[1], image.shape[0])],
                                history=[h for _, h in sorted(nearest.values(),
                                                              key=lambda t: t[1].pano_id)],
                                source=f"local:{pano.path.name}")
            files_written, view_rows = save_panorama(out, meta, image, None, views, plans)
            rec = metadata_record(meta, 0, (image.shape[1], image.shape[0]))
            rec["views"] = view_rows
            records.append((pano_id, rec, files_written))
        if not records:
            raise LocalError(f"{folder}: no usable panorama ({len(skipped)} skipped: "
                             f"{skipped[0] if skipped else ''})")
        write_tables(out, records, {"from_folder": str(folder), "positions": str(positions or "")},
                     {"panoramas": len(records), "skipped": len(skipped)})
        text = f"{out}: {len(records)} panoramas from {folder}, {len(skipped)} skipped"
        for reason in skipped[:5]:
            text += f"\n  skipped {reason}"
        return text


def write_gpano_jpeg(path: Path, image: np.ndarray, lat: float, lng: float, heading: float,
                     date: str | None = None) -> None:
    """Write a JPEG panorama with EXIF GPS and XMP GPano, like a 360 camera does (for tests)."""
    img = Image.fromarray(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
    exif = Image.Exif()


    def to_dms(v: float):
        v = abs(v)
        d = int(v)
        m = int((v - d) * 60)
        s = Fraction(round(((v - d) * 60 - m) * 60 * 10000), 10000)
        return (Fraction(d), Fraction(m), s)

    gps = {1: "N" if lat >= 0 else "S", 2: to_dms(lat), 3: "E" if lng >= 0 else "W",
           4: to_dms(lng)}
    exif[0x8825] = gps
    if date:
        exif[0x0132] = f"{date[:4]}:{date[5:7]}:01 12:00:00"

    buf = io.BytesIO()
    img.save(buf, "JPEG", quality=92, exif=exif)
    data = buf.getvalue()
    xmp = (f'<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/'
           f'02/22-rdf-syntax-ns#"><rdf:Description xmlns:GPano="http://ns.google.com/photos/'
           f'1.0/panorama/" GPano:ProjectionType="equirectangular" '
           f'GPano:PoseHeadingDegrees="{heading:.2f}"/></rdf:RDF></x:xmpmeta>').encode()
    segment = b"http://ns.adobe.com/xap/1.0/\x00" + xmp
    app1 = b"\xff\xe1" + (len(segment) + 2).to_bytes(2, "big") + segment
    path.write_bytes(data[:2] + app1 + data[2:])
