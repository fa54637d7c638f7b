"""The scripted expert: privileged pick-and-place with per-episode variation.

Per episode it draws its speed, waypoint jitter, grasp offsets and heights, release clearance and a
smooth action noise, then for each stage: hover over the object, descend, close, lift to clear
whatever lies on the way, carry, lower over the receptacle, open, retreat. A missed grasp is retried.
Actions are LIBERO's 7-D delta end-effector commands, a typical step a fraction of [-1, 1].

A `belief` makes the expert act on wrong positions: it sees every body where it is plus a fixed
per-episode (K, 2) offset, and plans all of its waypoints from that (`belief_offset`: Gaussian errors of
a given size, or `blind`, every body at its task mean). Success against the size of the error is the
localization precision a policy needs on these scenes (issue 13).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from predroute.data.tabletop.tasks import STREAM_BELIEF, STREAM_EXPERT, SUITE_INDEX, Scene
from predroute.data.tabletop.world import FINGER_BELOW, MAX_DELTA, World

TOL = 0.003  # waypoint reached (metres)


class ScriptedExpert:
    """`act(world) -> (7,) float32`; deterministic given (scene, seed) and the world it observes.

    `skip` (0, 1 or 2) starts the plan later: the first pick's first `skip` approach segments (to a
    jittered point above the object, then to the hover point over it) are left out, so an expert
    started mid-approach continues where a demonstration is (the open-loop benchmark's floor).

    `belief` ((K, 2) metres, or None) is added to every body's horizontal position wherever the expert
    reads one; its own draws (speed, jitter, noise) are the same with or without it, so episodes stay
    paired across belief errors."""

    def __init__(self, scene: Scene, seed: int, skip: int = 0, belief: np.ndarray | None = None):
        if skip not in (0, 1, 2):
            raise ValueError(f"skip: expected 0, 1 or 2 approach segments, got {skip!r}")
        self.skip = skip
        rng = np.random.default_rng([int(seed), STREAM_EXPERT, SUITE_INDEX[scene.suite], scene.task_id])
        self.rng = rng
        self.speed = rng.uniform(0.0075, 0.0125)  # metres per step at cruise
        self.jitter = rng.uniform(0.002, 0.008)  # waypoint jitter (metres)
        self.hover = rng.uniform(0.04, 0.07)  # above the object's top before descending
        self.clearance = rng.uniform(0.035, 0.06)  # carried object's bottom above obstacles
        self.drop = rng.uniform(0.008, 0.02)  # release height above the receptacle rim
        self.noise = rng.uniform(0.0002, 0.0007)  # action noise (metres per step)
        n = len(scene.goals)
        self.grasp_off = rng.uniform(-0.005, 0.005, (n, 2))  # grasp point offset from the centre
        self.grasp_frac = rng.uniform(0.35, 0.6, n)  # grasp height as a fraction of the body height
        self.place_off = rng.uniform(-0.006, 0.006, (n, 2))
        self.scene = scene
        if belief is not None:
            belief = np.asarray(belief, np.float64)
            if belief.shape != (len(scene.bodies), 2):
                raise ValueError(f"belief: expected ({len(scene.bodies)}, 2) offsets in metres, got {belief.shape}")
        self.belief = belief
        self._ou = np.zeros(3)
        self._plan: Iterator[np.ndarray] | None = None

    def act(self, world: World) -> np.ndarray:
        if self._plan is None:
            self._plan = self._episode(world if self.belief is None else _Believed(world, self.belief))
        return next(self._plan)

    # --- low level -------------------------------------------------------------------------------
    def _action(self, step: np.ndarray, close: bool) -> np.ndarray:
        self._ou = 0.8 * self._ou + self.rng.normal(0, self.noise, 3)
        a = np.zeros(7, np.float32)
        a[:3] = np.minimum(np.maximum((step + self._ou) / MAX_DELTA, -1.0), 1.0)
        a[6] = 1.0 if close else -1.0
        return a

    def _goto(self, world: World, target, close: bool, jitter: bool = True, limit: int = 200):
        target = np.asarray(target, np.float64)
        if jitter:
            target = target + self.rng.normal(0, self.jitter, 3) * np.array([1, 1, 0.5])
        for _ in range(limit):
            d = target - world.eef
            dist = float(np.linalg.norm(d))
            if dist < TOL:
                return
            length = min(self.speed, max(0.45 * dist, 0.0015))
            yield self._action(d * (length / dist), close)

    def _hold(self, close: bool, steps: int):
        for _ in range(steps):
            yield self._action(np.zeros(3), close)

    # --- the plan ----------------------------------------------------------------------------------
    def _episode(self, world: World):
        slots = _slots(self.scene)
        for i, goal in enumerate(self.scene.goals):
            yield from self._pick(world, i, goal.obj)
            yield from self._place(world, i, goal.obj, goal.receptacle, slots[i])
        while True:  # done: stay open and still
            yield self._action(np.zeros(3), False)

    def _pick(self, world: World, i: int, k: int):
        body = world.bodies[k]
        for attempt in range(4):
            base = world.base[k]
            gxy = base[:2] + self.grasp_off[i] * (0.5 ** attempt)
            gz = base[2] + np.clip(self.grasp_frac[i] * body.height, 0.012, body.height - 0.012)
            gz = max(gz, FINGER_BELOW + 0.004)
            top = base[2] + body.height + self.hover
            skip = self.skip if (i, attempt) == (0, 0) else 0
            if skip < 1:
                yield from self._goto(world, [gxy[0], gxy[1], max(top, world.eef[2] * 0.6 + top * 0.4)], False)
            if skip < 2:
                yield from self._goto(world, [gxy[0], gxy[1], top], False, jitter=False)
            yield from self._goto(world, [gxy[0], gxy[1], gz], False, jitter=False)
            yield from self._hold(True, 7)
            if world.grasped == k:
                return
            yield from self._hold(False, 5)  # missed: open, back up, try again more centred
            yield from self._goto(world, [gxy[0], gxy[1], top], False)

    def _place(self, world: World, i: int, k: int, r: int, slot: np.ndarray):
        if world.grasped != k:
            return
        body, rec = world.bodies[k], world.bodies[r]
        hold = world.eef[2] - world.base[k, 2]  # grip point above the held body's bottom
        dest = world.base[r, :2] + slot + self.place_off[i]
        rim = world.base[r, 2] + rec.rim
        carry = max(_path_height(world, k, world.base[k, :2], dest), rim) + self.clearance + hold
        yield from self._goto(world, [world.eef[0] * 0.7 + dest[0] * 0.3, world.eef[1] * 0.7 + dest[1] * 0.3,
                                      carry], True)
        yield from self._goto(world, [dest[0], dest[1], carry], True)
        yield from self._goto(world, [dest[0], dest[1], rim + self.drop + hold], True, jitter=False)
        yield from self._hold(False, 3)
        yield from self._goto(world, [dest[0], dest[1], rim + body.height + 0.08], False)


class _Believed:
    """What an expert with a belief error sees of a world: every body's base shifted by a fixed (K, 2)
    offset; the gripper, the grasp and everything else as they are."""

    def __init__(self, world: World, offset: np.ndarray):
        self._world = world
        self._offset = np.concatenate([offset, np.zeros((len(offset), 1))], 1)

    @property
    def base(self) -> np.ndarray:
        return self._world.base + self._offset

    def __getattr__(self, name: str):
        return getattr(self._world, name)


def belief_offset(scene: Scene, seed: int, error: float | str) -> np.ndarray:
    """(K, 2) belief offsets for episode `seed` of `scene`: `error` metres times standard normal draws of
    their own stream (the same directions for every size, so sizes are paired), or "blind": every body
    believed at its task mean (`scene.means`)."""
    if error == "blind":
        return np.asarray(scene.means, np.float64) - scene.xy
    error = float(error)
    if not error >= 0:
        raise ValueError(f"belief error: expected metres >= 0 or 'blind', got {error!r}")
    rng = np.random.default_rng([int(seed), STREAM_BELIEF, SUITE_INDEX[scene.suite], scene.task_id])
    return error * rng.standard_normal((len(scene.bodies), 2))


def _slots(scene: Scene) -> list[np.ndarray]:
    """Where in its receptacle each stage's object goes: side by side when two share one."""
    recs = [g.receptacle for g in scene.goals]
    out = []
    for i, r in enumerate(recs):
        shared = recs.count(r) > 1
        out.append(np.array([(-0.032 if recs[:i].count(r) == 0 else 0.032) if shared else 0.0, 0.0]))
    return out


def _path_height(world: World, k: int, a: np.ndarray, b: np.ndarray) -> float:
    """Highest top of any other body within reach of the straight carry path a -> b."""
    ab = b - a
    best = 0.0
    for j, body in enumerate(world.bodies):
        if j == k:
            continue
        p = world.base[j, :2]
        w = np.clip((p - a) @ ab / max(float(ab @ ab), 1e-12), 0, 1)
        if np.linalg.norm(p - (a + w * ab)) < body.radius + world.bodies[k].radius + 0.02:
            best = max(best, world.base[j, 2] + body.height)
    return best
