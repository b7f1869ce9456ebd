"""From verified views to one answer: the views grouped into places, the best place by
the pose its views' matches pool into, where the photo was taken and how uncertain that
is, and how the shortlist gathers around it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perloc.localize.config import LocalizeConfig
from perloc.localize.geometry import DatasetGeometry
from perloc.localize.pose import Pose, PoseConfig, estimate_pose
from perloc.localize.verification import Candidate

MIN_SIGMA = {"pose": 0.05, "view": 1.0}  # metres: below, the sigma is not to be believed


@dataclass(frozen=True)
class Fix:
    """An answer's position (UTM metres, or the world's units), direction and their
    source."""

    east: float
    north: float
    heading: float
    pitch: float
    focal: float | None
    source: str  # "pose" or "view"


def group_places(verified: list[Candidate], positions: np.ndarray,
                 radius: float) -> list[list[Candidate]]:
    """The verified views grouped around the best-verified view not yet grouped."""
    places: list[list[Candidate]] = []
    for c in verified:
        for place in places:
            if np.hypot(*(positions[c.index] - positions[place[0].index])) <= radius:
                place.append(c)
                break
        else:
            places.append([c])
    return places


def place_pose(group: list[Candidate], size: tuple[int, int], cfg: PoseConfig) -> Pose | None:
    """One pose from the verified matches of a place's views (None without depth)."""
    if group[0].world is None:
        return None
    keep = [c.inliers & np.isfinite(c.world).all(axis=1) for c in group]
    qxy = np.concatenate([c.query_xy[k] for c, k in zip(group, keep, strict=True)])
    world = np.concatenate([c.world[k] for c, k in zip(group, keep, strict=True)])
    return estimate_pose(qxy, world, *size, cfg)


def best_place(places: list[list[Candidate]], size: tuple[int, int], cfg: LocalizeConfig
               ) -> tuple[list[Candidate], Pose | None, int]:
    """The best few places each get a pooled pose; the one with most pose inliers wins
    (then most view inliers). That place, its pose, and the runner-up's pose inliers."""
    scored = []
    for place in places[: cfg.places]:
        pose = place_pose(place[: cfg.pooled_views], size, cfg.pose)
        support = pose.n_inliers if pose is not None else 0
        scored.append((support, sum(c.n_inliers for c in place), place, pose))
    scored.sort(key=lambda t: (-t[0], -t[1]))
    _, _, place, pose = scored[0]
    return place, pose, (scored[1][0] if len(scored) > 1 else 0)


def position_of(best: Candidate, pose: Pose | None, origin: tuple[float, float, float],
                positions: np.ndarray, geometry: DatasetGeometry | None,
                place_radius: float) -> Fix:
    """Where the photo was taken and which way it faced: the pose, unless there is none
    or it lies far from the views that support it (a wrong solution); else the best
    view's own position and direction."""
    east, north = (float(v) for v in positions[best.index])
    placement = geometry.placement(best.name) if geometry is not None else None
    view = Fix(east, north, placement.view.yaw if placement is not None else float("nan"),
               placement.view.pitch if placement is not None else float("nan"), None, "view")
    if pose is None:
        return view
    c = pose.centre
    if np.hypot(c[0] + origin[0] - east, c[1] + origin[1] - north) > 2 * place_radius:
        return view
    return Fix(float(c[0] + origin[0]), float(c[1] + origin[1]), pose.heading, pose.pitch,
               pose.focal, "pose")


def position_sigma(fix: Fix, pose: Pose | None, group_positions: np.ndarray) -> float:
    """How uncertain the answer's position is: a pose's refined covariance (its least
    certain ground direction), or for a view's position the spread of the place's verified
    views around it; at least ``MIN_SIGMA`` of the source."""
    if fix.source == "pose" and pose is not None and pose.position_sigma is not None:
        return max(pose.position_sigma, MIN_SIGMA["pose"])
    d = np.hypot(*(group_positions - np.array([fix.east, fix.north])).T)
    return max(float(np.sqrt(np.mean(d ** 2))), MIN_SIGMA["view"])


def shortlist_spread(top: np.ndarray, centre: np.ndarray, radius: float) -> dict[str, float]:
    """How the top-10 shortlist's positions gather around ``centre`` (SUE-like spatial
    evidence): the share within ``radius`` and their median distance."""
    d = np.hypot(*(top[:10] - centre).T)
    return {"shortlist_agreement": float(np.mean(d <= radius)),
            "shortlist_spread": float(np.median(d))}
