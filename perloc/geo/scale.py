"""A world's units and the distances that depend on them.

A street-level dataset is geographic: positions in UTM metres, an answer right within
20 m (the thesis' threshold) and views within 25 m one place. A person's own frames (a
robot's or a dashcam's sequence numbered by frame, a campus walk in local metres) have
no geography and their own spacing: 20 "metres" there is 20 frames, ten times the
usual "right within 2 frames" (Gardens Point, Nordland). Such a world's distances come
from the spacing of its positions instead, each a stated multiple of it, unless given.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

# a geographic world (UTM metres): the thesis' 20 m, and a place as wide as a crossing
STREET_RIGHT = 20.0
STREET_PLACE = 25.0
# a world without geography: right within 2 spacings (the sequence protocols' 2 frames),
# one place within as much (a place wider than what is right merges neighbours that are
# wrong answers, which on a walk of 200 frames pools 50 frames into one "place")
RIGHT_SPACINGS = 2.0
PLACE_SPACINGS = 2.0
# hard negatives of such a world: images farther than 10 spacings (Gardens Point's
# protocol, "farther than 10 frames"; 5 times what is right, as the streets' 40 m is twice)
NEGATIVE_SPACINGS = 10.0


@dataclass(frozen=True)
class WorldScale:
    """The units of a world's positions and its distances in them."""

    units: str  # "m" (geographic: UTM metres), "frames", or "units" (local x/y)
    right: float  # an answer this close to the truth is right
    place: float  # verified views this close to the best one are one place
    spacing: float | None = None  # median distance of a position to its nearest other
    source: str = "street"  # "street" (geographic defaults) or "spacing"

    @property
    def geographic(self) -> bool:
        return self.source == "street"

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def street(cls) -> WorldScale:
        return cls("m", STREET_RIGHT, STREET_PLACE)

    @classmethod
    def of(cls, positions: np.ndarray, geographic: bool) -> WorldScale:
        """The scale of a world whose database lies at ``positions`` (N, 2): the street
        defaults for a geographic one, else multiples of its positions' spacing (frames
        when they are whole numbers along one axis, as a sequence's are)."""
        if geographic:
            return cls.street()
        xy = np.asarray(positions, np.float64)
        spacing = median_spacing(xy)
        frames = bool(len(xy)) and bool(np.all(xy[:, 1] == 0)) and bool(
            np.all(xy[:, 0] == np.round(xy[:, 0])))
        return cls("frames" if frames else "units", RIGHT_SPACINGS * spacing,
                   PLACE_SPACINGS * spacing, spacing, "spacing")


def median_spacing(xy: np.ndarray) -> float:
    """The median distance from a position to its nearest other one (1.0 for fewer than
    two distinct positions: a world of one place has no spacing to read)."""
    unique = np.unique(np.asarray(xy, np.float64), axis=0)
    if len(unique) < 2:
        return 1.0
    from scipy.spatial import cKDTree

    d, _ = cKDTree(unique).query(unique, k=2)
    return float(np.median(d[:, 1]))
