"""Rendering: pinhole cameras, ray-cast primitives, the table, shadows, the gripper, full renders.

`render_full(camera, ...)` ray-casts a whole scene (inside each body's projected pixel box): the
reference the tests compare the fast paths against. The fixed main camera's fast path lives in
`agentview.py`, the wrist camera's in `wrist.py`; both cast with these functions.

Pixel convention: (row, col) of pixel centres in the upright image, row 0 at the top.
Id masks: 0 = table or background, k + 1 = body k, GRIPPER_ID = the gripper.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from predroute.data.tabletop.world import FINGER_BELOW, FINGER_TOP, MAX_WIDTH, Body, Part

GRIPPER_ID = 255
TABLE_X = (-0.62, 0.62)  # table top extent (metres)
TABLE_Y = (-0.42, 0.9)
TABLE_EDGE = 0.05  # thickness of the visible front edge
SHADOW = 0.42  # darkening of a full shadow


@dataclass(frozen=True)
class Style:
    """Scene appearance the `environment` perturbation changes."""

    table: str = "wood"  # "wood" | "marble" | "cloth" | "plain"
    table_color: tuple[float, float, float] = (0.46, 0.43, 0.4)  # greyish wood, as LIBERO's floor-like table
    light_dir: tuple[float, float, float] = (0.35, 0.3, -1.0)  # from the light into the scene
    light: float = 1.0  # intensity
    tint: tuple[float, float, float] = (1.0, 0.98, 0.94)
    spot: tuple[float, float] = (-0.1, 0.1)  # table point under the lamp (brightest)
    background: tuple[float, float, float] = (0.55, 0.6, 0.66)  # wall behind the table


DEFAULT_STYLE = Style()


class Camera:
    """A pinhole camera; rays are (H*W, 3) non-unit directions whose ray parameter is z-depth."""

    def __init__(self, pos, forward, up_hint, fov_deg: float, size: int):
        self.pos = np.asarray(pos, np.float64)
        f = np.asarray(forward, np.float64)
        self.f = f / np.linalg.norm(f)
        r = np.cross(self.f, np.asarray(up_hint, np.float64))
        self.r = r / np.linalg.norm(r)
        self.u = np.cross(self.r, self.f)
        self.size = int(size)
        self.fpx = (size / 2) / np.tan(np.radians(fov_deg) / 2)
        idx = (np.arange(size) + 0.5 - size / 2) / self.fpx
        x, y = np.meshgrid(idx, -idx)  # (H, W): col offset, row offset (up is -row)
        d = self.f[None, None] + x[..., None] * self.r + y[..., None] * self.u
        d[np.abs(d) < 1e-9] = 1e-9  # keeps the slab test free of 0 * inf
        self.rays = d  # (H, W, 3)
        self._basis = np.stack([self.r, self.u, self.f], 1)  # (3, 3) world -> camera axes

    def project(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """pts (N, 3) world -> ((N, 2) float (row, col), (N,) depth)."""
        q = (np.asarray(pts, np.float64) - self.pos) @ self._basis  # (N, 3): right, up, depth
        z = q[:, 2]
        k = self.fpx / np.maximum(z, 1e-6)
        half = self.size / 2 - 0.5
        rc = np.empty((len(q), 2))
        rc[:, 0] = half - q[:, 1] * k
        rc[:, 1] = half + q[:, 0] * k
        return rc, z


@lru_cache(maxsize=16)
def agentview_camera(size: int) -> Camera:
    """LIBERO's `agentview`: fixed, in front of the table, looking down at it at about 45 degrees."""
    pos = np.array([0.0, -0.66, 0.6])
    return Camera(pos, np.array([0.0, 0.09, 0.0]) - pos, (0, 0, 1), 48.0, size)


WRIST_OFFSET = np.array([0.0, 0.028, 0.04])  # eye-in-hand camera position relative to the grip point


@lru_cache(maxsize=16)
def _wrist_template(size: int) -> Camera:
    return Camera(WRIST_OFFSET, (0.0, -0.1, -1.0), (0, 1, 0), 80.0, size)


