"""The fast path of the fixed `agentview` camera (>= 2,000 frames/s at 128 x 128 on one thread).

The table (perspective, texture, lighting) and every resting body with its shadow are baked into a
background once per change of the resting set (a grasp, a release, a landing); each frame copies
that background and draws only the moving things (the held or falling body, the gripper and their
shadows) as sprites inside their pixel boxes, depth-tested against the background. A moving body's
sprite is the one ray-cast where it last rested, shifted to its projected centre and scaled by its
depth (weak perspective over a few centimetres); shadows move the same way over the table plane.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from predroute.data.tabletop.render import (
    DEFAULT_STYLE,
    GRIPPER_ID,
    Camera,
    Style,
    TableImage,
    agentview_camera,
    body_extent,
    body_shadow,
    cast_body,
    gripper_body,
    gripper_shadow,
    light_direction,
    pixel_box,
    shadow_box,
    shadow_factor,
    table_image,
)
from predroute.data.tabletop.world import Body


@dataclass
class Sprite:
    """A ray-cast body inside its pixel box, and where its centre projected when it was cast."""

    r0: int
    c0: int
    rgb: np.ndarray  # (h, w, 3) uint8
    mask: np.ndarray  # (h, w) bool
    depth: np.ndarray  # (h, w) float32, inf outside the mask
    anchor: np.ndarray  # (2,) float (row, col) of the projected centre
    anchor_depth: float


def render_sprite(cam: Camera, body: Body, base: np.ndarray, style: Style, center: np.ndarray) -> Sprite | None:
    box = pixel_box(cam, body_extent(body) + base)
    if box is None:
        return None
    r0, r1, c0, c1 = box
    d = cam.rays[r0:r1, c0:c1].reshape(-1, 3)
    t, col = cast_body(cam.pos, d, body, base, style)
    shape = (r1 - r0, c1 - c0)
    rgb = (np.clip(col, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(*shape, 3)
    (anchor,), (adepth,) = cam.project(center[None])
    return Sprite(r0, c0, rgb, np.isfinite(t).reshape(shape), t.astype(np.float32).reshape(shape),
                  anchor, float(adepth))


SCALE_STEP = 0.02  # sprites are resampled at depth-scale steps of 2 % (cached per step)


@lru_cache(maxsize=32)
def _table_cached(size: int, style: Style) -> TableImage:
    return table_image(agentview_camera(size), style)


_GRIPPER_SPRITES: dict = {}


def _gripper_sprite(size: int, style: Style, level: int, dbin: int) -> Sprite | None:
    """The gripper and forearm ray-cast at opening level/10 and depth dbin * 0.02, on the optical axis,
    by the camera padded by `size` pixels on every side (same focal length), so that the forearm is not
    cut at the image's edge where it was cast and reaches the edge wherever it is placed.
    Cached: rendering depends only on the key, so the cache never changes an episode's bytes."""
    key = (size, level, dbin)
    if style != DEFAULT_STYLE or key not in _GRIPPER_SPRITES:
        cam = padded_camera(size)
        p = cam.pos + cam.f * (dbin * 0.02)
        sprite = render_sprite(cam, gripper_body(level / 10), p, style, p)
        if sprite is not None:
            sprite.r0, sprite.c0, sprite.anchor = sprite.r0 - size, sprite.c0 - size, sprite.anchor - size
        if style != DEFAULT_STYLE:  # perturbed styles are per episode: only the renderer keeps them
            return sprite
        _GRIPPER_SPRITES[key] = sprite
    return _GRIPPER_SPRITES[key]


@lru_cache(maxsize=8)
def padded_camera(size: int) -> Camera:
    """`agentview_camera(size)` widened to 3 * size pixels with the same focal length and centre."""
    cam = agentview_camera(size)
    fov = 2 * np.degrees(np.arctan((1.5 * size) / cam.fpx))
    return Camera(cam.pos, cam.f, cam.u, fov, 3 * size)


def _scaled(sprite: Sprite, b: int):
    """The sprite resampled (nearest) at scale 1 + b * SCALE_STEP about its anchor, cached on it.
    -> (rgb, mask, depth, anchor row, anchor col) in the resampled sprite's pixel coordinates."""
    cache = sprite.__dict__.setdefault("_scaled", {})
    if b not in cache:
        s = 1.0 + b * SCALE_STEP
        h, w = sprite.mask.shape
        ar, ac = sprite.anchor[0] - sprite.r0, sprite.anchor[1] - sprite.c0
        ri = np.clip(np.rint((np.arange(int(np.ceil(h * s))) + 0.5) / s - 0.5), 0, h - 1).astype(np.int64)
        ci = np.clip(np.rint((np.arange(int(np.ceil(w * s))) + 0.5) / s - 0.5), 0, w - 1).astype(np.int64)
        ix = np.ix_(ri, ci)
        cache[b] = (sprite.rgb[ix], sprite.mask[ix], sprite.depth[ix], (ar + 0.5) * s - 0.5, (ac + 0.5) * s - 0.5)
    return cache[b]


