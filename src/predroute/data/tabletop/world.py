"""The kinematic tabletop world: bodies on a table, a parallel gripper, grasp, carry, release, success.

No contact dynamics: a body is either resting on its support, held rigidly by the gripper, or falling
straight down onto whatever is under it after a release. This is what the issue's benchmark needs
(exact ground truth, visible object motion, a success check) at a fraction of a physics engine's cost.

World frame (metres): the table top is the plane z = 0, x points right and y away from the main
camera, z up. A body's position is the centre of its base (x, y, z_base).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

MAX_DELTA = 0.05  # metres of end-effector motion per unit action per step (robosuite OSC output_max)
MAX_WIDTH = 0.10  # finger separation at full opening (metres)
GRIP_RATE = 0.2  # change of the opening in [0, 1] per step
FINGER_BELOW = 0.022  # fingertips sit this far below the end-effector (grip) point
FINGER_TOP = 0.035  # the finger pads reach this far above it (then the palm)
WORKSPACE_LO = np.array([-0.45, -0.35, 0.02])  # end-effector limits; z keeps fingertips on the table
WORKSPACE_HI = np.array([0.45, 0.45, 0.45])
GRAVITY = 0.004  # metres per step per step while falling
GRASP_RULES = ("strict", "centring")  # World's grasp rules (class docstring)


@dataclass(frozen=True)
class Part:
    """One primitive of a body, relative to the body's base centre."""

    kind: str  # "box" | "cyl" (vertical cylinder)
    dx: float  # offset of the part's axis from the base centre (metres)
    dy: float
    z0: float  # bottom and top heights above the base
    z1: float
    hx: float  # half extents of a box; hx is the radius of a cylinder
    hy: float
    color: tuple[float, float, float]  # main colour, linear RGB in [0, 1]
    color2: tuple[float, float, float]  # pattern colour
    pattern: str = "plain"  # see render.PATTERNS
    top: tuple[float, float, float] | None = None  # colour of the top face (None: pattern on top too)


@dataclass(frozen=True)
class Body:
    """An object identity: geometry, appearance, and what it affords."""

    name: str  # identity name, e.g. "alphabet_soup"
    parts: tuple[Part, ...]
    hx: float  # grasp half-width along x (fingers close along x) and half-depth along y
    hy: float
    height: float  # total height (metres)
    radius: float  # footprint radius used for layout spacing
    movable: bool = True
    inner: tuple[float, float] | None = None  # receptacle: inner half extents (x, y) of its floor
    floor: float = 0.0  # receptacle: height of the surface things rest on, above the base
    rim: float = 0.0  # receptacle: wall height a carried object must clear

    def scaled(self, s: float) -> Body:
        """The same identity `s` times larger (the `object` perturbation's size change)."""
        parts = tuple(replace(p, dx=p.dx * s, dy=p.dy * s, z0=p.z0 * s, z1=p.z1 * s, hx=p.hx * s, hy=p.hy * s)
                      for p in self.parts)
        inner = None if self.inner is None else (self.inner[0] * s, self.inner[1] * s)
        return replace(self, parts=parts, hx=self.hx * s, hy=self.hy * s, height=self.height * s,
                       radius=self.radius * s, inner=inner, floor=self.floor * s, rim=self.rim * s)


