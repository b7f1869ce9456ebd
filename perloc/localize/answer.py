"""An answer of ``perloc localize``: where, which way, how sure, and what it rests on."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from perloc.localize.confidence import Evidence

UNKNOWN, KNOWN = "unknown", "known"


@dataclass
class Support:
    """One shortlisted view and what verified it."""

    image: str
    retrieval_rank: int  # 1-based, in the shortlist
    score: float  # calibrated retrieval score
    matches: int  # tentative matches
    inliers: int  # geometrically verified matches
    lat: float  # NaN (null in JSON) in a world without geography
    lng: float
    x: float = float("nan")  # the view's position in the world's units
    y: float = float("nan")


@dataclass
class Localization:
    """The answer for one photo: a position and heading with a probability, or unknown."""

    photo: str
    verdict: str  # "known" or "unknown"
    reason: str  # why unknown, or how the position was found
    lat: float | None = None
    lng: float | None = None
    heading: float | None = None  # degrees clockwise from north
    pitch: float | None = None
    error_radius: float | None = None  # in ``units``
    probability: float | None = None  # P(within correct_radius); None without a map
    position_source: str = "none"  # "pose", "view" or "none"
    best_view: str | None = None
    focal: float | None = None  # pixels, estimated or given
    east: float | None = None  # the database positions' coordinates: UTM metres, or the
    north: float | None = None  # world's own (``units``)
    units: str = "m"  # of east, north and error_radius: "m", or a world's own ("frames")
    evidence: Evidence | None = None  # None: nothing was verified or shortlisted
    supports: list[Support] = field(default_factory=list)  # verified views, best first
    ranking: list[int] = field(default_factory=list)  # database indices after verification
    shortlist: list[int] = field(default_factory=list)  # database indices before
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage
    # the best view's inlier matches (query and database pixels), to draw them
    inlier_query_xy: list = field(default_factory=list)
    inlier_database_xy: list = field(default_factory=list)

    def to_json(self) -> dict:
        """The answer as strict JSON: what is not known (a heading without depth, lat/lng
        of a world without geography) is null, never NaN, which JSON does not have
        (``JSON.parse``, ``jq`` and strict parsers refuse it). ``x``, ``y`` are the
        database positions' coordinates (UTM metres, or the world's own units: metres,
        frames), ``units`` says which; ``error_radius`` is in the same units."""
        d = asdict(self)
        for internal in ("ranking", "shortlist", "east", "north", "inlier_query_xy",
                         "inlier_database_xy"):
            d.pop(internal)
        d["x"], d["y"] = self.east, self.north
        return _finite_or_null(d)

    def line(self) -> str:
        """One line: position, heading, radius, probability, verdict, best view."""
        p = "-" if self.probability is None else f"{self.probability:.3f}"
        if self.east is None:
            return f"{self.photo}  {self.verdict}  p={p}  ({self.reason})"
        unit = _UNIT_SYMBOL.get(self.units, f" {self.units}")
        where = (f"{self.lat:.7f},{self.lng:.7f}" if _finite(self.lat) and _finite(self.lng)
                 else f"x={self.east:g},y={self.north:g} {self.units}")
        heading = f"heading {self.heading:.1f}" if _finite(self.heading) else "heading -"
        return (f"{self.photo}  {where}  {heading}  ±{self.error_radius:.1f}{unit}  p={p}  "
                f"{self.verdict}  {self.best_view}"
                + ("" if self.verdict == KNOWN else f"  ({self.reason})"))


_UNIT_SYMBOL = {"m": " m"}


def _finite(v: float | None) -> bool:
    return v is not None and bool(np.isfinite(v))


def _finite_or_null(value):
    """``value`` with every non-finite float (NaN, inf) made None, in dicts and lists."""
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_null(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def angle_difference(a: float, b: float) -> float:
    """The absolute difference of two compass angles, degrees in [0, 180]."""
    return abs((a - b + 180.0) % 360.0 - 180.0)