@lru_cache(maxsize=64)
def _wrist_fingers(size: int, style: Style, level: int) -> tuple[np.ndarray, np.ndarray]:
    """The two fingers seen by the eye-in-hand camera: (H, W) depth (inf = none), (H, W, 3) colour."""
    cam = _wrist_template(size)
    grip = gripper_body(level / 10)
    fingers = Body(grip.name, grip.parts[:2], grip.hx, grip.hy, grip.height, grip.radius, False)
    t, col = cast_body(cam.pos, cam.rays.reshape(-1, 3), fingers, np.zeros(3), style)
    return t.reshape(size, size).astype(np.float32), col.reshape(size, size, 3).astype(np.float32)


def wrist_camera(eef: np.ndarray, size: int) -> Camera:
    """Eye-in-hand camera on the palm, looking down (image top = away). The gripper never rotates,
    so only its position changes: the rays are shared."""
    cam = copy.copy(_wrist_template(size))
    cam.pos = np.asarray(eef, np.float64) + WRIST_OFFSET
    return cam


# --- ray casting ------------------------------------------------------------------------------------
def part_frame(part: Part, base) -> tuple[float, float, float, float]:
    """(centre x, centre y, bottom z, top z) of a primitive placed at a body's base."""
    return base[0] + part.dx, base[1] + part.dy, base[2] + part.z0, base[2] + part.z1


def part_bounds(part: Part, base) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) corners (3,) of a box primitive placed at a body's base."""
    cx, cy, z0, z1 = part_frame(part, base)
    return np.array([cx - part.hx, cy - part.hy, z0]), np.array([cx + part.hx, cy + part.hy, z1])


def _hit_part(o, d, part: Part, base) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast one primitive. o (3,), d (n, 3) -> t (n,) (inf = miss), normal (n, 3), u, v (n,)."""
    if part.kind == "box":
        return _hit_box(o, d, *part_bounds(part, base))
    cx, cy, z0, z1 = part_frame(part, base)
    return _hit_cyl(o, d, cx, cy, z0, z1, part.hx)


def _box_slabs(o, dx, dy, dz, lo, hi):
    """Slab test along rays given by components that broadcast together ((n,) each, or a column
    (1, w) and rows (h, 1) for a separable grid): -> t (inf = miss), entry parameter tmin and the
    entry parameters (tnx, tny, tnz)."""
    tn, tf = [], []
    for a, da in enumerate((dx, dy, dz)):
        t1, t2 = (lo[a] - o[a]) / da, (hi[a] - o[a]) / da
        tn.append(np.minimum(t1, t2))
        tf.append(np.maximum(t1, t2))
    tmax = np.minimum(tf[0], np.minimum(tf[1], tf[2]))  # y, z first: per row on a separable grid
    tmin = np.maximum(tn[0], np.maximum(tn[1], tn[2]))
    hit = (tmax >= tmin) & (tmin > 1e-6)
    return np.where(hit, tmin, np.inf), tmin, tn


def _hit_box(o, d, lo, hi):
    t, tmin, tn = _box_slabs(o, d[:, 0], d[:, 1], d[:, 2], lo, hi)
    hit = np.isfinite(t)
    axis = box_axis(*tn)
    n = np.zeros_like(d)
    rows = np.arange(len(d))
    n[rows, axis] = -np.sign(d[rows, axis])
    p = o + np.where(hit, tmin, 0.0)[:, None] * d
    return (t, n, *box_uv(p[:, 0], p[:, 1], p[:, 2], axis, lo, hi))


def box_axis(tnx, tny, tnz) -> np.ndarray:
    """Axis (0, 1, 2) of the face a ray enters a box through: the first largest entry parameter."""
    return np.where(tnx >= np.maximum(tny, tnz), 0, np.where(tny >= tnz, 1, 2))


def box_uv(px, py, pz, axis: np.ndarray, lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Surface coordinates (u, v) (n,) of hit points (px, py, pz) (n,) on the faces `axis` of box lo..hi."""
    rx, ry, rz = ((c - lo[a]) / (hi[a] - lo[a]) for a, c in enumerate((px, py, pz)))
    top = axis == 2
    u = np.where(top, rx, np.where(axis == 0, ry, rx))
    v = np.where(top, ry, rz)
    return u, np.where(top, -1.0 - np.maximum(np.abs(rx - 0.5), np.abs(ry - 0.5)) * 2, v)


