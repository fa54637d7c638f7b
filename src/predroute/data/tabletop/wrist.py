"""The fast path of the eye-in-hand (wrist) camera, which moves with the end effector every step.

The camera never rotates (`render.wrist_camera`) and its right axis is the world x axis (it looks
down, tilted 5.7 degrees towards the main camera), so a pixel ray's x component depends only on its
column and its y, z components only on its row (`_wrist_rays` checks this). The tests along rows
and columns then separate:

- the table: the table point of pixel (i, j) is (o_x + t_i X_j, o_y + t_i Y_i), t_i = -o_z / Z_i
  (also its depth, a function of the row alone). Its colour is looked up (nearest texel, 1 mm) in a
  world-space map of the lit table top, into which the resting bodies' shadows are baked once per
  change of the resting set (a grasp, a release, a landing); a held or falling body's shadow is
  overlaid on the map for the frame's lookup (a rigid shape, computed once);
- the fingers are fixed in the camera frame: one cached layer per opening level
  (`render._wrist_fingers`, the same one the reference draws);
- a body is cast only if its bounding box projects into the image, each primitive only inside its
  own pixel box, first for depth alone (the arithmetic of `render._box_slabs` and `_cyl_depth` on a
  separable grid: the terms of one ray component once per column or row of the box), then shaded with
  the reference terms (`box_axis`, `box_uv`, `cyl_u`, `cyl_v`, `pattern_alt`, the Lambert and lamp
  factors) on the pixels it covers. A held body keeps its pose relative to the camera, so its cast is
  kept while it is held; only the lamp falloff, a function of the world point, is applied per frame;
- `render_many` does this for the frames of many episodes at once (the evaluator's live episodes):
  all their bodies' primitives in one ragged flat pass, then the frames composited together, body by
  body. `WristRenderer.render` is the same call with one frame, so a frame's bytes do not depend on
  which frames share the call.

A frame whose view leaves the table top (its edge, the wall, the floor) takes the reference table
layer (`render.table_image`, `shade_table`). `render.render_full(..., fingers_only=True)` stays the
reference; tests/test_tabletop_wrist.py states the tolerance of this path against it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from types import SimpleNamespace

import numpy as np

from predroute.data.tabletop.render import (
    GRIPPER_ID,
    PATTERNS_WITH_U,
    TABLE_X,
    TABLE_Y,
    WRIST_OFFSET,
    Camera,
    Style,
    _spot,
    _wrist_fingers,
    _wrist_template,
    body_extent,
    body_shadow,
    box_axis,
    box_uv,
    cyl_u,
    cyl_v,
    light_direction,
    lit_table,
    part_extents,
    pattern_alt,
    pixel_boxes,
    shade_table,
    shadow_factor,
    shadow_segment,
    table_image,
    wrist_camera,
)
from predroute.data.tabletop.world import Body

TEXEL = 0.001  # metres per texel of the table map (a wrist pixel spans 0.8 mm or more at 128 x 128)
NX = int(round((TABLE_X[1] - TABLE_X[0]) / TEXEL)) + 1  # texels; the last row and column sit on the far edges
NY = int(round((TABLE_Y[1] - TABLE_Y[0]) / TEXEL)) + 1


@lru_cache(maxsize=16)
def _wrist_rays(size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(W,) x components per column, (H,) y and z components per row of the wrist camera's rays."""
    d = _wrist_template(size).rays
    x, y, z = d[0, :, 0], d[:, 0, 1], d[:, 0, 2]
    if not ((d[..., 0] == x).all() and (d[..., 1] == y[:, None]).all() and (d[..., 2] == z[:, None]).all()):
        raise RuntimeError("wrist camera: rays do not separate into rows and columns (has it been rotated?)")
    return x, y, z


def _quantize(rgb: np.ndarray) -> np.ndarray:
    """Float colour (..., 3) -> uint8, rounded as `render_full` rounds (through float32)."""
    return (np.clip(rgb.astype(np.float32), 0, 1) * 255 + 0.5).astype(np.uint8)