class World:
    """Gripper and bodies; `step(action)` applies one 7-D delta end-effector action.

    action: (7,) in [-1, 1]: dx, dy, dz (times MAX_DELTA metres), three rotation deltas (ignored:
    the gripper stays pointing down), gripper command (> 0 close, <= 0 open; LIBERO's convention).

    `grasp` is the rule that decides whether closing fingers take a body:
    - "strict" (the scenes' default, SCENE_VERSION 2): at the step the closing opening passes the body's
      width, the body must sit within 4 mm plus the opening's overshoot of that step (0-10 mm, set by the
      body's width modulo the closing step) of the fingers' centre line; otherwise the fingers close past
      it. Nothing is pushed.
    - "centring": a parallel gripper's fingers push an off-centre body towards their centre line as they
      close (the body slides on its support), so any body between the open fingers (4 mm of pad give)
      that spans the pads is taken, centred: off-centre tolerance about MAX_WIDTH / 2 - hx across
      (1.4-2.9 cm for the catalog's movable bodies), as a real gripper (and LIBERO's simulated Panda)
      has. `benchmarks/expert_precision.py` measures both.
    """

    def __init__(self, bodies: list[Body], base: np.ndarray, eef: np.ndarray, goals: list[tuple[int, int]],
                 grasp: str = "strict"):
        if grasp not in GRASP_RULES:
            raise ValueError(f"grasp: expected one of {', '.join(GRASP_RULES)}, got {grasp!r}")
        self.grasp_rule = grasp
        self.bodies = bodies
        self.base = np.asarray(base, np.float64).copy()  # (K, 3) base centres
        self.eef = np.asarray(eef, np.float64).copy()  # (3,) grip point between the fingertips
        self.opening = 1.0  # in [0, 1], 1 = fully open
        self.grasped = -1  # index of the held body, -1 = none
        self.grasp_offset = np.zeros(3)
        self.falling = np.zeros(len(bodies), bool)
        self.vz = np.zeros(len(bodies))
        self.goals = list(goals)  # (object index, receptacle index), all must hold for success
        self._width = np.array([2 * b.hx for b in bodies]) / MAX_WIDTH  # opening that touches each body
        self._half = np.array([[0.0, 0.0, b.height / 2] for b in bodies]).reshape(-1, 3)
        self.version = 0  # bumped whenever the set of resting bodies or their poses change

    # --- dynamics -------------------------------------------------------------------------------
    def step(self, action: np.ndarray) -> None:
        a = np.asarray(action, np.float64)
        d = np.minimum(np.maximum(a[:3], -1.0), 1.0)
        self.eef = np.minimum(np.maximum(self.eef + d * MAX_DELTA, WORKSPACE_LO), WORKSPACE_HI)
        if a[6] > 0:
            self._close()
        else:
            self._open()
        if self.grasped >= 0:
            self.base[self.grasped] = self.eef + self.grasp_offset
        self._fall()

    def _close(self) -> None:
        new = max(0.0, self.opening - GRIP_RATE)
        if self.grasped >= 0:
            self.opening = max(new, self._width[self.grasped])
            return
        k = self._graspable(new) if self.grasp_rule == "strict" else self._push(new)
        if k >= 0:
            self.grasped, self.opening = k, float(self._width[k])
            self.grasp_offset = self.base[k] - self.eef
            self.falling[k] = False
            self.version += 1
        else:
            self.opening = new

    def _open(self) -> None:
        self.opening = min(1.0, self.opening + GRIP_RATE)
        k = self.grasped
        if k >= 0 and self.opening > self._width[k] + 0.05:
            self.grasped = -1
            self.falling[k], self.vz[k] = True, 0.0
            self.version += 1

    def _graspable(self, new_opening: float) -> int:
        """The body the closing fingers now touch: it was between them and spans the fingertips."""
        for k, b in enumerate(self.bodies):
            if not b.movable or self._width[k] < new_opening or self._width[k] > self.opening:
                continue
            d = self.eef - self.base[k]
            room = self.opening * MAX_WIDTH / 2 - b.hx  # how far off-centre the body may sit
            if abs(d[0]) > room + 0.004 or abs(d[1]) > b.hy * 0.8 + 0.004:
                continue
            overlap = min(b.height, d[2] + FINGER_TOP) - max(0.0, d[2] - FINGER_BELOW)
            if overlap >= min(0.012, 0.5 * b.height) and d[2] >= 0.004:  # the pads cover enough of it
                return k
        return -1

    def _push(self, new_opening: float) -> int:
        """Centring rule: close from `opening` to `new_opening`; every body between the fingers that spans
        the pads is pushed across (x) by the finger that meets it; the one the fingers now hold on both
        sides is returned (centred on them), else -1."""
        half = new_opening * MAX_WIDTH / 2
        for k, b in enumerate(self.bodies):
            if not b.movable or self.falling[k] or self._width[k] > self.opening:
                continue
            d = self.eef - self.base[k]
            if abs(d[0]) + b.hx > self.opening * MAX_WIDTH / 2 + 0.004 or abs(d[1]) > b.hy * 0.8 + 0.004:
                continue  # not between the open fingers (a finger would land on it; 4 mm of pad give), or beside the pads
            overlap = min(b.height, d[2] + FINGER_TOP) - max(0.0, d[2] - FINGER_BELOW)
            if not (overlap >= min(0.012, 0.5 * b.height) and d[2] >= 0.004):
                continue  # the pads do not cover enough of it
            reach = max(half - b.hx, 0.0)  # how far off-centre the body can still sit after this step
            if abs(d[0]) > reach:
                self.base[k, 0] = self.eef[0] - np.sign(d[0]) * reach
                self.version += 1
            if self._width[k] >= new_opening - 1e-9:  # both fingers on it (up to the widths' rounding)
                return k
        return -1

    def _fall(self) -> None:
        if not self.falling.any():
            return
        for k in np.flatnonzero(self.falling):
            rest = self.support_height(k)
            self.vz[k] += GRAVITY
            self.base[k, 2] = max(rest, self.base[k, 2] - self.vz[k])
            if self.base[k, 2] <= rest:
                self.falling[k], self.vz[k] = False, 0.0
                self.version += 1

    def support_height(self, k: int) -> float:
        """Height a released body k comes to rest at: a receptacle's floor under it, another body's
        top, or the table."""
        x, y = self.base[k, :2]
        best = 0.0
        for j, b in enumerate(self.bodies):
            if j == k or self.grasped == j:
                continue
            dx, dy = abs(x - self.base[j, 0]), abs(y - self.base[j, 1])
            if b.inner is not None and dx <= b.inner[0] and dy <= b.inner[1]:
                best = max(best, self.base[j, 2] + b.floor)
            elif dx <= b.hx and dy <= b.hy and self.base[j, 2] + b.height <= self.base[k, 2] + 1e-6:
                best = max(best, self.base[j, 2] + b.height)
        return best

    # --- queries --------------------------------------------------------------------------------
    def moving(self) -> list[int]:
        """Bodies that are held or falling."""
        out = [int(k) for k in np.flatnonzero(self.falling)] if self.falling.any() else []
        return out + [self.grasped] if self.grasped >= 0 and self.grasped not in out else out

    def resting(self, k: int) -> bool:
        return self.grasped != k and not self.falling[k]

    def inside(self, k: int, r: int) -> bool:
        """Body k rests in or on receptacle r: its centre over r's floor, at r's floor height."""
        rb = self.bodies[r]
        if rb.inner is None or not self.resting(k):
            return False
        d = np.abs(self.base[k, :2] - self.base[r, :2])
        on_floor = abs(self.base[k, 2] - (self.base[r, 2] + rb.floor)) < 1e-6
        return bool(on_floor and d[0] <= rb.inner[0] and d[1] <= rb.inner[1])

    def goal_done(self, i: int) -> bool:
        return self.inside(*self.goals[i])

    def success(self) -> bool:
        return all(self.goal_done(i) for i in range(len(self.goals)))

    def centers(self) -> np.ndarray:
        """(K, 3) body centres (mid-height): the points whose projections are the ground truth."""
        return self.base + self._half