def _cyl_depth(o, dx, dy, dz, cx, cy, z0, z1, r):
    """Vertical cylinder along rays by components (as `_box_slabs`): -> t (inf = miss), the side's
    parameter ts, whether the top disc is hit, its radial fraction squared rad2, the side hit height zs."""
    ox, oy = o[0] - cx, o[1] - cy
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - r * r
    disc = b * b - a * c
    ts = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    zs = o[2] + ts * dz
    side = (disc >= 0) & (zs >= z0) & (zs <= z1) & (ts > 1e-6)
    tt = (z1 - o[2]) / dz
    px, py = ox + tt * dx, oy + tt * dy
    rad2 = (px * px + py * py) / (r * r)
    top = (tt > 1e-6) & (rad2 <= 1.0)
    t = np.where(side, ts, np.inf)
    use_top = top & (tt < t)
    return np.where(use_top, tt, t), ts, use_top, rad2, zs


def _hit_cyl(o, d, cx, cy, z0, z1, r):
    dx, dy = d[:, 0], d[:, 1]
    t, ts, use_top, rad2, zs = _cyl_depth(o, dx, dy, d[:, 2], cx, cy, z0, z1, r)
    ox, oy = o[0] - cx, o[1] - cy
    sx, sy = ox + ts * dx, oy + ts * dy
    n = np.stack([sx / r, sy / r, np.zeros_like(sx)], 1)
    n[use_top] = (0.0, 0.0, 1.0)
    return t, n, cyl_u(sx, sy), cyl_v(use_top, rad2, zs, z0, z1)


def cyl_u(sx, sy) -> np.ndarray:
    """Surface coordinate u (angle / 2 pi) of side hit points (sx, sy) relative to a cylinder's axis."""
    return np.arctan2(sy, sx) / (2 * np.pi) + 0.5


def cyl_v(use_top, rad2, zs, z0, z1) -> np.ndarray:
    """Surface coordinate v of cylinder hits from `_cyl_depth`'s terms (top: -1 - radial fraction)."""
    return np.where(use_top, -1.0 - np.sqrt(rad2), (zs - z0) / (z1 - z0))


PATTERNS_WITH_U = ("vstripes", "checker", "dots", "woven")  # the others read only v (and "plain" only v < 0)