def place(sprite: Sprite, center, depth: float, size: int):
    """Shift and scale a sprite so its anchor lands on `center` (row, col) at `depth`.
    -> (r0, c0, rgb, mask, depth) clipped to the image, or None when off-image."""
    b = int(round((sprite.anchor_depth / depth - 1.0) / SCALE_STEP))
    rgb, mask, dep, ar, ac = _scaled(sprite, b)
    r0, c0 = int(round(center[0] - ar)), int(round(center[1] - ac))
    h, w = mask.shape
    i0, j0, i1, j1 = max(0, -r0), max(0, -c0), min(h, size - r0), min(w, size - c0)
    if i0 >= i1 or j0 >= j1:
        return None
    return (r0 + i0, c0 + j0, rgb[i0:i1, j0:j1], mask[i0:i1, j0:j1],
            dep[i0:i1, j0:j1] + np.float32(depth - sprite.anchor_depth))


def _paste(img, ids, zbuf, placed, ident: int, write_depth: bool = True) -> None:
    """Draw a placed sprite where it is nearer than zbuf (its depth is inf outside its mask)."""
    r0, c0, rgb, mask, dep = placed
    h, w = mask.shape
    sz = zbuf[r0:r0 + h, c0:c0 + w]
    m = dep < sz
    np.copyto(img[r0:r0 + h, c0:c0 + w], rgb, where=m[..., None])
    np.copyto(ids[r0:r0 + h, c0:c0 + w], np.uint8(ident), where=m)
    if write_depth:
        np.copyto(sz, dep, where=m)


def shadow_sprite(cam: Camera, style: Style, table: TableImage, column) -> Sprite | None:
    """A shadow as a sprite: brightness factor (h, w) anchored at the shadow's start on the table.
    A column's shadow moves rigidly over the table plane as the column moves (lifted: along the light)."""
    x, y, z0, z1, r = column
    a, b, box = shadow_box(cam, style, x, y, z0, z1, r)
    if box is None:
        return None
    r0, r1, c0, c1 = box
    f = shadow_factor(table.xy[r0:r1, c0:c1], a, b, r).astype(np.float32)
    f = np.where(table.on_table[r0:r1, c0:c1], f, np.float32(1.0))
    (anchor,), (adepth,) = cam.project(np.array([[a[0], a[1], 0.0]]))
    return Sprite(r0, c0, f, f < 1.0, np.zeros(f.shape, np.float32), anchor, float(adepth))


def _shadow_anchor(style: Style, column) -> np.ndarray:
    x, y, z0 = column[:3]
    ld = light_direction(style)
    return np.array([x + ld[0] / -ld[2] * z0, y + ld[1] / -ld[2] * z0, 0.0])


def _darken(img, ids, placed) -> None:
    """Multiply table pixels (id 0 in the background) by a placed shadow's factor."""
    r0, c0, f, _, _ = placed
    h, w = f.shape
    sub = img[r0:r0 + h, c0:c0 + w]
    f = np.where(ids[r0:r0 + h, c0:c0 + w] == 0, f, np.float32(1.0))
    sub[:] = sub * f[..., None]