def _packed(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 -> flat (n,) uint32 pixels, R | G << 8 | B << 16 (images are handled so: numpy
    is slow on arrays whose last axis has three elements)."""
    out = np.zeros(rgb.shape[:-1] + (4,), np.uint8)
    out[..., :3] = rgb
    return out.view(np.uint32).reshape(-1)


def _pack_planes(v: np.ndarray) -> np.ndarray:
    """(3, n) float32 colour already scaled to [0, 255.5) and offset by 0.5 -> (n,) packed uint32."""
    u = v.astype(np.uint32)
    np.left_shift(u[1], 8, out=u[1])
    np.left_shift(u[2], 16, out=u[2])
    return u[0] | u[1] | u[2]


def _unpack(img: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """(n,) packed uint32 -> (*shape, 3) uint8 with prod(shape) = n (three strided byte copies: the fast
    way in numpy)."""
    b = img.view(np.uint8)
    out = np.empty(img.size * 3, np.uint8)
    out[0::3], out[1::3], out[2::3] = b[0::4], b[1::4], b[2::4]
    return out.reshape(*shape, 3)


def _texel_centres(iy0: int, iy1: int, ix0: int, ix1: int) -> tuple[np.ndarray, np.ndarray]:
    """World (x, y) of the centres of texels [iy0, iy1) x [ix0, ix1): (h, w) each, float64."""
    xs = TABLE_X[0] + (np.arange(ix0, ix1) + 0.5) * TEXEL
    ys = TABLE_Y[0] + (np.arange(iy0, iy1) + 0.5) * TEXEL
    return np.broadcast_to(xs, (iy1 - iy0, ix1 - ix0)), np.broadcast_to(ys[:, None], (iy1 - iy0, ix1 - ix0))


def _texels(style: Style, iy0: int, iy1: int, ix0: int, ix1: int) -> np.ndarray:
    """The lit table over a texel window as (h, w, 3) uint8: `table_image`'s arithmetic at the texel centres."""
    x, y = _texel_centres(iy0, iy1, ix0, ix1)
    return _quantize(np.clip(lit_table(style, x, y) * np.asarray(style.tint), 0, 1))


@lru_cache(maxsize=4)
def _table_map(style: Style) -> np.ndarray:
    """(NY, NX, 4) uint8 map of the lit, shadowless table top (RGB and a zero byte), read-only."""
    tex = np.zeros((NY, NX, 4), np.uint8)
    for iy in range(0, NY, 250):  # in strips: bounded temporaries
        tex[iy:iy + 250, :, :3] = _texels(style, iy, min(iy + 250, NY), 0, NX)
    tex.flags.writeable = False
    return tex


def _texel_window(lo: np.ndarray, hi: np.ndarray) -> tuple[int, int, int, int] | None:
    """Texel window (iy0, iy1, ix0, ix1) covering the world box lo..hi (2,), clipped; None if off the map."""
    ix0, iy0 = (int(np.floor((lo[k] - org) / TEXEL)) for k, org in ((0, TABLE_X[0]), (1, TABLE_Y[0])))
    ix1, iy1 = (int(np.ceil((hi[k] - org) / TEXEL)) + 1 for k, org in ((0, TABLE_X[0]), (1, TABLE_Y[0])))
    ix0, iy0, ix1, iy1 = max(ix0, 0), max(iy0, 0), min(ix1, NX), min(iy1, NY)
    return None if ix0 >= ix1 or iy0 >= iy1 else (iy0, iy1, ix0, ix1)


@dataclass
class _Cast:
    """A body cast from one pose relative to the camera: the pixels it covers, before the lamp falloff."""

    key: tuple  # (body id, rounded position relative to the camera)
    pix: np.ndarray  # (n,) flat pixel indices into the image
    depth: np.ndarray  # (n,) float64 ray parameter (z-depth)
    offset: np.ndarray  # (2, n) hit point minus camera position, x and y
    color: np.ndarray  # (3, n) float32 surface colour (pattern) times the tint, times 255
    light: np.ndarray  # (n,) ambient + Lambert factor


def _box_corners(bodies: list[Body]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bounding-box corners relative to the base of every body, then of every primitive:
    -> (K + P, 8, 3), the body of each row (K + P,), and where each body's primitives start (K + 1,)."""
    parts = [part_extents(b) for b in bodies]
    starts = len(bodies) + np.concatenate([[0], np.cumsum([len(p) for p in parts])])
    owner = np.concatenate([np.arange(len(bodies))] + [np.full(len(p), k) for k, p in enumerate(parts)])
    return np.concatenate([np.stack([body_extent(b) for b in bodies]), *parts]), owner, starts


def _colour(part, alt: np.ndarray | None, top: np.ndarray) -> np.ndarray:
    """(3, m) surface colour, `_pattern`'s result laid out planar: alt (m,) where the pattern colour
    shows (None: nowhere), top (m,) the top faces."""
    col = np.asarray(part.color, np.float32)[:, None]
    if alt is not None:
        col = np.where(alt, np.asarray(part.color2, np.float32)[:, None], col)
    if part.top is not None:
        col = np.where(top, np.asarray(part.top, np.float32)[:, None], col)
    return np.broadcast_to(col, (3, len(top)))


class WristRenderer:
    """The wrist camera for one episode. `render(world)` -> ((H, W, 3) uint8, (H, W) uint8 ids);
    `cam` is the camera of the last frame (its `project` gives the wrist ground truth)."""

    def __init__(self, size: int, style: Style):
        self.size, self.style = int(size), style
        self.rays = _wrist_rays(self.size)
        x, y, z = self.rays
        ld = light_direction(style)
        # Lambert term of a box face met through the x, y or z slab: the face looks back along the ray
        self._lam = (np.maximum(0.0, np.sign(x) * ld[0]), np.maximum(0.0, np.sign(y) * ld[1]),
                     np.maximum(0.0, np.sign(z) * ld[2]))
        self._z_down = np.minimum(z, -1e-9)  # as `table_image` guards it
        self._tex = _table_map(style).copy()  # this episode's map, with its resting shadows baked in
        self._tex32 = self._tex.view(np.uint32).reshape(-1)
        self._tex_rows = self._tex.reshape(NY, NX * 4)  # byte rows, for shadow overlays
        self._tint255 = np.asarray(style.tint, np.float32)[:, None] * np.float32(255)
        self._overlays: dict[tuple, tuple] = {}  # moving shadow shape -> its factor over texel offsets
        self._baked: dict[tuple, tuple] = {}  # rest shadow key -> (texel window, (a, b, r), (lo, hi))
        self._version = None
        self._fingers: dict[int, tuple] = {}
        self._casts: dict[int, _Cast] = {}
        self._extents: tuple | None = None  # (the bodies list, *_box_corners(it))

    # --- the table ---------------------------------------------------------------------------------
    def _bake_shadows(self, world) -> None:
        """Bake the resting bodies' shadows into the map: redo every window whose shadows changed,
        from the shadowless map (the product of the factors, then one more rounding)."""
        moving = set(world.moving())
        now = {}
        for k, body in enumerate(world.bodies):
            if k in moving:
                continue
            x, y, z0, z1, r = body_shadow(body, world.base[k])
            a, b, lo, hi = shadow_segment(self.style, x, y, z0, z1, r)
            now[(k, *np.round([x, y, z0, z1, r], 9))] = (_texel_window(lo, hi), (a, b, r), (lo, hi))
        changed = [v for key, v in {**self._baked, **now}.items() if (key in now) != (key in self._baked)]
        for win, _, _ in changed:
            if win is None:
                continue
            iy0, iy1, ix0, ix1 = win
            x0, y0 = TABLE_X[0] + ix0 * TEXEL, TABLE_Y[0] + iy0 * TEXEL
            x1, y1 = TABLE_X[0] + ix1 * TEXEL, TABLE_Y[0] + iy1 * TEXEL
            f = np.ones((iy1 - iy0, ix1 - ix0), np.float32)
            xy = None
            for _, (a, b, r), (lo, hi) in now.values():
                if lo[0] < x1 and hi[0] > x0 and lo[1] < y1 and hi[1] > y0:
                    xy = np.stack(_texel_centres(iy0, iy1, ix0, ix1), -1).astype(np.float32) if xy is None else xy
                    f *= shadow_factor(xy, a, b, r).astype(np.float32)
            clean = _table_map(self.style)[iy0:iy1, ix0:ix1].reshape(iy1 - iy0, -1)  # byte rows
            self._tex_rows[iy0:iy1, 4 * ix0:4 * ix1] = clean * np.repeat(f, 4, axis=1) + np.float32(0.5)
        self._baked = now

    def _inside_table(self, o: np.ndarray, t_row: np.ndarray) -> bool:
        """Whether every pixel's table point lies on the table top: the corner pixels bound them
        (x grows along a row, y is monotonic down the columns)."""
        x, y, _ = self.rays
        tmax = max(t_row[0], t_row[-1])
        y0, y1 = o[1] + t_row[0] * y[0], o[1] + t_row[-1] * y[-1]
        return bool(o[0] + tmax * x[0] >= TABLE_X[0] and o[0] + tmax * x[-1] <= TABLE_X[1]
                    and TABLE_Y[0] <= min(y0, y1) and max(y0, y1) <= TABLE_Y[1])

    def _table_from_map(self, o: np.ndarray, t_row: np.ndarray) -> np.ndarray:
        """(H*W,) packed table layer of a view inside the table top, from the map (nearest texel)."""
        x, y, _ = self.rays
        row = np.floor((o[1] + t_row * y - TABLE_Y[0]) / TEXEL) * NX + (o[0] - TABLE_X[0]) / TEXEL
        idx = np.multiply.outer(t_row / TEXEL, x)
        idx += row[:, None]
        return self._tex32.take(idx.astype(np.intp).reshape(-1))

    def _overlay(self, column) -> tuple:
        """Darken the map under a held or falling body's shadow; -> what `_restore` puts back.
        The shadow is a rigid shape on the table that moves with its column: its factor over texel
        offsets from the texel nearest the shadow's start is computed once per shape."""
        x, y, z0, z1, r = column
        a, b, lo, hi = shadow_segment(self.style, x, y, z0, z1, r)
        key = tuple(np.round([*(b - a), a[0] - lo[0], a[1] - lo[1], hi[0] - a[0], hi[1] - a[1], r], 9))
        if key not in self._overlays:
            before = np.ceil((a - lo) / TEXEL).astype(int) + 1  # texels before the start, (x, y)
            after = np.ceil((hi - a) / TEXEL).astype(int) + 1
            ox = np.arange(-before[0], after[0] + 1) * TEXEL
            oy = np.arange(-before[1], after[1] + 1) * TEXEL
            xy = np.stack(np.broadcast_arrays(ox[None, :], oy[:, None]), -1).astype(np.float32)
            f = shadow_factor(xy, np.zeros(2), b - a, r).astype(np.float32)
            self._overlays[key] = (before, np.repeat(f, 4, axis=1))  # one factor per byte
        before, f = self._overlays[key]
        ia = np.floor((a - (TABLE_X[0], TABLE_Y[0])) / TEXEL).astype(int) - before  # window start (x, y)
        h, w4 = f.shape
        i0, j0 = max(ia[1], 0), max(ia[0], 0)
        i1, j1 = min(ia[1] + h, NY), min(ia[0] + w4 // 4, NX)
        if i0 >= i1 or j0 >= j1:
            return None
        win = (slice(i0, i1), slice(4 * j0, 4 * j1))
        old = self._tex_rows[win].copy()
        sub = f[i0 - ia[1]:i1 - ia[1], 4 * (j0 - ia[0]):4 * (j1 - ia[0])]
        self._tex_rows[win] = old * sub + np.float32(0.5)
        return win, old

    def _restore(self, saved) -> None:
        if saved is not None:
            self._tex_rows[saved[0]] = saved[1]

    def _table(self, world, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
        """-> (H*W,) packed colour and (H*W,) float32 depth of the table layer with its shadows."""
        o = cam.pos
        t_row = -o[2] / self._z_down
        if world.version != self._version:
            self._bake_shadows(world)
            self._version = world.version
        if not self._inside_table(o, t_row):  # rare: the reference table layer
            tab = table_image(cam, self.style)
            rgb, ids = tab.rgb.copy(), np.zeros((self.size, self.size), np.uint8)
            for k, body in enumerate(world.bodies):
                shade_table(cam, self.style, tab, rgb, ids, body_shadow(body, world.base[k]))
            return _packed(_quantize(rgb)), tab.depth.reshape(-1).copy()
        saved = [self._overlay(body_shadow(world.bodies[k], world.base[k])) for k in world.moving()]
        img = self._table_from_map(o, t_row)
        for sv in saved[::-1]:
            self._restore(sv)
        return img, np.repeat(t_row.astype(np.float32), self.size)

    # --- fingers and bodies ------------------------------------------------------------------------
    def _finger_layer(self, level: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(n,) flat pixels, (n,) float32 depth, (n,) packed colour of the fingers at opening level/10."""
        if level not in self._fingers:
            fd, fc = _wrist_fingers(self.size, self.style, level)
            pix = np.flatnonzero(np.isfinite(fd))
            self._fingers[level] = (pix, fd.reshape(-1)[pix], _packed(_quantize(fc.reshape(-1, 3)[pix])))
        return self._fingers[level]

    def _setup(self, world) -> tuple:
        """The frame's camera, its table and finger layers (flat packed colour, float32 depth, ids) and the
        bodies to draw: (k, base, pixel boxes (1 + P, 4): the body's, then its primitives' clipped to it)."""
        self.cam = cam = wrist_camera(world.eef, self.size)
        img, zbuf = self._table(world, cam)
        ids = np.zeros(self.size * self.size, np.uint8)
        pix, fd, fc = self._finger_layer(int(round(world.opening * 10)))
        m = fd < zbuf[pix]
        zbuf[pix[m]], img[pix[m]], ids[pix[m]] = fd[m], fc[m], GRIPPER_ID
        if self._extents is None or self._extents[0] is not world.bodies:
            self._extents = (world.bodies, *_box_corners(world.bodies))
        _, corners, owner, starts = self._extents
        boxes, ok = pixel_boxes(cam, corners + world.base[owner][:, None], 1)  # bodies, then primitives
        boxes[~ok] = 0
        k_bodies = len(world.bodies)
        prim = boxes[k_bodies:]  # primitives inside their body's box
        outer = boxes[owner[k_bodies:]]
        prim[:, 0::2] = np.maximum(prim[:, 0::2], outer[:, 0::2])
        prim[:, 1::2] = np.minimum(prim[:, 1::2], outer[:, 1::2])
        draw = [(int(k), world.base[k], boxes[[k, *range(starts[k], starts[k + 1])]])
                for k in np.flatnonzero(ok[:k_bodies])]
        return cam, img, zbuf, ids, draw

    def render(self, world) -> tuple[np.ndarray, np.ndarray]:
        """-> (H, W, 3) uint8 frame and (H, W) uint8 id mask (0 table, k + 1 body k, GRIPPER_ID)."""
        return render_many([self], [world])[0]


def render_many(renderers, worlds) -> list[tuple[np.ndarray, np.ndarray]]:
    """The wrist frames of B episodes at once (each renderer with its own episode's world): the frames
    each `WristRenderer.render` gives, which is this with B = 1. Every body to cast in any of the frames
    is cast in one flat pass over all their pixels, and the frames are composited together, so the
    per-body work is a few numpy calls per frame batch rather than per body (the evaluator observes
    its live episodes together). The arithmetic is the single-frame cast's, element by element, so the
    frames do not depend on which episodes share the call (tests/test_tabletop_wrist.py)."""
    if len(renderers) != len(worlds):
        raise ValueError(f"render_many: {len(renderers)} renderers for {len(worlds)} worlds")
    if not renderers:
        return []
    size = renderers[0].size
    if any(r.size != size for r in renderers):
        raise ValueError("render_many: every renderer must have the same image size")
    hw = size * size
    frames = [r._setup(w) for r, w in zip(renderers, worlds, strict=True)]
    jobs, drawn = [], []  # bodies to cast: (frame, k, key, base, o, boxes); what each frame draws
    for i, (r, (cam, _, _, _, draw)) in enumerate(zip(renderers, frames, strict=True)):
        o = cam.pos
        for k, base, boxes in draw:
            key = (id(worlds[i].bodies[k]), tuple(np.round(base - o, 9)))
            cast = r._casts.get(k)
            if cast is None or cast.key != key:
                jobs.append((i, k, key, base, o, boxes))
            drawn.append((i, k))
    if jobs:
        for (i, k, _, _, _, _), cast in zip(jobs, _cast_many(renderers, worlds, jobs), strict=True):
            renderers[i]._casts[k] = cast
    img = np.concatenate([f[1] for f in frames])
    zbuf = np.concatenate([f[2] for f in frames])
    ids = np.concatenate([f[3] for f in frames])
    if drawn:
        _composite(renderers, frames, drawn, hw, img, ids, zbuf)
    rgb = _unpack(img, (len(renderers), size, size))
    ids = ids.reshape(len(renderers), size, size)
    return [(rgb[i], ids[i]) for i in range(len(renderers))]


_PATTERN_NAMES: list[str] = ["plain"]  # pattern code -> name (code 0 is plain), grown as patterns appear


@lru_cache(maxsize=4096)
def _body_rows(body: Body) -> tuple[np.ndarray, ...]:
    """A body's primitives as numbers, one row each: (P, 7) float64 (is box, dx, dy, z0, z1, hx, hy),
    (P, 3) float32 colour, colour2 and top colour (zeros if none), (P,) has a top colour, (P,) pattern code."""
    geo = np.array([(p.kind == "box", p.dx, p.dy, p.z0, p.z1, p.hx, p.hy) for p in body.parts], np.float64)
    col, col2, top = (np.array([getattr(p, f) if getattr(p, f) is not None else (0.0, 0.0, 0.0) for p in body.parts],
                               np.float32) for f in ("color", "color2", "top"))
    for p in body.parts:
        if p.pattern not in _PATTERN_NAMES:
            _PATTERN_NAMES.append(p.pattern)
    code = np.array([_PATTERN_NAMES.index(p.pattern) for p in body.parts], np.int64)
    return geo, col, col2, top, np.array([p.top is not None for p in body.parts]), code


@lru_cache(maxsize=64)
def _pattern_part(pattern: str) -> SimpleNamespace:
    """A stand-in part for `pattern_alt`, which reads only the pattern's name."""
    return SimpleNamespace(pattern=pattern)


class _Prims:
    """The primitives to cast in one call, one row each (each with a non-empty pixel box): their job and
    place in the body, pixel box, placed geometry (`part_frame` / `part_bounds` arithmetic), appearance."""

    def __init__(self, renderers, worlds, jobs):
        rows = [_body_rows(worlds[i].bodies[k]) for i, k, *_ in jobs]
        counts = np.array([len(r[0]) for r in rows], np.int64)
        job = np.repeat(np.arange(len(jobs)), counts)
        box = np.concatenate([b[1:] for *_, b in jobs]).astype(np.int64)  # a0, a1, b0, b1
        keep = np.flatnonzero((box[:, 0] < box[:, 1]) & (box[:, 2] < box[:, 3]))
        self.n = len(keep)
        self.job, self.box = job[keep], box[keep]
        self.index = (np.arange(len(job)) - np.repeat(np.cumsum(counts) - counts, counts))[keep]
        geo, self.color, self.color2, self.top, self.has_top, self.pattern = (
            np.concatenate([r[m] for r in rows])[keep] for m in range(6))
        self.frame = np.array([j[0] for j in jobs], np.int64)[self.job]
        self.is_box = geo[:, 0] > 0
        dx, dy, z0, z1, self.hx, hy = geo[:, 1:].T
        base = np.array([j[3] for j in jobs])[self.job]
        self.o = np.array([j[4] for j in jobs])[self.job]
        self.cx, self.cy = base[:, 0] + dx, base[:, 1] + dy  # part_frame
        self.z0, self.z1 = base[:, 2] + z0, base[:, 2] + z1
        self.lo = np.stack([self.cx - self.hx, self.cy - hy, self.z0], 1)  # part_bounds
        self.hi = np.stack([self.cx + self.hx, self.cy + hy, self.z1], 1)
        self.ld = np.array([light_direction(r.style) for r in renderers])[self.frame]


def _cast_many(renderers, worlds, jobs) -> list[_Cast]:
    """Cast every job's body (render_many): the depth of each primitive inside its pixel box, the nearest
    primitive per pixel of the body's box (the first on ties), then the reference shading terms
    (box_axis, box_uv, cyl_u, cyl_v, pattern_alt, the Lambert term) on the pixels each primitive wins.
    The primitives of all jobs share one flat array per term; per-pixel arrays are planar ((3, n))."""
    x, y, z = renderers[0].rays
    prims = _Prims(renderers, worlds, jobs)
    body = np.array([b[0] for *_, b in jobs], np.int64)  # each job's body box r0, r1, c0, c1
    bh, bw = body[:, 1] - body[:, 0], body[:, 3] - body[:, 2]
    buf_start = np.concatenate([[0], np.cumsum(bw * bh)])  # one flat buffer per job over its body box
    best = np.full(int(buf_start[-1]), np.inf)
    src = np.full(len(best), -1, np.int64)  # the primitive pixel that holds each cell
    if prims.n:
        ph, pw = prims.box[:, 1] - prims.box[:, 0], prims.box[:, 3] - prims.box[:, 2]
        n = ph * pw
        pid = np.repeat(np.arange(prims.n), n)
        local = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
        w = pw[pid]
        lr = local // w
        rr = prims.box[pid, 0] + lr
        cc = prims.box[pid, 2] + (local - lr * w)
        job = prims.job[pid]
        cell = buf_start[job] + (rr - body[job, 0]) * bw[job] + (cc - body[job, 2])
        t, terms = _prim_depths(prims, pid, rr, cc, x, y, z)
        order = prims.index[pid]
        for q in range(int(order.max()) + 1):  # primitives in body order: the first nearest wins
            sel = np.flatnonzero(order == q)
            g, tq = cell[sel], t[sel]
            closer = tq < best[g]
            best[g[closer]] = tq[closer]
            src[g[closer]] = sel[closer]
    won = np.flatnonzero(best < np.inf)
    counts = np.diff(np.searchsorted(won, buf_start))
    if not len(won):
        return [_Cast(key, np.zeros(0, np.intp), np.zeros(0), np.zeros((2, 0)), np.zeros((3, 0), np.float32),
                      np.zeros(0)) for _, _, key, *_ in jobs]
    p = src[won]
    prim, rows, cols, depth = pid[p], rr[p], cc[p], best[won]
    off = np.stack([depth * x[cols], depth * y[rows]])  # (2, n) hit point - camera, x and y
    color, lam = _prim_shading(prims, prim, p, rows, cols, depth, terms, x, y, z)
    color *= np.concatenate([r._tint255 for r in renderers], 1)[:, prims.frame[prim]]
    light = 0.42 + 0.62 * lam
    pix = rows * renderers[0].size + cols
    ends = np.cumsum(counts).tolist()
    return [_Cast(key, pix[a:b].copy(), depth[a:b].copy(), off[:, a:b].copy(), color[:, a:b].copy(), light[a:b].copy())
            for (_, _, key, *_), a, b in zip(jobs, [0, *ends[:-1]], ends, strict=True)]


def _ragged(starts: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For runs [starts[i], starts[i] + counts[i]) laid end to end: (run index, value) of each element,
    and per run the offset that takes a value to its element's index (index = value + offset)."""
    run = np.repeat(np.arange(len(counts)), counts)
    offset = np.cumsum(counts) - counts - starts
    return run, np.arange(int(counts.sum())) - np.repeat(offset, counts), offset


def _prim_depths(prims: _Prims, pid, rr, cc, x, y, z) -> tuple[np.ndarray, dict]:
    """Depth (inf = miss) of each primitive pixel and the terms the shading reads. The arithmetic is
    `_box_slabs`'s and `_cyl_depth`'s on a separable grid (the original per-primitive cast's), laid out
    ragged: the terms of one ray component are computed once per column or row of a primitive's pixel
    box, then read per pixel ("ci", "ri": each pixel's column and row entry; box entry parameters
    "tn0" per column, "tn1", "tn2" per row; the cylinders' "ts", "use_top", "rad2", "zs" per pixel)."""
    a0, a1, b0, b1 = prims.box.T
    col_prim, col, col_off = _ragged(b0, b1 - b0)  # one entry per (primitive, column of its box)
    row_prim, row, row_off = _ragged(a0, a1 - a0)
    n_pix = (a1 - a0) * (b1 - b0)
    ci = np.repeat(col_off, n_pix) + cc  # each pixel's column entry
    ri = np.repeat(row_off, n_pix) + rr
    o, lo, hi = prims.o, prims.lo, prims.hi
    dx, dy, dz = x[col], y[row], z[row]  # ray components per column / row entry
    n = len(pid)
    t = np.empty(n)
    terms = {"ci": ci, "ri": ri}
    is_box = prims.is_box[pid]
    sel = np.flatnonzero(is_box)
    if len(sel):  # _box_slabs: x terms per column, y and z terms per row
        t1, t2 = (lo[col_prim, 0] - o[col_prim, 0]) / dx, (hi[col_prim, 0] - o[col_prim, 0]) / dx
        tn0, tf0 = np.minimum(t1, t2), np.maximum(t1, t2)
        t1, t2 = (lo[row_prim, 1] - o[row_prim, 1]) / dy, (hi[row_prim, 1] - o[row_prim, 1]) / dy
        tn1, tf1 = np.minimum(t1, t2), np.maximum(t1, t2)
        t1, t2 = (lo[row_prim, 2] - o[row_prim, 2]) / dz, (hi[row_prim, 2] - o[row_prim, 2]) / dz
        tn2, tf2 = np.minimum(t1, t2), np.maximum(t1, t2)
        c, r = ci[sel], ri[sel]
        tmax = np.minimum(tf0[c], np.minimum(tf1, tf2)[r])
        tmin = np.maximum(tn0[c], np.maximum(tn1, tn2)[r])
        hit = (tmax >= tmin) & (tmin > 1e-6)
        t[sel] = np.where(hit, tmin, np.inf)
        terms.update(tn0=tn0, tn1=tn1, tn2=tn2)
    sel = np.flatnonzero(~is_box)
    if len(sel):  # _cyl_depth: per column, per row, per primitive, then per pixel
        ox, oy = o[:, 0] - prims.cx, o[:, 1] - prims.cy
        rad = prims.hx
        c0 = ox * ox + oy * oy - rad * rad
        tt_row = (prims.z1[row_prim] - o[row_prim, 2]) / dz
        py_row = oy[row_prim] + tt_row * dy
        c, r, q = ci[sel], ri[sel], pid[sel]
        a = (dx * dx)[c] + (dy * dy)[r]
        bq = (ox[col_prim] * dx)[c] + (oy[row_prim] * dy)[r]
        disc = bq * bq - a * c0[q]
        ts = (-bq - np.sqrt(np.maximum(disc, 0.0))) / a
        zs = o[q, 2] + ts * dz[r]
        side = (disc >= 0) & (zs >= prims.z0[q]) & (zs <= prims.z1[q]) & (ts > 1e-6)
        tt = tt_row[r]
        px = ox[q] + tt * dx[c]
        rad2 = (px * px + (py_row * py_row)[r]) / (rad * rad)[q]
        top = (tt > 1e-6) & (rad2 <= 1.0)
        tc = np.where(side, ts, np.inf)
        use_top = top & (tt < tc)
        t[sel] = np.where(use_top, tt, tc)
        for name, value in (("ts", ts), ("use_top", use_top), ("rad2", rad2), ("zs", zs)):
            full = np.zeros(n, value.dtype)
            full[sel] = value
            terms[name] = full
    return t, terms


def _prim_shading(prims: _Prims, prim, p, rr, cc, t, terms, x, y, z) -> tuple[np.ndarray, np.ndarray]:
    """Colour (3, n) float32 and Lambert term (n,) of the pixels each primitive won (`prim` its row,
    `p` the primitive pixel, image row rr and column cc, depth t), as the single-body reference shades them."""
    n = len(p)
    ld = prims.ld[prim].T  # (3, n)
    o = prims.o[prim].T
    is_box = prims.is_box[prim]
    pattern = prims.pattern[prim]  # codes, 0 = plain
    patterned = pattern != 0
    lam, top = np.empty(n), np.empty(n, bool)
    u, v = np.zeros(n), np.zeros(n)
    sel = np.flatnonzero(is_box)
    if len(sel):
        pc, pr_ = terms["ci"][p[sel]], terms["ri"][p[sel]]
        axis = box_axis(terms["tn0"][pc], terms["tn1"][pr_], terms["tn2"][pr_])
        c, r = cc[sel], rr[sel]
        lam[sel] = np.where(axis == 0, np.maximum(0.0, np.sign(x[c]) * ld[0, sel]),
                            np.where(axis == 1, np.maximum(0.0, np.sign(y[r]) * ld[1, sel]),
                                     np.maximum(0.0, np.sign(z[r]) * ld[2, sel])))
        top[sel] = axis == 2
        m = np.flatnonzero(patterned[sel])
        if len(m):
            s, pr, ts = sel[m], prim[sel[m]], t[sel[m]]
            u[s], v[s] = box_uv(o[0, s] + ts * x[cc[s]], o[1, s] + ts * y[rr[s]], o[2, s] + ts * z[rr[s]],
                                axis[m], prims.lo[pr].T, prims.hi[pr].T)
            top[s] = v[s] < 0
    sel = np.flatnonzero(~is_box)
    if len(sel):
        q, pr = p[sel], prim[sel]
        ts, use_top, r = terms["ts"][q], terms["use_top"][q], prims.hx[pr]
        sx = (o[0, sel] - prims.cx[pr]) + ts * x[cc[sel]]
        sy = (o[1, sel] - prims.cy[pr]) + ts * y[rr[sel]]
        lam[sel] = np.maximum(0.0, np.where(use_top, -ld[2, sel], -(sx / r * ld[0, sel] + sy / r * ld[1, sel])))
        top[sel] = use_top
        m = np.flatnonzero(patterned[sel])
        if len(m):
            s, pm = sel[m], pr[m]
            vc = cyl_v(use_top[m], terms["rad2"][q[m]], terms["zs"][q[m]], prims.z0[pm], prims.z1[pm])
            with_u = np.isin(pattern[s], [c for c, name in enumerate(_PATTERN_NAMES) if name in PATTERNS_WITH_U])
            u[s] = vc
            if with_u.any():
                u[s[with_u]] = cyl_u(sx[m][with_u], sy[m][with_u])
            v[s] = vc
    alt = np.zeros(n, bool)
    for code in np.unique(prims.pattern):
        if code:
            s = np.flatnonzero(pattern == code)
            alt[s] = pattern_alt(_pattern_part(_PATTERN_NAMES[code]), u[s], v[s])
    col = np.where(alt, prims.color2[prim].T, prims.color[prim].T)
    has_top = prims.has_top[prim]
    if has_top.any():
        col = np.where(top & has_top, prims.top[prim].T, col)
    return col, lam


def _composite(renderers, frames, drawn, hw, img, ids, zbuf) -> None:
    """Draw each frame's bodies over its table and fingers, body k where it is nearer than what is
    drawn, k in order (as one frame would draw them; the depth buffer keeps float32), then shade the
    pixels each body holds at the end: the lamp falloff of the frame's camera position and style."""
    casts = [renderers[i]._casts[k] for i, k in drawn]
    sizes = np.array([len(c.depth) for c in casts], np.int64)
    gpix = np.concatenate([c.pix + i * hw for (i, _), c in zip(drawn, casts, strict=True)])
    depth = np.concatenate([c.depth for c in casts])
    body = np.repeat(np.array([k for _, k in drawn], np.int64), sizes)
    owner = np.full(len(zbuf), -1, np.int64)  # the cast pixel that holds each image pixel
    for k in np.unique(body):  # body by body, as one frame draws them (one cast per frame and body)
        rows = np.flatnonzero(body == k)
        g = gpix[rows]
        m = depth[rows] < zbuf[g]
        g, rows = g[m], rows[m]
        zbuf[g], ids[g], owner[g] = depth[rows], k + 1, rows
    g = np.flatnonzero(owner >= 0)
    if not len(g):
        return
    e = owner[g]
    cast_of = np.repeat(np.arange(len(casts)), sizes)[e]
    frame = np.array([d[0] for d in drawn], np.int64)[cast_of]
    off = np.concatenate([c.offset for c in casts], 1)[:, e]
    color = np.concatenate([c.color for c in casts], 1)[:, e]
    light = np.concatenate([c.light for c in casts])[e]
    cams = np.array([f[0].pos for f in frames])[frame].T
    styles = [r.style for r in renderers]
    lamps = SimpleNamespace(spot=np.array([st.spot for st in styles])[frame].T,  # each pixel's frame's lamp
                            light=np.array([st.light for st in styles])[frame])
    shade = (light * _spot(lamps, off[0] + cams[0], off[1] + cams[1])).astype(np.float32)
    v = color * shade
    v += np.float32(0.5)
    img[g] = _pack_planes(np.minimum(v, np.float32(255.5), out=v))


__all__ = ["WRIST_OFFSET", "WristRenderer", "render_many"]
