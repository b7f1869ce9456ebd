"""3D points of database keypoints, from the panoramas' plane depth models.

Each database view is a pinhole camera at its panorama's centre. A keypoint's
ray (:func:`perloc.collect.cutouts.pixel_rays`) meets the plane its label names
(:class:`perloc.collect.depth.DepthModel`), which gives its 3D point in the
panorama frame (x right, y forward along the panorama's heading, z up) without
the per-view depth files. The panorama's heading and position turn it into the
world frame used for poses: east, north, up in metres, relative to an origin
chosen by the caller (UTM numbers are too large for a well-conditioned solver).
"""

from __future__ import annotations

import csv
import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perloc.collect.cutouts import View, pixel_rays
from perloc.collect.depth import DepthModel
from perloc.errors import PerlocError
from perloc.geo.views import read_views
from perloc.layout import PANORAMAS_TABLE


class GeometryError(PerlocError):
    """A dataset whose views or panoramas cannot be placed in 3D."""


@dataclass(frozen=True)
class ViewPlacement:
    """Where a database view was taken and how it looks: everything its pose needs."""

    name: str
    pano_id: str
    view: View
    heading: float  # the panorama's compass heading (its centre column), degrees
    east: float  # UTM metres of the panorama's centre
    north: float
    elevation: float  # metres (0 when the dataset has none)
    depth_file: str  # relative to the dataset, "" without a depth model

    @property
    def relative_yaw(self) -> float:
        return (self.view.yaw - self.heading) % 360.0


def panorama_to_world(points: np.ndarray, heading: float) -> np.ndarray:
    """Rotate panorama-frame points (x right, y forward, z up) into east, north, up."""
    h = math.radians(heading)
    c, s = math.cos(h), math.sin(h)
    # forward is (sin h, cos h) in (east, north); right is (cos h, -sin h)
    rotation = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return np.asarray(points, np.float64) @ rotation.T


def keypoint_points(placement: ViewPlacement, model: DepthModel,
                    xy: np.ndarray) -> np.ndarray:
    """(N, 3) points in the panorama frame of keypoints ``xy`` (N, 2) of a view; NaN rows
    where the ray meets no plane (sky, or outside the depth model)."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    rays = pixel_rays(placement.view, xy[:, 0], xy[:, 1], placement.relative_yaw)
    lam = np.arctan2(rays[:, 0], rays[:, 1])
    phi = np.arcsin(np.clip(rays[:, 2], -1.0, 1.0))
    # grid cell of the ray, as DepthModel.labels_at for an image of the grid's own size
    gx = np.floor((lam + np.pi) * (model.width / (2 * np.pi))).astype(np.int64) % model.width
    gy = np.clip(np.floor((np.pi / 2 - phi) * (model.height / np.pi)).astype(np.int64), 0,
                 model.height - 1)
    depth = model.ray_depth(model.labels[gy, gx], rays).astype(np.float64)
    return rays * depth[:, None]


def _float(text: str, default: float = 0.0) -> float:
    try:
        return float(text) if text not in ("", None) else default
    except ValueError:
        return default


class DatasetGeometry:
    """The placements of a dataset's views and their depth models, loaded on demand.

    >>> geo = DatasetGeometry(dataset)
    >>> world = geo.world_points(name, keypoints[:, :2], origin=(east, north, 0.0))
    """

    def __init__(self, root: str | Path, cache_size: int = 256) -> None:
        self.root = Path(root)
        views = read_views(self.root)
        if views is None:
            raise GeometryError(f"{self.root}: no views table; not a perloc dataset")
        path = self.root / PANORAMAS_TABLE
        if not path.is_file():
            raise GeometryError(f"{self.root}: no {PANORAMAS_TABLE}")
        with open(path, newline="") as f:
            panoramas = {r["pano_id"]: r for r in csv.DictReader(f)}
        self.placements: dict[str, ViewPlacement] = {}
        for r in views:
            p = panoramas.get(r["pano_id"])
            if p is None:
                continue
            try:
                view = View(float(r["yaw"]), float(r["pitch"]), float(r["fov"]),
                            int(r["width"]), int(r["height"]))
                self.placements[r["file"]] = ViewPlacement(
                    r["file"], r["pano_id"], view, float(p["heading"]), float(p["utm_east"]),
                    float(p["utm_north"]), _float(p.get("elevation", "")), p.get("depth", ""))
            except (KeyError, ValueError) as exc:
                raise GeometryError(f"{self.root}: bad row for view {r.get('file')!r} "
                                    f"({exc})") from None
        self._models: OrderedDict[str, DepthModel | None] = OrderedDict()
        self._cache_size = cache_size

    def __contains__(self, name: str) -> bool:
        return name in self.placements

    @property
    def has_depth(self) -> bool:
        """Whether any panorama's depth model is on disk."""
        files = {p.depth_file for p in self.placements.values() if p.depth_file}
        return any((self.root / f).is_file() for f in files)

    def placement(self, name: str) -> ViewPlacement | None:
        return self.placements.get(name)

    def depth_model(self, placement: ViewPlacement) -> DepthModel | None:
        """The panorama's depth model, or None when the dataset has none for it."""
        key = placement.pano_id
        if key in self._models:
            self._models.move_to_end(key)
            return self._models[key]
        model = None
        path = self.root / placement.depth_file if placement.depth_file else None
        if path is not None and path.is_file():
            try:
                with np.load(path, allow_pickle=False) as z:
                    model = DepthModel(labels=z["labels"], planes=z["planes"])
            except (OSError, ValueError, KeyError) as exc:
                raise GeometryError(f"{path}: not a readable depth model ({exc})") from None
        self._models[key] = model
        if len(self._models) > self._cache_size:
            self._models.popitem(last=False)
        return model

    def world_points(self, name: str, xy: np.ndarray,
                     origin: tuple[float, float, float]) -> np.ndarray | None:
        """(N, 3) east/north/up points of keypoints ``xy`` of view ``name`` relative to
        ``origin`` (UTM east, north, elevation); None without a depth model."""
        placement = self.placements.get(name)
        if placement is None:
            return None
        model = self.depth_model(placement)
        if model is None:
            return None
        local = panorama_to_world(keypoint_points(placement, model, xy), placement.heading)
        local += np.array([placement.east - origin[0], placement.north - origin[1],
                           placement.elevation - origin[2]])
        return local