class MainRenderer:
    """The `agentview` camera for one episode: background bakes plus per-frame moving sprites."""

    def __init__(self, size: int, style: Style):
        self.size, self.style = size, style
        self.cam = agentview_camera(size)
        self.table = _table_cached(size, style)
        ld = light_direction(style)
        self._slope = (float(ld[0] / -ld[2]), float(ld[1] / -ld[2]))  # shadow shift per metre of height
        self._sprites: dict[int, tuple[tuple, Sprite | None]] = {}  # body -> (rest pose key, sprite)
        self._shadows: dict[int, Sprite | None] = {}  # body (-1: gripper) -> moving-shadow sprite
        self._columns: dict[int, tuple[float, float, float]] = {}  # body -> (z0, z1, r) of its caster
        self._grippers: dict[tuple[int, int], Sprite | None] = {}
        self._rest_shadows: dict[tuple, Sprite | None] = {}
        self._version = None

    def _sprite(self, k: int, body: Body, base: np.ndarray, center: np.ndarray) -> Sprite | None:
        key = (id(body), tuple(np.round(base, 6)))
        cached = self._sprites.get(k)
        if cached is None or cached[0] != key:
            cached = (key, render_sprite(self.cam, body, base, self.style, center))
            self._sprites[k] = cached
        return cached[1]

    def _bake(self, bodies: list[Body], base: np.ndarray, centers: np.ndarray, static: list[int]) -> None:
        """Table + every resting body and its shadow, as uint8 colour, id mask and depth."""
        rgb = self.table.rgb.copy()
        ids = np.zeros((self.size, self.size), np.uint8)
        for k in static:
            key = (k, id(bodies[k]), tuple(np.round(base[k], 6)))
            if key not in self._rest_shadows:  # a resting body's shadow, cast once per pose
                self._rest_shadows[key] = shadow_sprite(self.cam, self.style, self.table, body_shadow(bodies[k], base[k]))
            sp = self._rest_shadows[key]
            if sp is not None:
                h, w = sp.mask.shape
                rgb[sp.r0:sp.r0 + h, sp.c0:sp.c0 + w] *= sp.rgb[..., None]
        self.bg_rgb = (rgb * 255 + 0.5).astype(np.uint8)
        self.bg_depth = self.table.depth.copy()
        self.bg_ids = ids
        for k in static:
            sp = self._sprite(k, bodies[k], base[k], centers[k])
            if sp is not None:
                _paste(self.bg_rgb, self.bg_ids, self.bg_depth, (sp.r0, sp.c0, sp.rgb, sp.mask, sp.depth), k + 1)

    def _column(self, k: int, body: Body, base: np.ndarray) -> tuple[float, float, float, float, float]:
        if k not in self._columns:
            _, _, z0, z1, r = body_shadow(body, np.zeros(3))
            self._columns[k] = (z0, z1, r)
        z0, z1, r = self._columns[k]
        return base[0], base[1], base[2] + z0, base[2] + z1, r

    def _shadow(self, k: int, column, rc: np.ndarray, dep: float) -> None:
        """Draw body k's (or the gripper's, k = -1) moving shadow, anchored at rc, into the frame.
        The sprite is cast once, where the body starts moving (a rigid shape on the table plane)."""
        if k not in self._shadows:
            self._shadows[k] = shadow_sprite(self.cam, self.style, self.table, column)
        sp = self._shadows[k]
        placed = None if sp is None else place(sp, rc, dep, self.size)
        if placed is not None:
            _darken(self.img, self.bg_ids, placed)

    def render(self, world) -> tuple[np.ndarray, np.ndarray]:
        """-> (H, W, 3) uint8 frame and (H, W) uint8 id mask of the world's current state.
        Also leaves `self.centers_px` (K, 2), `self.eef_px` (2,) for the ground truth."""
        bodies, base, eef = world.bodies, world.base, world.eef
        centers = world.centers()
        moving = world.moving()
        if world.version != self._version:
            self._bake(bodies, base, centers, [k for k in range(len(bodies)) if k not in moving])
            self._version = world.version
            self._shadows = {-1: self._shadows[-1]} if -1 in self._shadows else {}
        cols = [self._column(k, bodies[k], base[k]) for k in moving]
        cols.append(gripper_shadow(eef))
        sx, sy = self._slope
        anchors = [(c[0] + sx * c[2], c[1] + sy * c[2], 0.0) for c in cols]  # shadow starts on the table
        n = len(centers)
        rc, dep = self.cam.project(np.concatenate([centers, eef[None], anchors]))
        self.centers_px, self.eef_px = rc[:n], rc[n]
        self.img, ids = self.bg_rgb.copy(), self.bg_ids.copy()
        for j, k in enumerate([*moving, -1]):
            self._shadow(k, cols[j], rc[n + 1 + j], dep[n + 1 + j])
        # moving things are depth-tested against the background and painted far to near
        for k in sorted(moving, key=lambda k: -dep[k]):
            sp = self._sprites.get(k, (None, None))[1]
            if sp is None:  # never rested in view yet: cast it where it is
                sp = self._sprite(k, bodies[k], base[k], centers[k])
            placed = None if sp is None else place(sp, rc[k], dep[k], self.size)
            if placed is not None:
                _paste(self.img, ids, self.bg_depth, placed, k + 1, write_depth=False)
        gkey = (int(round(world.opening * 10)), int(round(dep[n] / 0.02)))
        if gkey not in self._grippers:
            self._grippers[gkey] = _gripper_sprite(self.size, self.style, *gkey)
        gs = self._grippers[gkey]
        placed = None if gs is None else place(gs, rc[n], dep[n], self.size)
        if placed is not None:
            _paste(self.img, ids, self.bg_depth, placed, GRIPPER_ID, write_depth=False)
        return self.img, ids