def _pattern(part: Part, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(n, 3) surface colour. v >= 0 on sides (height fraction); v = -1 - radial fraction on tops."""
    top, alt = v < 0, pattern_alt(part, u, v)
    col = np.where(alt[:, None], np.asarray(part.color2), np.asarray(part.color))
    if part.top is not None:
        col = np.where(top[:, None], np.asarray(part.top), col)
    return col


def pattern_alt(part: Part, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(n,) bool: where the surface shows the pattern colour `color2` (see `_pattern`)."""
    top, rad = v < 0, -1.0 - v
    p = part.pattern
    if p == "band":
        alt = ~top & (v > 0.28) & (v < 0.72)
    elif p == "stripes":
        alt = ~top & (np.floor(v * 6) % 2 == 1)
    elif p == "vstripes":
        alt = ~top & (np.floor(u * 8) % 2 == 1)
    elif p == "checker":
        alt = (np.floor(u * 4) + np.floor(np.where(top, rad, v) * 4)) % 2 == 1
    elif p == "dots":
        alt = ~top & (((u * 5) % 1 - 0.5) ** 2 + ((v * 3) % 1 - 0.5) ** 2 < 0.07)
    elif p == "topband":
        alt = top | (v > 0.74)
    elif p == "bowl":
        alt = top & (rad < 0.8)
    elif p == "plate":
        alt = top & (rad > 0.7) & (rad < 0.86)
    elif p == "woven":
        alt = (np.floor(u * 12) + np.floor(np.where(top, rad, v) * 6)) % 2 == 1
    else:
        alt = np.zeros(u.shape, bool)
    return alt


@lru_cache(maxsize=256)
def light_direction(style: Style) -> np.ndarray:
    """Unit light direction (read-only, cached per style)."""
    ld = np.asarray(style.light_dir, np.float64)
    ld = ld / np.linalg.norm(ld)
    ld.flags.writeable = False
    return ld


def _spot(style: Style, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Lamp falloff over the table: the lighting gradient of the scene."""
    r2 = (x - style.spot[0]) ** 2 + (y - style.spot[1]) ** 2
    return style.light * (1.2 - 0.8 * np.minimum(r2 / 1.0, 1.0))


def surface_light(style: Style, nrm: np.ndarray) -> np.ndarray:
    """nrm (n, 3) -> (n,) ambient plus Lambert factor of a body's surface (before the lamp falloff)."""
    return 0.42 + 0.62 * np.maximum(0.0, -(nrm @ light_direction(style)))


def cast_body(o, d, body: Body, base, style: Style) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast a body: d (n, 3) -> depth (n,) (inf = miss), shaded colour (n, 3) in [0, 1]."""
    best = np.full(len(d), np.inf)
    col = np.zeros((len(d), 3))
    nrm = np.zeros((len(d), 3))
    for part in body.parts:
        t, n, u, v = _hit_part(o, d, part, base)
        closer = t < best
        if not closer.any():
            continue
        best = np.where(closer, t, best)
        col[closer] = _pattern(part, u[closer], v[closer])
        nrm[closer] = n[closer]
    hit = np.isfinite(best)
    p = o + np.where(hit, best, 0.0)[:, None] * d
    shade = surface_light(style, nrm) * _spot(style, p[:, 0], p[:, 1])
    return best, col * shade[:, None] * np.asarray(style.tint)


def _box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    g = np.array(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij")).reshape(3, -1).T
    return lo + g * (hi - lo)


@lru_cache(maxsize=4096)
def body_extent(body: Body) -> np.ndarray:
    """(8, 3) corners of the body's bounding box relative to its base."""
    lo = np.array([min(p.dx - p.hx for p in body.parts), min(p.dy - p.hy for p in body.parts),
                   min(p.z0 for p in body.parts)])
    hi = np.array([max(p.dx + p.hx for p in body.parts), max(p.dy + p.hy for p in body.parts),
                   max(p.z1 for p in body.parts)])
    return _box_corners(lo, hi)


@lru_cache(maxsize=4096)
def part_extents(body: Body) -> np.ndarray:
    """(P, 8, 3) corners of each primitive's bounding box relative to the body's base."""
    return np.stack([_box_corners(*part_bounds(p, np.zeros(3))) for p in body.parts])


def pixel_boxes(cam: Camera, pts: np.ndarray, margin: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Pixel boxes of N point sets at once: pts (N, M, 3) -> (N, 4) int (r0, r1, c0, c1) clipped to
    the image, and (N,) bool: the box is not empty. A set with a point at or behind the camera plane
    covers the whole image (none if all are)."""
    n, m = pts.shape[:2]
    rc, z = cam.project(pts.reshape(-1, 3))
    rc, near = rc.reshape(n, m, 2), (z <= 1e-3).reshape(n, m)
    lo = np.maximum(np.floor(rc.min(1)).astype(np.int64) - margin, 0)  # (N, 2) row, col
    hi = np.minimum(np.ceil(rc.max(1)).astype(np.int64) + margin + 1, cam.size)
    partly = near.any(1)
    lo[partly], hi[partly] = 0, cam.size
    boxes = np.stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1]], 1)
    return boxes, ~near.all(1) & (lo < hi).all(1)


def pixel_box(cam: Camera, pts: np.ndarray, margin: int = 1) -> tuple[int, int, int, int] | None:
    """Pixel box (r0, r1, c0, c1) covering projected points, clipped to the image; None if empty."""
    boxes, ok = pixel_boxes(cam, np.asarray(pts, np.float64)[None], margin)
    return tuple(int(v) for v in boxes[0]) if ok[0] else None


# --- table, background, shadows -------------------------------------------------------------------
def _table_texture(style: Style, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    base = np.asarray(style.table_color)
    if style.table == "wood":
        grain = 0.06 * np.sin(55 * y + 4 * np.sin(9 * x)) + 0.01 * np.sin(170 * y + 2 * x)
        plank = np.where((x % 0.16) < 0.004, -0.08, 0.0)
        k = 1 + grain + plank
    elif style.table == "marble":
        k = 1 + 0.1 * np.sin(30 * (x + 0.4 * y) + 3 * np.sin(13 * y)) ** 8 * -1 + 0.04 * np.sin(90 * x * y)
    elif style.table == "cloth":
        k = 1 - 0.14 * ((np.floor(x / 0.05) + np.floor(y / 0.05)) % 2)
    else:
        k = np.ones_like(x)
    return base * k[..., None]


def lit_table(style: Style, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Table-top colour (..., 3) at table points (x, y), lit and before the tint."""
    lam = -light_direction(style)[2] * 0.62 + 0.42
    return _table_texture(style, x, y) * (lam * _spot(style, x, y))[..., None]


@dataclass
class TableImage:
    """The empty scene seen from one camera: colour, depth and the table point under each pixel."""

    rgb: np.ndarray  # (H, W, 3) float32 in [0, 1]
    depth: np.ndarray  # (H, W) float32
    xy: np.ndarray  # (H, W, 2) float32 table-plane point of each pixel (valid where on_table)
    on_table: np.ndarray  # (H, W) bool


def table_image(cam: Camera, style: Style) -> TableImage:
    d = cam.rays
    o = cam.pos
    t = -o[2] / np.minimum(d[..., 2], -1e-9)
    x, y = o[0] + t * d[..., 0], o[1] + t * d[..., 1]
    on = (d[..., 2] < 0) & (x >= TABLE_X[0]) & (x <= TABLE_X[1]) & (y >= TABLE_Y[0]) & (y <= TABLE_Y[1])
    rgb = lit_table(style, x, y)
    # the table's front edge, then the wall and floor behind and below it
    te = (TABLE_Y[0] - o[1]) / d[..., 1]
    ze, xe = o[2] + te * d[..., 2], o[0] + te * d[..., 0]
    edge = ~on & (te > 0) & (ze <= 0) & (ze >= -TABLE_EDGE) & (np.abs(xe) <= TABLE_X[1])
    tw = (1.6 - o[1]) / d[..., 1]
    zw = o[2] + tw * d[..., 2]
    wall = np.asarray(style.background) * (0.75 + 0.35 * np.clip(zw, 0, 1))[..., None]
    floor = np.full(x.shape + (3,), 0.22)
    back = np.where((zw > -0.7)[..., None], wall, floor) * style.light
    rgb = np.where(on[..., None], rgb, np.where(edge[..., None], np.asarray(style.table_color) * 0.45, back))
    depth = np.where(on, t, np.where(edge, te, np.maximum(tw, 0)))
    rgb = rgb * np.asarray(style.tint)
    return TableImage(np.clip(rgb, 0, 1).astype(np.float32), depth.astype(np.float32),
                      np.stack([x, y], -1).astype(np.float32), on)


def shadow_segment(style: Style, x: float, y: float, z0: float, z1: float, r: float):
    """Where the shadow of an upright column (footprint radius r, heights z0..z1) falls on the table:
    the segment a -> b (2,) of shadow centres and the world box lo, hi (2,) outside which it is 1."""
    ld = light_direction(style)
    s = ld[:2] / -ld[2]
    a, b = np.array([x, y]) + s * z0, np.array([x, y]) + s * z1
    return a, b, np.minimum(a, b) - r - 0.01, np.maximum(a, b) + r + 0.01


def shadow_box(cam: Camera, style: Style, x: float, y: float, z0: float, z1: float, r: float):
    """The shadow segment a -> b of a column and the pixel box around its world box."""
    a, b, lo, hi = shadow_segment(style, x, y, z0, z1, r)
    corners = np.array([[lo[0], lo[1], 0], [lo[0], hi[1], 0], [hi[0], lo[1], 0], [hi[0], hi[1], 0]])
    return a, b, pixel_box(cam, corners, 0)


def shadow_factor(xy: np.ndarray, a: np.ndarray, b: np.ndarray, r: float) -> np.ndarray:
    """xy (..., 2) table points -> brightness factor (...,) in [1 - SHADOW, 1], soft-edged."""
    ab = b - a
    w = np.clip(((xy - a) @ ab) / max(float(ab @ ab), 1e-12), 0, 1)
    dist = np.linalg.norm(xy - (a + w[..., None] * ab), axis=-1)
    return 1.0 - SHADOW * np.clip((r + 0.006 - dist) / 0.012, 0, 1)


def body_shadow(body: Body, base: np.ndarray) -> tuple[float, float, float, float, float]:
    """(x, y, z_bottom, z_top, radius) of the column that stands in for a body's shadow caster."""
    lo, hi = body_extent(body)[0], body_extent(body)[-1]
    r = 0.5 * (min(hi[0] - lo[0], hi[1] - lo[1]) + 0.5 * abs((hi[0] - lo[0]) - (hi[1] - lo[1]))) * 0.95
    return base[0], base[1], base[2] + max(lo[2], 0.0), base[2] + hi[2], r


# --- the gripper -----------------------------------------------------------------------------------
ARM_TOP = 0.55  # the forearm reaches this far above the grip point: above the camera, out of the image top
ARM_RADIUS = 0.05


def gripper_body(opening: float) -> Body:
    """Two fingers that separate along x, a palm, a wrist, the hand's housing and the robot's forearm
    (a white column up to ARM_TOP, out of the top of the main camera's image, as LIBERO's agentview
    shows the Panda arm and not only its gripper); the base is the grip point."""
    half = opening * MAX_WIDTH / 2
    dark, light, metal = (0.2, 0.2, 0.22), (0.8, 0.8, 0.82), (0.9, 0.9, 0.92)
    white, joint = (0.93, 0.93, 0.94), (0.3, 0.3, 0.32)
    parts = (
        Part("box", -(half + 0.005), 0, -FINGER_BELOW, FINGER_TOP, 0.005, 0.01, dark, dark),
        Part("box", half + 0.005, 0, -FINGER_BELOW, FINGER_TOP, 0.005, 0.01, dark, dark),
        Part("box", 0, 0, FINGER_TOP, FINGER_TOP + 0.014, MAX_WIDTH / 2 + 0.01, 0.016, light, light),
        Part("cyl", 0, 0, FINGER_TOP + 0.014, 0.1, 0.018, 0.018, metal, (0.35, 0.35, 0.38), "band"),
        Part("box", 0, 0, 0.1, 0.15, 0.05, 0.04, white, white),
        Part("cyl", 0, 0, 0.15, ARM_TOP, ARM_RADIUS, ARM_RADIUS, white, joint, "plain", joint),
    )
    return Body("gripper", parts, half, 0.01, ARM_TOP + FINGER_BELOW, 0.06, movable=False)


def gripper_shadow(eef: np.ndarray) -> tuple[float, float, float, float, float]:
    """The column that stands in for the gripper's shadow caster (fingers to wrist; the forearm's
    shadow is left out: it would fall mostly off the table's visible part)."""
    return eef[0], eef[1], eef[2] - FINGER_BELOW, eef[2] + 0.1, 0.024


def render_full(cam: Camera, bodies: list[Body], base: np.ndarray, style: Style, eef: np.ndarray,
                opening: float, shadows: bool = True, fingers_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the whole scene from `cam`: (H, W, 3) uint8 and the (H, W) uint8 id mask.
    fingers_only: draw just the gripper's fingers (the eye-in-hand camera sits on the palm)."""
    tab = table_image(cam, style)
    rgb, depth = tab.rgb.copy(), tab.depth.copy()
    ids = np.zeros(depth.shape, np.uint8)
    items = [(k + 1, b, base[k]) for k, b in enumerate(bodies)]
    if fingers_only:  # fixed in the camera's frame: one cached layer per opening level
        fd, fc = _wrist_fingers(cam.size, style, int(round(opening * 10)))
        m = fd < depth
        rgb[m], depth[m], ids[m] = fc[m], fd[m], GRIPPER_ID
    else:
        items.append((GRIPPER_ID, gripper_body(opening), eef))
    if shadows:
        for i, b, p in items:
            shade_table(cam, style, tab, rgb, ids, gripper_shadow(p) if i == GRIPPER_ID else body_shadow(b, p))
    for i, b, p in items:
        box = pixel_box(cam, body_extent(b) + p)
        if box is None:
            continue
        r0, r1, c0, c1 = box
        t, col = cast_body(cam.pos, cam.rays[r0:r1, c0:c1].reshape(-1, 3), b, p, style)
        t, col = t.reshape(r1 - r0, c1 - c0), col.reshape(r1 - r0, c1 - c0, 3)
        m = t < depth[r0:r1, c0:c1]
        rgb[r0:r1, c0:c1][m] = col[m]
        depth[r0:r1, c0:c1][m] = t[m]
        ids[r0:r1, c0:c1][m] = i
    return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8), ids


def shade_table(cam, style, tab: TableImage, rgb, ids, column) -> None:
    """Darken table pixels (of a float or uint8 image) under a body's shadow, in place."""
    x, y, z0, z1, r = column
    a, b, box = shadow_box(cam, style, x, y, z0, z1, r)
    if box is None:
        return
    r0, r1, c0, c1 = box
    f = shadow_factor(tab.xy[r0:r1, c0:c1], a, b, r)
    f = np.where(tab.on_table[r0:r1, c0:c1] & (ids[r0:r1, c0:c1] == 0), f, 1.0)
    sub = rgb[r0:r1, c0:c1]
    if sub.dtype == np.uint8:
        sub[:] = (sub * f[..., None].astype(np.float32)).astype(np.uint8)
    else:
        sub *= f[..., None].astype(sub.dtype)
