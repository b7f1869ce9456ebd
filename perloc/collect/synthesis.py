"""Virtual views synthesized from a panorama and its plane-based depth model.

Torii et al., "24/7 place recognition by view synthesis" (CVPR 2015, TPAMI 2018,
section 4): the database is densified with perspective views of virtual cameras
placed on a regular grid around the capture track. Each virtual view is rendered
from the nearest real panorama: its pixels' rays are cast against the panorama's
piecewise-planar scene model, and every point found is coloured from the panorama
in the direction it has from the panorama's centre.

The scene model (:class:`~perloc.collect.depth.DepthModel`) is a label grid over
the sphere seen from the panorama's centre and a list of planes. The surface it
describes is piecewise planar: the part of plane ``k`` that lies in the cone of the
grid cells labelled ``k``. A virtual ray meets that surface at the nearest
positive intersection with a plane ``k`` whose point, seen from the panorama's
centre, falls on a cell labelled ``k``; the ray passes through the holes of the
surface (depth discontinuities) to what lies behind them.

Pixels are invalid (NaN depth, black) where the ray meets no plane (sky), where
the nearest surface is a ground plane (a normal within ``ground_angle`` of the
vertical: 24/7 leaves the ground out, whose texture smears under a change of
viewpoint), and where it sees the back of a plane (the virtual camera stands
beyond the plane the panorama saw the front of).

The virtual camera is the panorama's camera moved horizontally by (east, north)
metres, at the same height; its view is a :class:`~perloc.collect.cutouts.View`
with compass yaw, so that a zero offset gives the ordinary cut-out
(:meth:`~perloc.collect.cutouts.CutoutPlan.cut_image` / ``cut_depth``), the
ground's depth left out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from perloc.collect.cutouts import View, default_views, view_rays, view_rotation
from perloc.collect.depth import DepthModel
from perloc.collect.panorama import rays_to_equirect
from perloc.errors import ConfigError, PerlocError

GROUND_ANGLE = 25.0  # degrees: a plane whose normal is this close to vertical is ground


class SynthesisError(PerlocError):
    """A dataset that cannot be synthesized from (no dataset, no depth models, ...)."""


@dataclass(frozen=True)
class SynthesisConfig:
    """Where virtual cameras go and what they see (24/7's settings by default).

    ``grid``: metres between lattice points; ``radius``: how far from the capture
    track; ``yaws`` views per position (every 360 / yaws degrees) at ``pitch``, ``fov``
    and ``size``; a view is kept when at least ``min_valid`` of its pixels are valid;
    ``clearance``: free metres required beyond the virtual camera along the line from
    its panorama (a camera inside a building is no camera); ``depth`` writes each
    synthesized view's depth next to it (float16 ``.npy``)."""

    grid: float = 5.0
    radius: float = 20.0
    yaws: int = 12
    pitch: float = 12.0
    fov: float = 60.0
    size: tuple[int, int] = (640, 480)
    min_valid: float = 0.5
    ground_angle: float = GROUND_ANGLE
    clearance: float = 0.5
    depth: bool = False
    quality: int = 95

    def __post_init__(self) -> None:
        checks = [
            ("grid", self.grid, self.grid > 0 and math.isfinite(self.grid), "must be > 0"),
            ("radius", self.radius, self.radius >= 0 and math.isfinite(self.radius),
             "must be >= 0"),
            ("yaws", self.yaws, isinstance(self.yaws, int) and 1 <= self.yaws <= 360,
             "must be an integer in 1..360"),
            ("pitch", self.pitch, -90 <= self.pitch <= 90, "must be in [-90, 90]"),
            ("fov", self.fov, 0 < self.fov < 180, "must be in (0, 180)"),
            ("size", self.size, len(self.size) == 2 and all(0 < s <= 16384 for s in self.size),
             "sides must be in 1..16384"),
            ("min_valid", self.min_valid, 0 <= self.min_valid <= 1, "must be in [0, 1]"),
            ("ground_angle", self.ground_angle, 0 <= self.ground_angle < 90,
             "must be in [0, 90)"),
            ("clearance", self.clearance, self.clearance >= 0, "must be >= 0"),
            ("quality", self.quality, 1 <= self.quality <= 100, "must be in 1..100"),
        ]
        for field, value, ok, reason in checks:
            if not ok:
                raise ConfigError(field, value, reason)

    def views(self) -> list[View]:
        """The views of one virtual position: ``yaws`` compass yaws from north."""
        return default_views(self.yaws, (self.pitch,), self.fov, tuple(self.size))

    def to_json(self) -> dict:
        d = asdict(self)
        d["size"] = list(self.size)
        return d

    @classmethod
    def from_json(cls, d: dict) -> SynthesisConfig:
        d = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        if "size" in d:
            d["size"] = tuple(d["size"])
        return cls(**d)


def pano_offset(heading: float, offset_east_north_m: Sequence[float]) -> np.ndarray:
    """An (east, north) offset in metres as a point of the panorama frame (x right of the
    heading, y forward, z up; the same height)."""
    h = math.radians(heading)
    de, dn = (float(v) for v in offset_east_north_m)
    return np.array([de * math.cos(h) - dn * math.sin(h), de * math.sin(h) + dn * math.cos(h),
                     0.0])


class PlaneCaster:
    """Exact ray casting against one depth model's piecewise-planar surface.

    Built once per model (the corners of each plane's labelled cells on the plane), then
    :meth:`cast` any rays from any origin in the panorama frame, or :meth:`cast_view` the
    rays of a pinhole view: there each plane is tested only on the pixels its patch can
    cover (the box of its corners' projections), the planes nearest first."""

    FAR = 1e4  # metres: a patch reaching farther is treated as unbounded

    def __init__(self, model: DepthModel) -> None:
        self.model = model
        planes = np.asarray(model.planes, np.float64)
        self.normals = planes[:, :3]
        self.distances = planes[:, 3]
        labels = np.asarray(model.labels)
        gh, gw = labels.shape
        n = len(planes)
        present = np.bincount(labels.ravel(), minlength=n)[:n] > 0
        present[0] = False  # label 0: no plane
        # the planes some cell shows, nearest first (they prune the farther ones)
        shown = np.flatnonzero(present)
        self.planes = shown[np.argsort(np.abs(self.distances[shown]), kind="stable")]
        lam = np.arange(gw + 1) * (2 * np.pi / gw) - np.pi
        phi = np.pi / 2 - np.arange(gh + 1) * (np.pi / gh)
        cos_phi = np.cos(phi)[:, None]
        corners = np.stack([cos_phi * np.sin(lam)[None, :], cos_phi * np.cos(lam)[None, :],
                            np.broadcast_to(np.sin(phi)[:, None], (gh + 1, gw + 1))], -1)
        # per plane: the points of its patch's cell corners, None when it is unbounded
        self.corners: dict[int, np.ndarray | None] = {}
        for k in self.planes:
            cell = labels == k
            touched = np.zeros((gh + 1, gw + 1), bool)
            for a in (0, 1):
                for b in (0, 1):
                    touched[a:gh + a, b:gw + b] |= cell
            dirs = corners[touched]
            dots = dirs @ self.normals[k]
            d = self.distances[k]
            if d <= 0 or dots.min() <= d / self.FAR:
                self.corners[int(k)] = None
            else:
                self.corners[int(k)] = dirs * (d / dots)[:, None]

    def labels_of(self, points: np.ndarray) -> np.ndarray:
        """The grid label in the direction of each point (..., 3) seen from the centre (the
        nearest cell, as :meth:`DepthModel.labels_at` picks it)."""
        gh, gw = self.model.labels.shape
        lam = np.arctan2(points[..., 0], points[..., 1])
        phi = np.arctan2(points[..., 2], np.hypot(points[..., 0], points[..., 1]))
        gx = np.floor((lam + np.pi) * (gw / (2 * np.pi))).astype(np.int64) % gw
        gy = np.clip(np.floor((np.pi / 2 - phi) * (gh / np.pi)).astype(np.int64), 0, gh - 1)
        return self.model.labels[gy, gx]

    def _hit(self, k: int, origin: np.ndarray, rays: np.ndarray, best: np.ndarray,
             plane: np.ndarray) -> None:
        """Update ``best`` (distances) and ``plane`` where the rays meet plane ``k`` nearer,
        on a cell labelled ``k`` (arrays of the same leading shape, updated in place)."""
        n = self.normals[k]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self.distances[k] - n @ origin) / (rays @ n)
        near = (t > 1e-6) & (t < best)
        if not near.any():
            return
        idx = np.nonzero(near)
        tt = t[idx]
        points = origin + tt[:, None] * rays[idx]
        on = self.labels_of(points) == k
        if on.any():
            hit = tuple(i[on] for i in idx)
            best[hit] = tt[on]
            plane[hit] = k

    def cast(self, origin: np.ndarray, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance along each unit ray (..., 3) from ``origin`` (3,) to the surface, and the
        plane it meets there (0 and inf: none). Every plane is tested on every ray."""
        origin = np.asarray(origin, np.float64)
        rays = np.asarray(rays, np.float64)
        best = np.full(rays.shape[:-1], np.inf)
        plane = np.zeros(rays.shape[:-1], np.int64)
        for k in self.planes:
            self._hit(int(k), origin, rays, best, plane)
        return best, plane

    def cast_view(self, origin: np.ndarray, view: View, relative_yaw: float,
                  rays: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`cast` of a pinhole view's pixel rays (``relative_yaw`` from the panorama's
        centre column): (distance (H, W), plane (H, W), rays (H, W, 3)). The same answer as
        :meth:`cast`; a plane is tested only on the box of pixels its patch projects to (two
        pixels of margin: the cells' edges along parallels bulge off their chords by a
        hundredth of a pixel)."""
        origin = np.asarray(origin, np.float64)
        if rays is None:
            rays = view_rays(view, relative_yaw)
        h, w = view.height, view.width
        best = np.full((h, w), np.inf)
        plane = np.zeros((h, w), np.int64)
        rot = view_rotation(view, relative_yaw)
        f = view.focal
        cx, cy = (w - 1) / 2, (h - 1) / 2
        margin = 2
        # how far from the camera a point seen at depth 1 can be (the image's corners)
        reach = math.hypot(1.0, (w / 2 + margin) / f, (h / 2 + margin) / f) * 1.01
        for k in self.planes:
            k = int(k)
            pts = self.corners[k]
            box = (0, h, 0, w)
            # A point at forward depth z seen in the image is within z * reach of the
            # camera, and no point of the plane is nearer than its distance: the part of
            # the patch in front of ``near`` is all the image can show of it.
            near = abs(self.distances[k] - self.normals[k] @ origin) / reach
            if pts is not None and near > 1e-6:
                cam = (pts - origin) @ rot  # camera frame: x right, y forward, z up
                fwd = cam[:, 1]
                front = fwd >= near
                if not front.any():
                    continue  # the patch lies behind the camera or beside the image
                u = cx + f * cam[front, 0] / fwd[front]
                v = cy - f * cam[front, 2] / fwd[front]
                u0, u1, v0, v1 = u.min(), u.max(), v.min(), v.max()
                if not front.all():
                    # where the patch crosses the plane at ``near``: within its extent
                    u0 = min(u0, cx + f * cam[:, 0].min() / near)
                    u1 = max(u1, cx + f * cam[:, 0].max() / near)
                    v0 = min(v0, cy - f * cam[:, 2].max() / near)
                    v1 = max(v1, cy - f * cam[:, 2].min() / near)
                x0 = max(0, math.floor(max(u0, -1.0)) - margin)
                x1 = min(w, math.ceil(min(u1, w + 1.0)) + margin + 1)
                y0 = max(0, math.floor(max(v0, -1.0)) - margin)
                y1 = min(h, math.ceil(min(v1, h + 1.0)) + margin + 1)
                if x0 >= x1 or y0 >= y1:
                    continue  # it projects outside the image
                box = (y0, y1, x0, x1)
            y0, y1, x0, x1 = box
            self._hit(k, origin, rays[y0:y1, x0:x1], best[y0:y1, x0:x1],
                      plane[y0:y1, x0:x1])
        return best, plane, rays

    def ground(self, ground_angle: float = GROUND_ANGLE) -> np.ndarray:
        """Per plane: whether it is ground (normal within ``ground_angle`` of vertical)."""
        return np.abs(self.normals[:, 2]) >= math.cos(math.radians(ground_angle))

    def free_distance(self, direction: np.ndarray) -> float:
        """Distance from the centre along ``direction`` (3,) to the surface (inf: none)."""
        direction = np.asarray(direction, np.float64)
        direction = direction / np.linalg.norm(direction)
        depth, _ = self.cast(np.zeros(3), direction[None, :])
        return float(depth[0])


def in_free_space(caster: PlaneCaster, heading: float, offset_east_north_m: Sequence[float],
                  clearance: float = 0.5) -> bool:
    """Whether the panorama sees at least ``clearance`` metres of free space beyond the
    virtual position (in its direction, at the camera's height): a position behind a
    facade or inside a car is not one a camera could take."""
    c = pano_offset(heading, offset_east_north_m)
    distance = float(np.hypot(c[0], c[1]))
    if distance == 0:
        return True
    # a hair below the horizon: the ray along the horizon lies on a grid row boundary
    direction = np.array([c[0], c[1], -1e-6 * distance])
    return caster.free_distance(direction) >= distance + clearance


def synthesize_view(panorama_image: np.ndarray, depth_model: DepthModel | PlaneCaster,
                    heading: float, offset_east_north_m: Sequence[float], view: View,
                    ground_angle: float = GROUND_ANGLE) -> tuple[np.ndarray, np.ndarray]:
    """The view of a virtual camera moved by ``offset_east_north_m`` (metres east, north) from
    the panorama's centre, at the same height: (BGR uint8 image, float32 depth along the ray
    with NaN where invalid; invalid pixels are black). ``heading`` is the compass direction
    of the panorama's centre column; ``view.yaw`` a compass yaw, as in
    :mod:`perloc.collect.cutouts`. Pass a :class:`PlaneCaster` instead of the model to
    reuse its bounds over several views."""
    caster = depth_model if isinstance(depth_model, PlaneCaster) else PlaneCaster(depth_model)
    height, width = panorama_image.shape[:2]
    origin = pano_offset(heading, offset_east_north_m)
    depth, plane, rays = caster.cast_view(origin, view, (view.yaw - heading) % 360.0)
    valid = plane > 0
    valid &= ~caster.ground(ground_angle)[plane]
    # the back of a plane: the camera is beyond it, seen from the panorama's centre
    beyond = caster.normals @ origin > caster.distances
    valid &= ~beyond[plane]
    points = origin + np.where(valid, depth, 1.0)[..., None] * rays
    points /= np.linalg.norm(points, axis=-1, keepdims=True)
    map_x, map_y = rays_to_equirect(points, width, height)
    map_y = np.clip(map_y, 0, height - 1)
    image = cv2.remap(panorama_image, map_x.astype(np.float32), map_y.astype(np.float32),
                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    image[~valid] = 0
    out_depth = np.where(valid, depth, np.nan).astype(np.float32)
    return image, out_depth


def virtual_positions(track_points_en: np.ndarray, grid: float = 5.0,
                      radius: float = 20.0) -> tuple[np.ndarray, np.ndarray]:
    """Virtual camera positions around a capture track: (positions (M, 2) east/north, index
    (M,) of each one's nearest track point).

    The positions are the points of a lattice of ``grid`` metres (multiples of ``grid`` in
    the track's coordinates, so the lattice does not depend on the track) within ``radius``
    metres of a track point (the panoramas' UTM positions), except those closer than
    ``grid / 2`` to one: a real panorama stands there. Each position is synthesized from its
    nearest panorama, as 24/7 does (ties go to the lower index). Sorted by that panorama,
    then north, then east.
    """
    from scipy.spatial import cKDTree

    track = np.asarray(track_points_en, np.float64).reshape(-1, 2)
    if len(track) == 0:
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    reach = int(math.ceil(radius / grid))
    off = np.arange(-reach, reach + 1)
    offsets = np.stack(np.meshgrid(off, off, indexing="ij"), -1).reshape(-1, 2)
    centre = np.round(track / grid).astype(np.int64)
    cells = np.unique((centre[:, None, :] + offsets[None, :, :]).reshape(-1, 2), axis=0)
    points = cells * grid
    tree = cKDTree(track)
    k = min(4, len(track))
    dist, index = tree.query(points, k=k)
    dist, index = dist.reshape(len(points), k), index.reshape(len(points), k)
    # the nearest, ties broken by the lower index (cKDTree orders ties arbitrarily)
    near = dist <= dist[:, :1] + 1e-9
    nearest = np.where(near, index, np.iinfo(np.int64).max).min(axis=1)
    d0 = dist[:, 0]
    keep = (d0 <= radius + 1e-9) & (d0 >= grid / 2)
    points, nearest = points[keep], nearest[keep]
    order = np.lexsort((points[:, 0], points[:, 1], nearest))
    return points[order], nearest[order]
