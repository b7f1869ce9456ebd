"""Ray casting of a street scene into equirectangular panoramas with an exact depth model.

The scene is made of what streets are made of: vertical textured rectangles
(facades, shopfronts, signs, car sides, posts, tree crowns) standing on a
ground plane whose material depends on the position (road, sidewalk, zebra
crossing), under a sky. Vertical rectangles are rendered column by column: a
column of an equirectangular image is a vertical half-plane of rays, which
meets a vertical rectangle in one vertical segment, so each rectangle costs
the pixels of its own angular extent and nothing else.

Along with the image, the renderer returns the depth model of what it drew:
the plane index of every cell of a label grid and each plane's normal and
distance in the panorama frame (x right, y forward, z up), i.e. exactly what
:mod:`perloc.collect.depth` decodes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from perloc.collect.depth import DepthModel
from perloc.collect.panorama import equirect_angles
from perloc.sim.textures import ATLAS_COLUMNS

LABEL_GRID = (512, 256)  # width, height, as served by Street View


@dataclass
class Walls:
    """Vertical textured rectangles, as parallel arrays (one row per rectangle).

    Endpoints ``(x0, y0)``-``(x1, y1)`` of the bottom edge in world metres
    (east, north), bottom and top heights ``z0``, ``z1``; ``texture`` indexes the
    atlas; ``tex_u``/``tex_v`` are the metres one texture repeat covers;
    ``u_offset`` shifts the texture along the wall (so that a module does not
    always start at the corner); ``shade`` multiplies the colour.
    """

    x0: np.ndarray
    y0: np.ndarray
    x1: np.ndarray
    y1: np.ndarray
    z0: np.ndarray
    z1: np.ndarray
    texture: np.ndarray
    tex_u: np.ndarray
    tex_v: np.ndarray
    u_offset: np.ndarray
    shade: np.ndarray

    @classmethod
    def from_rows(cls, rows: list[tuple]) -> Walls:
        """Build from tuples (x0, y0, x1, y1, z0, z1, texture, tex_u, tex_v, u_offset, shade)."""
        cols = list(zip(*rows, strict=True)) if rows else [()] * 11
        ints = {6}
        return cls(*[np.asarray(c, dtype=np.int32 if i in ints else np.float64)
                     for i, c in enumerate(cols)])

    def __len__(self) -> int:
        return int(self.x0.shape[0])

    def subset(self, index: np.ndarray) -> Walls:
        return Walls(*[getattr(self, f)[index] for f in self.__dataclass_fields__])

    def concat(self, other: Walls) -> Walls:
        return Walls(*[np.concatenate([getattr(self, f), getattr(other, f)])
                       for f in self.__dataclass_fields__])


# ground(x, y) -> texture index per point, and metres per texture repeat
GroundFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Lighting:
    """Illumination of one capture: sun direction, colours, exposure, night glow."""

    sun_azimuth: float = 135.0  # compass degrees the light comes from
    sun_elevation: float = 45.0
    ambient: float = 0.55
    diffuse: float = 0.45
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)  # BGR multipliers
    exposure: float = 1.0
    sky_top: tuple[int, int, int] = (200, 140, 90)  # BGR
    sky_horizon: tuple[int, int, int] = (235, 215, 200)
    cloud_cover: float = 0.3
    cloud_seed: int = 0
    glow: float = 0.0  # strength of lit windows and signs (night)
    glow_colour: tuple[int, int, int] = (120, 200, 255)  # BGR, warm light
    glow_gain: float = 1.0  # how much brighter than the scene's white lit glass shines
    lamps: float = 0.0  # street lamps' intensity: shade lamps * cos / d^2 at d metres


MIP_LEVELS = 3  # texture detail levels, each a quarter of the previous side


@dataclass
class Scene:
    """Walls, a ground plane and textures.

    ``atlas`` lays square textures of side T out in rows of
    :data:`~perloc.sim.textures.ATLAS_COLUMNS` (texture k at column k % C, row k // C);
    ``emission`` (same layout, one channel) says where a texture glows at night.
    """

    walls: Walls
    atlas: np.ndarray
    ground: GroundFn
    emission: np.ndarray | None = None
    ground_repeat: float = 2.0  # metres per repeat of ground textures
    lamps: np.ndarray | None = None  # (N, 3) street lamps' light centres (east, north, up)
    texture_size: int = field(init=False)
    levels: list[tuple[np.ndarray, np.ndarray]] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.texture_size = int(self.atlas.shape[1]) // ATLAS_COLUMNS
        if self.emission is None:
            self.emission = np.zeros(self.atlas.shape[:2], np.uint8)
        # Pre-filtered copies for distant surfaces: sampling the full texture
        # there would alias into noise that no real camera sees.
        self.levels = [(self.atlas, self.emission)]
        for level in range(1, MIP_LEVELS):
            f = 4**level
            size = (self.atlas.shape[1] // f, self.atlas.shape[0] // f)
            self.levels.append((cv2.resize(self.atlas, size, interpolation=cv2.INTER_AREA),
                                cv2.resize(self.emission, size, interpolation=cv2.INTER_AREA)))


@dataclass(frozen=True)
class Window:
    """A part of a ``width`` x ``height`` panorama: the columns ``cols`` (in order, wrapping
    around the seam) of the rows ``row0 <= r < row1``."""

    cols: np.ndarray
    row0: int
    row1: int

    @classmethod
    def full(cls, width: int, height: int) -> Window:
        return cls(np.arange(width), 0, height)

    @property
    def shape(self) -> tuple[int, int]:
        return self.row1 - self.row0, len(self.cols)


@dataclass
class _Buffers:
    rng: np.ndarray  # distance along the ray, inf = nothing
    wall: np.ndarray  # wall index, -1 = ground or sky
    u: np.ndarray  # texture coordinate along the wall (repeats)
    v: np.ndarray  # texture coordinate down the wall (repeats)


def _pano_axes(heading: float) -> tuple[np.ndarray, np.ndarray]:
    """World (east, north) unit vectors of the panorama's right (x) and forward (y) axes."""
    h = math.radians(heading)
    return np.array([math.cos(h), -math.sin(h)]), np.array([math.sin(h), math.cos(h)])


def _cast_walls(walls: Walls, cam: np.ndarray, heading: float, width: int, height: int,
                with_texture: bool, window: Window | None = None) -> _Buffers:
    """The nearest wall along every ray of ``window`` (default: the whole panorama). Each
    pixel's values are computed from its own ray only, so a window's are the same numbers
    as the whole panorama's at those pixels."""
    window = window or Window.full(width, height)
    lam, phi = equirect_angles(width, height)
    tan_phi = np.tan(phi)
    inv_cos_phi = 1.0 / np.cos(phi)
    shape = window.shape
    buf = _Buffers(np.full(shape, np.inf), np.full(shape, -1, np.int32),
                   np.zeros(shape, np.float32), np.zeros(shape, np.float32))
    where = np.full(width, -1, np.int64)  # a panorama column's place in the window
    where[window.cols] = np.arange(len(window.cols))
    whole = window.row0 == 0 and window.row1 == height and \
        bool(np.array_equal(window.cols, np.arange(width)))  # no column to map
    right, fwd = _pano_axes(heading)
    # endpoints in the panorama frame (horizontal part)
    p0 = np.stack([walls.x0 - cam[0], walls.y0 - cam[1]], -1)
    p1 = np.stack([walls.x1 - cam[0], walls.y1 - cam[1]], -1)
    a0 = np.arctan2(p0 @ right, p0 @ fwd)
    a1 = np.arctan2(p1 @ right, p1 @ fwd)
    col_step = 2 * np.pi / width
    for k in range(len(walls)):
        lo, hi = a0[k], a1[k]
        span = (hi - lo + np.pi) % (2 * np.pi) - np.pi  # signed shorter arc
        if span < 0:
            lo, span = hi, -span
        if span < 1e-9:
            continue
        c_start = math.floor((lo + np.pi) / col_step - 0.5)
        c_end = math.ceil((lo + span + np.pi) / col_step - 0.5)
        cols = np.arange(c_start, c_end + 1) % width
        if not whole and not (where[cols] >= 0).any():
            continue  # the wall is outside the window
        lam_c = lam[cols]
        # horizontal ray direction in world coordinates for each column
        dx = np.sin(lam_c)[:, None] * right[None, :] + np.cos(lam_c)[:, None] * fwd[None, :]
        e = p1[k] - p0[k]
        # solve p0 + s e = t d  (2x2) for s, t per column
        det = dx[:, 0] * (-e[1]) - dx[:, 1] * (-e[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            t_h = (p0[k, 0] * (-e[1]) - p0[k, 1] * (-e[0])) / det
            s = (dx[:, 0] * p0[k, 1] - dx[:, 1] * p0[k, 0]) / det
        ok = (t_h > 1e-3) & (s >= 0) & (s <= 1) & np.isfinite(t_h)
        if not ok.any():
            continue
        cols, t_h, s = cols[ok], t_h[ok], s[ok]
        # rows: z = cam_z + t_h * tan(phi) within [z0, z1]
        # the extreme elevations are reached at the nearest or the farthest column
        near, far = t_h.min(), t_h.max()
        top = max(np.arctan((walls.z1[k] - cam[2]) / near), np.arctan((walls.z1[k] - cam[2]) / far))
        bot = min(np.arctan((walls.z0[k] - cam[2]) / near), np.arctan((walls.z0[k] - cam[2]) / far))
        r_start = max(window.row0, math.floor((np.pi / 2 - top) / np.pi * height - 0.5))
        r_end = min(window.row1 - 1, math.ceil((np.pi / 2 - bot) / np.pi * height - 0.5))
        if r_end < r_start:
            continue
        if not whole:
            inside = where[cols] >= 0
            if not inside.any():
                continue
            cols, t_h, s = where[cols[inside]], t_h[inside], s[inside]  # window columns now
        rows = np.arange(r_start, r_end + 1)
        z = cam[2] + t_h[None, :] * tan_phi[rows, None]
        rng = t_h[None, :] * inv_cos_phi[rows, None]
        if cols[-1] - cols[0] == len(cols) - 1 and (np.diff(cols) == 1).all():
            # consecutive columns (all but a wall across the seam): a view, not a copy
            block = (slice(r_start - window.row0, r_end + 1 - window.row0),
                     slice(int(cols[0]), int(cols[-1]) + 1))
        else:
            block = np.ix_(rows - window.row0, cols)
        hit = (z >= walls.z0[k]) & (z <= walls.z1[k]) & (rng < buf.rng[block])
        if not hit.any():
            continue
        buf.rng[block] = np.where(hit, rng, buf.rng[block])
        buf.wall[block] = np.where(hit, k, buf.wall[block])
        if with_texture:
            length = float(np.hypot(*(p1[k] - p0[k])))
            u = (s * length + walls.u_offset[k]) / walls.tex_u[k]
            v = (walls.z1[k] - z) / walls.tex_v[k]
            buf.u[block] = np.where(hit, u[None, :], buf.u[block])
            buf.v[block] = np.where(hit, v, buf.v[block])
    return buf


def _ground_range(cam_z: float, height: int) -> np.ndarray:
    _, phi = equirect_angles(1, height)
    with np.errstate(divide="ignore"):
        r = np.where(phi < 0, cam_z / -np.sin(phi), np.inf)
    return r


def render_panorama(scene: Scene, cam: tuple[float, float, float], heading: float,
                    width: int, height: int, lighting: Lighting | None = None,
                    label_grid: tuple[int, int] = LABEL_GRID) -> tuple[np.ndarray, DepthModel]:
    """Render the equirectangular image (BGR uint8) seen from ``cam`` and its depth model.

    ``cam`` is (east, north, height above ground) in metres; ``heading`` the
    compass direction of the image's centre column.
    """
    cam_arr = np.asarray(cam, dtype=np.float64)
    image = render_window(scene, cam, heading, width, height, Window.full(width, height),
                          lighting)
    model = depth_model(scene, cam_arr, heading, label_grid)
    return image, model


def render_window(scene: Scene, cam: tuple[float, float, float], heading: float, width: int,
                  height: int, window: Window, lighting: Lighting | None = None,
                  light_values: bool = False) -> np.ndarray:
    """The pixels of ``window`` (BGR uint8, its shape) of the panorama
    :func:`render_panorama` draws, byte for byte, at the cost of the window's rays only: a
    photo of 60 degrees needs a tenth of the sphere. ``light_values`` returns float32
    values instead, unclipped (lamps and lit glass above 255), for a camera model to expose."""
    lighting = lighting or Lighting()
    cam_arr = np.asarray(cam, dtype=np.float64)
    buf = _cast_walls(scene.walls, cam_arr, heading, width, height, True, window)
    return _shade(scene, buf, cam_arr, heading, width, height, lighting, window, light_values)


def sampled_window(map_x: np.ndarray, map_y: np.ndarray, width: int, height: int,
                   margin: int = 1) -> Window | None:
    """The smallest window holding every pixel that bilinear sampling at (``map_x``,
    ``map_y``) reads, with a margin; None when that is the whole panorama or reaches its
    first or last row (where ``cv2.BORDER_WRAP`` reads across the pole)."""
    first = np.floor(map_x).astype(np.int64)  # -1 for the seam's -0.5
    needed = np.zeros(width, bool)
    for d in range(-margin, 2 + margin):
        needed[(first + d) % width] = True
    row0 = int(np.floor(map_y.min())) - margin
    row1 = int(np.floor(map_y.max())) + 2 + margin
    if row0 < 0 or row1 > height or needed.all():
        return None
    # the columns form an arc: it starts after the longest run of columns not read
    cols = np.flatnonzero(needed)
    gaps = np.diff(np.append(cols, cols[0] + width))
    k = int(np.argmax(gaps))
    start = int(cols[(k + 1) % len(cols)])
    return Window((start + np.arange(width - int(gaps[k]) + 1)) % width, row0, row1)


def cut_window(part: np.ndarray, window: Window, map_x: np.ndarray, map_y: np.ndarray,
               width: int) -> np.ndarray:
    """``cv2.remap`` of a panorama at (``map_x``, ``map_y``) done on the ``window`` of it
    that :func:`sampled_window` chose: the same bytes (the maps are shifted by whole
    pixels, exactly, so OpenCV's fixed-point weights do not change)."""
    start = float(window.cols[0])
    local_x = np.mod(map_x.astype(np.float64) - start, width).astype(np.float32)
    local_y = (map_y.astype(np.float64) - window.row0).astype(np.float32)
    return cv2.remap(part, local_x, local_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def range_map(scene: Scene, cam: np.ndarray, heading: float, width: int,
              height: int) -> np.ndarray:
    """Distance along each pixel's ray to the surface the renderer drew (inf = sky)."""
    buf = _cast_walls(scene.walls, np.asarray(cam, np.float64), heading, width, height,
                      with_texture=False)
    return np.minimum(buf.rng, _ground_range(float(cam[2]), height)[:, None])


def depth_model(scene: Scene, cam: np.ndarray, heading: float,
                grid: tuple[int, int] = LABEL_GRID) -> DepthModel:
    """The plane depth model (labels + planes) of the scene seen from ``cam``."""
    gw, gh = grid
    buf = _cast_walls(scene.walls, cam, heading, gw, gh, with_texture=False)
    ground = np.broadcast_to(_ground_range(cam[2], gh)[:, None], (gh, gw))
    labels = np.zeros((gh, gw), np.int32)
    labels[ground < buf.rng] = 1
    planes = [np.zeros(4, np.float32), np.array([0, 0, -1, cam[2]], np.float32)]
    visible = np.unique(buf.wall[(buf.wall >= 0) & (buf.rng <= ground)])
    right, fwd = _pano_axes(heading)
    walls = scene.walls
    # Coplanar walls (a facade made of modules, a sign on its wall) share a plane.
    plane_index: dict[tuple, int] = {}
    wall_label = np.zeros(len(walls), np.int32)
    for k in visible:
        e = np.array([walls.x1[k] - walls.x0[k], walls.y1[k] - walls.y0[k]])
        n_world = np.array([e[1], -e[0]]) / np.hypot(*e)
        rel = np.array([walls.x0[k] - cam[0], walls.y0[k] - cam[1]])
        d = float(n_world @ rel)
        if d < 0:
            n_world, d = -n_world, -d
        n = np.array([n_world @ right, n_world @ fwd, 0.0], np.float32)
        key = (round(float(n[0]), 4), round(float(n[1]), 4), round(d, 3))
        if key not in plane_index:
            if len(planes) >= 255:
                continue  # the one-byte label format: leave the rest unlabelled
            plane_index[key] = len(planes)
            planes.append(np.array([n[0], n[1], 0.0, d], np.float32))
        wall_label[k] = plane_index[key]
    hit = (buf.wall >= 0) & (buf.rng <= ground)
    labels[hit] = wall_label[buf.wall[hit]]
    return DepthModel(labels=labels.astype(np.uint8), planes=np.stack(planes))


def _lamp_light(lamps: np.ndarray, points: np.ndarray, normals: np.ndarray,
                intensity: float) -> np.ndarray:
    """Shade from point lamps at surface ``points`` (N, 3) with unit ``normals`` (N, 3):
    ``intensity * cos / d^2`` summed over the lamps (no shadows; a lamp lights what faces it)."""
    out = np.zeros(len(points), np.float64)
    for lamp in lamps:
        d = lamp[None, :] - points
        r2 = np.maximum(np.einsum("ij,ij->i", d, d), 0.25)
        cos = np.clip(np.einsum("ij,ij->i", d, normals), 0, None)
        out += cos / (r2 * np.sqrt(r2))
    return intensity * out


def _shade(scene: Scene, buf: _Buffers, cam: np.ndarray, heading: float, width: int,
           height: int, light: Lighting, window: Window,
           light_values: bool = False) -> np.ndarray:
    lam, phi = equirect_angles(width, height)
    # the window's angles and ground: from here on every index is the window's
    lam, phi = lam[window.cols], phi[window.row0:window.row1]
    t = scene.texture_size
    ground_rng = _ground_range(cam[2], height)[window.row0:window.row1]
    is_wall = buf.wall >= 0
    is_ground = (ground_rng[:, None] < buf.rng) & np.isfinite(ground_rng)[:, None]
    is_wall &= ~is_ground
    walls = scene.walls
    right, fwd = _pano_axes(heading)
    pixel_angle = 2 * np.pi / width
    # what depends on a pixel's column (its ray's azimuth) or row (its elevation) alone,
    # computed once per column or row and gathered: the same numbers as per pixel
    sin_lam, cos_lam = np.sin(lam), np.cos(lam)
    col_x = sin_lam * right[0] + cos_lam * fwd[0]  # the ray's horizontal direction
    col_y = sin_lam * right[1] + cos_lam * fwd[1]
    cos_phi, sin_phi = np.cos(phi), np.sin(phi)

    # per surface pixel: texture index, fractional texture coordinates, light, footprint
    wr, wc = np.nonzero(is_wall)
    w_idx = buf.wall[wr, wc]
    tex = [walls.texture[w_idx]]
    fu = [buf.u[wr, wc] % 1.0]
    fv = [buf.v[wr, wc] % 1.0]
    sun_az = math.radians(light.sun_azimuth)
    sun = np.array([math.sin(sun_az), math.cos(sun_az)])
    sun *= math.cos(math.radians(light.sun_elevation))
    ex, ey = walls.x1 - walls.x0, walls.y1 - walls.y0
    norm = np.hypot(ex, ey)
    nx, ny = ey / norm, -ex / norm
    # the side of the wall the camera sees is the lit or the shaded one
    side = np.sign((cam[0] - walls.x0) * nx + (cam[1] - walls.y0) * ny)
    lambert = np.clip((nx * sun[0] + ny * sun[1]) * side, 0, None)
    wall_light = (light.ambient + light.diffuse * lambert) * walls.shade
    shade = [wall_light[w_idx]]
    # obliqueness: |cos| between the ray and the wall normal
    dir_x, dir_y = col_x[wc], col_y[wc]
    cos_inc = np.abs(dir_x * nx[w_idx] + dir_y * ny[w_idx]) * cos_phi[wr]
    texel = walls.tex_u[w_idx] / t
    foot = [buf.rng[wr, wc] * pixel_angle / np.maximum(cos_inc, 0.05) / texel]
    lamps = scene.lamps if light.lamps > 0 and scene.lamps is not None else None
    if lamps is not None and len(lamps):
        r_w = buf.rng[wr, wc]
        points = np.stack([cam[0] + r_w * cos_phi[wr] * dir_x,
                           cam[1] + r_w * cos_phi[wr] * dir_y,
                           cam[2] + r_w * sin_phi[wr]], -1)
        normals = np.stack([nx[w_idx] * side[w_idx], ny[w_idx] * side[w_idx],
                            np.zeros(len(w_idx))], -1)
        shade[0] = shade[0] + _lamp_light(lamps, points, normals, light.lamps)

    gr, gc = np.nonzero(is_ground)
    r_h = (ground_rng * cos_phi)[gr]
    gx = cam[0] + r_h * col_x[gc]
    gy = cam[1] + r_h * col_y[gc]
    rep = scene.ground_repeat
    tex.append(np.asarray(scene.ground(gx, gy), np.int64))
    fu.append((gx / rep) % 1.0)
    fv.append((gy / rep) % 1.0)
    shade.append(np.full(gr.shape, light.ambient + light.diffuse
                         * math.sin(math.radians(max(light.sun_elevation, 0.0)))))
    if lamps is not None and len(lamps):
        up = np.zeros((len(gx), 3))
        up[:, 2] = 1.0
        shade[1] = shade[1] + _lamp_light(lamps, np.stack([gx, gy, np.zeros(len(gx))], -1),
                                          up, light.lamps)
    foot.append((ground_rng * pixel_angle / np.maximum(-sin_phi, 0.05) / (rep / t))[gr])

    n_surface = len(wr) + len(gr)  # the wall pixels, then the ground's
    tex_all = np.concatenate(tex)
    fu_all, fv_all = np.concatenate(fu), np.concatenate(fv)
    level = np.clip(np.floor(np.log(np.maximum(np.concatenate(foot), 1e-9)) / np.log(4) + 0.5),
                    0, MIP_LEVELS - 1).astype(np.int8)
    colour = np.empty((n_surface, 3), np.float32)
    glow = np.empty(n_surface, np.float32)
    tex_col = (tex_all % ATLAS_COLUMNS).astype(np.float32)
    tex_row = (tex_all // ATLAS_COLUMNS).astype(np.float32)
    for lv, (atlas, emission) in enumerate(scene.levels):
        sel = np.nonzero(level == lv)[0]
        if sel.size == 0:
            continue
        tl = atlas.shape[1] // ATLAS_COLUMNS
        mx = _chunked(tex_col[sel] * tl + fu_all[sel] * (tl - 1))
        my = _chunked(tex_row[sel] * tl + fv_all[sel] * (tl - 1))
        sampled = cv2.remap(atlas, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        colour[sel] = sampled.reshape(-1, 3)[: sel.size]
        if light.glow > 0:
            lit = cv2.remap(emission, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            glow[sel] = lit.reshape(-1)[: sel.size]
    if light.glow > 0:
        # lit glass shows what is behind it, warmed by the light
        lit = (glow * (light.glow / 255.0))[:, None]
        colour = colour * (np.concatenate(shade).astype(np.float32)[:, None]
                           + lit * np.float32(1.2 * light.glow_gain))
        colour += lit * np.asarray(light.glow_colour, np.float32) * np.float32(
            0.5 * light.glow_gain)
    else:
        colour *= np.concatenate(shade).astype(np.float32)[:, None]
    image = np.empty((*window.shape, 3), np.float32)
    # each part's pixels in row-major order (np.nonzero's): the order a mask assigns in
    image[is_wall] = colour[:len(wr)]
    image[is_ground] = colour[len(wr):]
    sky = ~is_wall & ~is_ground
    if sky.any():
        image[sky] = _sky(lam, phi, light, sky)
    image *= np.asarray(light.tint, np.float32) * light.exposure
    if light_values:
        return np.maximum(image, 0)
    return np.clip(image, 0, 255).astype(np.uint8)


_CHUNK = 4096


def _chunked(values: np.ndarray) -> np.ndarray:
    """A 1-D list of coordinates as a 2-D float32 map (OpenCV's remap limits each side)."""
    n = values.size
    out = np.zeros(-(-n // _CHUNK) * _CHUNK, np.float32)
    out[:n] = values
    return out.reshape(-1, _CHUNK)


def _sky(lam: np.ndarray, phi: np.ndarray, light: Lighting, mask: np.ndarray) -> np.ndarray:
    rows, cols = np.nonzero(mask)
    row_elev = np.clip(phi / (np.pi / 2), 0, 1)[:, None]  # per row, then gathered
    top = np.asarray(light.sky_top, np.float32)
    hor = np.asarray(light.sky_horizon, np.float32)
    elev = row_elev[rows]
    colour = (hor * (1 - row_elev) + top * row_elev)[rows]
    if light.cloud_cover > 0:
        noise = _cloud_noise(light.cloud_seed)
        n_h, n_w = noise.shape
        cx = ((lam[cols] + np.pi) / (2 * np.pi) * n_w).astype(np.int64) % n_w
        cy = np.clip((elev[:, 0] * (n_h - 1)).astype(np.int64), 0, n_h - 1)
        cloud = np.clip((noise[cy, cx] - (1 - light.cloud_cover)) * 3, 0, 1)[:, None]
        colour = colour * (1 - cloud) + np.float32(235) * cloud
    return colour


_CLOUDS: dict[int, np.ndarray] = {}


def _cloud_noise(seed: int) -> np.ndarray:
    """Smooth noise in [0, 1] over (elevation, azimuth), cached per seed."""
    if seed not in _CLOUDS:
        rng = np.random.default_rng(seed)
        acc = np.zeros((128, 1024), np.float32)
        for octave, amp in ((8, 0.5), (32, 0.3), (128, 0.2)):
            small = rng.random((max(2, octave // 8), octave)).astype(np.float32)
            acc += amp * cv2.resize(small, (1024, 128), interpolation=cv2.INTER_CUBIC)
        _CLOUDS[seed] = (acc - acc.min()) / (acc.max() - acc.min() + 1e-9)
    return _CLOUDS[seed]
