"""A rough position of a photo (a phone's GPS fix) that localization keeps its answer
within: given as ``LAT,LNG,RADIUS_M`` or read from the photo's EXIF."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perloc.errors import ConfigError
from perloc.geo.exif import read_gps
from perloc.geo.naming import from_utm, to_utm

# a phone's EXIF GPS fix as a prior: its stated horizontal error is about one sigma, and in
# streets between buildings the error is often several times that; without a stated error,
# 50 m covers most urban fixes
EXIF_PRIOR_SIGMAS = 3.0
EXIF_PRIOR_MIN = 20.0
EXIF_PRIOR_DEFAULT = 50.0


def exif_radius(accuracy: float | None) -> float:
    """The prior's radius (metres) for a fix of stated ``accuracy`` (None: not stated)."""
    if accuracy is None:
        return EXIF_PRIOR_DEFAULT
    return max(EXIF_PRIOR_SIGMAS * accuracy, EXIF_PRIOR_MIN)


@dataclass(frozen=True)
class Prior:
    """A rough position of the photo: lat, lng and a radius in metres within which the
    photo was taken."""

    lat: float
    lng: float
    radius: float

    def __post_init__(self) -> None:
        if not (-90 <= self.lat <= 90 and -180 <= self.lng <= 180):
            raise ConfigError("near", f"{self.lat},{self.lng}", "not a latitude, longitude")
        if not self.radius > 0:
            raise ConfigError("near", self.radius, "the radius must be positive metres")

    @classmethod
    def parse(cls, text: str) -> Prior:
        try:
            lat, lng, radius = (float(v) for v in text.split(","))
        except ValueError:
            raise ConfigError("near", text, "must be LAT,LNG,RADIUS_M") from None
        return cls(lat, lng, radius)

    @classmethod
    def from_exif(cls, photo, accuracy: float | None = None) -> Prior | None:
        """The photo's own EXIF GPS fix as a prior, its radius by :func:`exif_radius` of
        the accuracy given or else the one the phone wrote; None without a fix."""
        fix = read_gps(photo)
        if fix is None:
            return None
        return cls(fix.lat, fix.lng, exif_radius(accuracy if accuracy is not None
                                                 else fix.accuracy))

    def describe(self) -> str:
        return f"with a position prior of {self.radius:g} m"

    @classmethod
    def around(cls, lat: float, lng: float, sigma: float, radius: float,
               rng: np.random.Generator) -> Prior:
        """A GPS fix drawn around a true position (2-D Gaussian error of ``sigma`` metres
        on each axis), with a prior of ``radius`` metres around the fix."""
        utm = to_utm(lat, lng)
        de, dn = rng.normal(0.0, sigma, 2)
        flat, flng = from_utm(utm.easting + de, utm.northing + dn, utm.zone, lat < 0)
        return cls(flat, flng, radius)

    def offset(self, east: np.ndarray, north: np.ndarray) -> np.ndarray:
        """Metres from the prior's position to UTM positions (in its zone)."""
        utm = to_utm(self.lat, self.lng)
        return np.hypot(np.asarray(east) - utm.easting, np.asarray(north) - utm.northing)

    def outside(self, positions: np.ndarray) -> np.ndarray:
        """Indices of the (N, 2) UTM ``positions`` farther than the radius."""
        return np.flatnonzero(~(self.offset(positions[:, 0], positions[:, 1]) <= self.radius))
