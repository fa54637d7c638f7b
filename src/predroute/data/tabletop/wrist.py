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
  own pixel box, first for depth alone from row and column terms (`render._box_slabs`, `_cyl_depth`
  on broadcast rays), then shaded with the reference terms (`box_axis`, `box_uv`, `cyl_u`, `cyl_v`,
  `pattern_alt`, the Lambert and lamp factors) on the pixels it covers. A held body keeps its pose
  relative to the camera, so its cast is kept while it is held; only the lamp falloff, a function
  of the world point, is applied per frame.

A frame whose view leaves the table top (its edge, the wall, the floor) takes the reference table
layer (`render.table_image`, `shade_table`). `render.render_full(..., fingers_only=True)` stays the
reference; tests/test_tabletop_wrist.py states the tolerance of this path against it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from predroute.data.tabletop.render import (
    GRIPPER_ID,
    PATTERNS_WITH_U,
    TABLE_X,
    TABLE_Y,
    WRIST_OFFSET,
    Camera,
    Style,
    _box_slabs,
    _cyl_depth,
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
    part_bounds,
    part_extents,
    part_frame,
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


def _unpack(img: np.ndarray, size: int) -> np.ndarray:
    """(H*W,) packed uint32 -> (H, W, 3) uint8 (three strided byte copies: the fast way in numpy)."""
    b = img.view(np.uint8)
    out = np.empty(size * size * 3, np.uint8)
    out[0::3], out[1::3], out[2::3] = b[0::4], b[1::4], b[2::4]
    return out.reshape(size, size, 3)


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

    def _depth_pass(self, body: Body, base, o, box, pboxes):
        """Depth of each primitive inside its pixel box (pboxes (P, 4), clipped to the body's box),
        from row and column terms, and the nearest over the body's box: -> best (h, w) (inf = miss),
        owner (h, w) int8 (part + 1, 0 = none; None for a single primitive) and per part
        (row0, col0, width, terms) for the shading."""
        x, y, z = self.rays
        r0, r1, c0, c1 = box
        single = len(body.parts) == 1
        if not single:
            best = np.full((r1 - r0, c1 - c0), np.inf)
            owner = np.zeros(best.shape, np.int8)
        geo = []
        for q, part in enumerate(body.parts):
            a0, a1, b0, b1 = (int(v) for v in pboxes[q])
            if a0 >= a1 or b0 >= b1:
                geo.append(None)
                continue
            lo, hi = part_bounds(part, base)
            cols, ys, zs = x[None, b0:b1], y[a0:a1, None], z[a0:a1, None]
            if part.kind == "box":
                t, _, tn = _box_slabs(o, cols, ys, zs, lo, hi)
                terms = (lo, hi, tn)
            else:
                fr = part_frame(part, base)
                t, *terms = _cyl_depth(o, cols, ys, zs, *fr, part.hx)
                terms = (fr, *terms)
            geo.append((a0, b0, b1 - b0, terms))
            if single:
                return t, None, geo
            win = best[a0 - r0:a1 - r0, b0 - c0:b1 - c0]
            closer = t < win
            np.copyto(win, t, where=closer)
            np.copyto(owner[a0 - r0:a1 - r0, b0 - c0:b1 - c0], np.int8(q + 1), where=closer)
        return (best, owner, geo) if not single else (np.full((r1 - r0, c1 - c0), np.inf), None, geo)

    def _cast(self, key: tuple, body: Body, base: np.ndarray, o: np.ndarray, box, pboxes) -> _Cast:
        """Cast a body inside its pixel box: the depth pass, then the reference shading terms
        (box_axis, box_uv, cyl_u, cyl_v, _pattern, the Lambert term) on the pixels each primitive wins.
        Per-pixel arrays are planar ((3, n), not (n, 3)): numpy is slow on a last axis of three."""
        x, y, _ = self.rays
        best, owner, geo = self._depth_pass(body, base, o, box, pboxes)
        local = np.flatnonzero(best < np.inf)
        w = best.shape[1]
        rows = ((local + 0.5) * (1.0 / w)).astype(np.intp)  # local // w (integer division is slow)
        cols = local - rows * w
        depth = best.reshape(-1)[local]
        who = None if owner is None else owner.reshape(-1)[local]
        if owner is None:  # a single primitive: its own box
            box = (geo[0][0], 0, geo[0][1]) if geo[0] is not None else box
        rows += box[0]
        cols += box[2]
        off = np.stack([depth * x[cols], depth * y[rows]])  # (2, n) hit point - camera, x and y
        color, lam = np.empty((3, len(depth)), np.float32), np.empty(len(depth))
        for q, part in enumerate(body.parts):
            if geo[q] is None:
                continue
            sel = slice(None) if who is None else np.flatnonzero(who == q + 1)
            shade = self._box_shading if part.kind == "box" else self._cyl_shading
            color[:, sel], lam[sel] = shade(part, geo[q], rows[sel], cols[sel], o, depth[sel])
        color *= self._tint255
        return _Cast(key, rows * self.size + cols, depth, off, color, 0.42 + 0.62 * lam)

    def _box_shading(self, part, geo, rr, cc, o, t) -> tuple[np.ndarray, np.ndarray]:
        """Colour (3, m) and Lambert term (m,) of a box primitive's hits at image rows rr, columns cc."""
        a0, b0, _, (lo, hi, (tnx, tny, tnz)) = geo
        axis = box_axis(tnx[0, cc - b0], tny[rr - a0, 0], tnz[rr - a0, 0])
        lx, ly, lz = self._lam
        lam = np.where(axis == 0, lx[cc], np.where(axis == 1, ly[rr], lz[rr]))
        if part.pattern == "plain":  # only top versus side matters
            return _colour(part, None, axis == 2), lam
        x, y, z = self.rays
        u, v = box_uv(o[0] + t * x[cc], o[1] + t * y[rr], o[2] + t * z[rr], axis, lo, hi)
        return _colour(part, pattern_alt(part, u, v), v < 0), lam

    def _cyl_shading(self, part, geo, rr, cc, o, t) -> tuple[np.ndarray, np.ndarray]:
        """Colour (3, m) and Lambert term (m,) of a cylinder primitive's hits."""
        a0, b0, pw, ((cx, cy, z0, z1), ts, use_top, rad2, zs) = geo
        li = (rr - a0) * pw + (cc - b0)
        ts, use_top = ts.reshape(-1)[li], use_top.reshape(-1)[li]
        x, y, _ = self.rays
        ld, r = light_direction(self.style), part.hx
        sx, sy = (o[0] - cx) + ts * x[cc], (o[1] - cy) + ts * y[rr]
        lam = np.maximum(0.0, np.where(use_top, -ld[2], -(sx / r * ld[0] + sy / r * ld[1])))
        if part.pattern == "plain":
            return _colour(part, None, use_top), lam
        v = cyl_v(use_top, rad2.reshape(-1)[li], zs.reshape(-1)[li], z0, z1)
        return _colour(part, pattern_alt(part, cyl_u(sx, sy) if part.pattern in PATTERNS_WITH_U else v, v), use_top), lam

    def _body(self, k: int, body: Body, base: np.ndarray, cam: Camera, boxes, img, ids, zbuf) -> None:
        """Draw body k where it is nearer than what is drawn (flat img (H*W,) packed, ids, zbuf);
        boxes (1 + P, 4): the body's pixel box, then its primitives' (clipped to it)."""
        o = cam.pos
        key = (id(body), tuple(np.round(base - o, 9)))
        cast = self._casts.get(k)
        if cast is None or cast.key != key:
            box = tuple(int(v) for v in boxes[0])
            cast = self._casts[k] = self._cast(key, body, base, o, box, boxes[1:])
        m = cast.depth < zbuf[cast.pix]
        sel = slice(None) if m.all() else np.flatnonzero(m)
        pix = cast.pix[sel]
        if len(pix) == 0:
            return
        zbuf[pix], ids[pix] = cast.depth[sel], k + 1
        off = cast.offset[:, sel]
        shade = (cast.light[sel] * _spot(self.style, off[0] + o[0], off[1] + o[1])).astype(np.float32)
        v = cast.color[:, sel] * shade
        v += np.float32(0.5)
        img[pix] = _pack_planes(np.minimum(v, np.float32(255.5), out=v))

    def render(self, world) -> tuple[np.ndarray, np.ndarray]:
        """-> (H, W, 3) uint8 frame and (H, W) uint8 id mask (0 table, k + 1 body k, GRIPPER_ID)."""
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
        for k in np.flatnonzero(ok[:len(world.bodies)]):
            rows = boxes[[k, *range(starts[k], starts[k + 1])]]
            rows[1:, 0::2] = np.maximum(rows[1:, 0::2], rows[0, 0::2])  # primitives inside the body's box
            rows[1:, 1::2] = np.minimum(rows[1:, 1::2], rows[0, 1::2])
            self._body(int(k), world.bodies[k], world.base[k], cam, rows, img, ids, zbuf)
        return _unpack(img, self.size), ids.reshape(self.size, self.size)


__all__ = ["WRIST_OFFSET", "WristRenderer"]
