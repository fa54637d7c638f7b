"""Perturbation families of the closed-loop evaluation (LIBERO-PRO, Appendix D.2; blur, Appendix E.2).

`NAME[:MAGNITUDE]`, magnitude 1.0 by default; each family changes only what it names:
- language:    a paraphrase never used in training (magnitude >= 0.5 also renames the objects)
- position:    the target(s) placed beyond the training spread, 2 sigma + 0.045 m * magnitude away
               from the task mean (anything standing on a target moves with it)
- object:      the target's colour, size or texture, or the receptacle's colour or texture
- task:        a new instruction (another target or goal) in the task's familiar scene
- environment: table texture and colour, lighting, background, round(2 * magnitude) extra distractors
- blur:        the main camera only, two box passes of radius magnitude pixels at 128 x 128 (the wrist camera, state and physics are untouched)
Every family draws from its own random stream, so it never shifts the unperturbed draws.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from predroute.data.tabletop.objects import CATALOG, LIBERO_OBJECTS, PHRASES, SYNONYMS
from predroute.data.tabletop.render import Style
from predroute.data.tabletop.tasks import (
    GOAL_HELD_OUT,
    SPREAD,
    STREAM_PERTURB,
    SUITE_INDEX,
    TRUNCATE,
    X_RANGE,
    Y_RANGE,
    Goal,
    Scene,
    Task,
    compose,
    layout_ok,
    prep,
)
from predroute.data.tabletop.world import Body
from predroute.errors import UserError

PERTURBATIONS = ("language", "position", "object", "task", "environment", "blur")


def parse_perturbation(text: str | None) -> tuple[str | None, float]:
    """'NAME[:MAGNITUDE]' -> (name, magnitude); None or '' or 'none' -> (None, 0.0)."""
    if text is None or text.strip().lower() in ("", "none"):
        return None, 0.0
    name, _, mag = text.strip().partition(":")
    name = name.strip().lower()
    if name not in PERTURBATIONS:
        raise UserError(f"--perturb: unknown perturbation {name!r}; expected one of {', '.join(PERTURBATIONS)}"
                        " optionally followed by ':MAGNITUDE'")
    try:
        magnitude = float(mag) if mag.strip() else 1.0
    except ValueError:
        raise UserError(f"--perturb: magnitude {mag!r} of {name!r} is not a number") from None
    if not np.isfinite(magnitude) or magnitude < 0:
        raise UserError(f"--perturb: magnitude of {name!r} must be a finite number >= 0, got {mag!r}")
    return name, magnitude


def apply_perturbation(scene: Scene, task: Task, name: str | None, magnitude: float, seed: int) -> Scene:
    if name is None:
        return scene
    if name not in PERTURBATIONS:
        raise UserError(f"perturbation: unknown name {name!r}; expected one of {', '.join(PERTURBATIONS)}")
    rng = np.random.default_rng([int(seed), STREAM_PERTURB, PERTURBATIONS.index(name), SUITE_INDEX[task.suite],
                                task.task_id])
    return _FAMILIES[name](scene, task, float(magnitude), rng)


# --- language ----------------------------------------------------------------------------------------
_ONE = (
    "grab the {o} and put it {p2} the {r}",
    "move the {o} {p2} the {r}",
    "take the {o} and set it {p} the {r}",
    "could you place the {o} {p} the {r}",
    "the {o} goes {p} the {r}, please",
)
_TWO = (
    "first put the {o1} {p1} the {r1}, then put the {o2} {p2} the {r2}",
    "move the {o1} {q1} the {r1} and after that the {o2} {q2} the {r2}",
    "place the {o1} {p1} the {r1} before you place the {o2} {p2} the {r2}",
)


def _language(scene: Scene, task: Task, m: float, rng) -> Scene:
    names = PHRASES if m < 0.5 else SYNONYMS

    def parts(g: Goal):
        o = (names[scene.names[g.obj]] + (" " + g.relation if g.relation else "")).strip()
        r = scene.names[g.receptacle]
        return o, prep(r), "into" if prep(r) == "in" else "onto", names[r]
    if len(scene.goals) == 1:
        o, p, p2, r = parts(scene.goals[0])
        text = _ONE[int(rng.integers(len(_ONE)))].format(o=o, p=p, p2=p2, r=r)
    else:
        (o1, p1, q1, r1), (o2, p2, q2, r2) = parts(scene.goals[0]), parts(scene.goals[1])
        text = _TWO[int(rng.integers(len(_TWO)))].format(o1=o1, p1=p1, q1=q1, r1=r1, o2=o2, p2=p2, q2=q2, r2=r2)
    return replace(scene, instruction=text)


# --- position ----------------------------------------------------------------------------------------
def _position(scene: Scene, task: Task, m: float, rng) -> Scene:
    xy = scene.xy.copy()
    radii = np.array([b.radius for b in scene.bodies])
    for g in scene.goals:
        lead = scene.on[g.obj] if scene.on[g.obj] >= 0 else g.obj  # move a target with what it stands on
        group = [lead] + [i for i, j in enumerate(scene.on) if j == lead]
        dist = TRUNCATE * SPREAD + 0.045 * m
        best, best_gap = None, -np.inf
        for _ in range(400):
            theta = rng.uniform(0, 2 * np.pi)
            shift = scene.means[lead] + dist * np.array([np.cos(theta), np.sin(theta)]) - xy[lead]
            trial = xy.copy()
            trial[group] += shift
            if layout_ok(trial, radii, scene.on):
                best = trial
                break
            gap = _min_gap(trial, radii, scene.on)
            if gap > best_gap:
                best, best_gap = trial, gap
        xy = best
    return replace(scene, xy=xy)


def _min_gap(xy, radii, on) -> float:
    inside = np.clip(xy[:, 0], *X_RANGE) == xy[:, 0]
    inside &= np.clip(xy[:, 1], *Y_RANGE) == xy[:, 1]
    gap = 0.0 if inside.all() else -1.0
    for i in range(len(xy)):
        for j in range(i):
            if on[i] != j and on[j] != i:
                gap = min(gap, float(np.hypot(*(xy[i] - xy[j])) - radii[i] - radii[j]))
    return gap


# --- object ------------------------------------------------------------------------------------------
def hue_rotate(c: tuple[float, float, float], angle: float) -> tuple[float, float, float]:
    """Rotate a colour about the grey axis (a hue change that keeps brightness)."""
    k = np.ones(3) / np.sqrt(3)
    v = np.asarray(c, np.float64)
    out = v * np.cos(angle) + np.cross(k, v) * np.sin(angle) + k * (k @ v) * (1 - np.cos(angle))
    return tuple(float(x) for x in np.clip(out, 0, 1))


def _recolor_one(c, angle: float) -> tuple[float, float, float]:
    """A new hue; a grey, white or black surface (which a hue rotation leaves alone) gets tinted."""
    if max(c) - min(c) < 0.15:
        vivid = hue_rotate((0.9, 0.2, 0.1), angle)
        return _mix(c, vivid, 0.6)
    return hue_rotate(c, angle)


def _recolor(body: Body, angle: float) -> Body:
    parts = tuple(replace(p, color=_recolor_one(p.color, angle), color2=_recolor_one(p.color2, angle),
                          top=None if p.top is None else _recolor_one(p.top, angle)) for p in body.parts)
    return replace(body, parts=parts)


_PATTERNS = ("plain", "band", "stripes", "vstripes", "checker", "dots", "woven")


def _retexture(body: Body, rng) -> Body:
    """Another pattern in an inverted second colour; flat parts get one that shows on their top."""
    main = max(body.parts, key=lambda p: p.z1 - p.z0).pattern
    new = str(rng.choice([p for p in _PATTERNS if p not in (main, "plain")]))
    parts = []
    for p in body.parts:
        pattern = new if p.z1 - p.z0 >= 0.02 or new in ("checker", "woven") else "checker"
        parts.append(replace(p, pattern=pattern, color2=tuple(1.0 - x * 0.7 for x in p.color)))
    return replace(body, parts=tuple(parts))


def _object(scene: Scene, task: Task, m: float, rng) -> Scene:
    target, rec = scene.goals[0].obj, scene.goals[0].receptacle
    change = str(rng.choice(["target_color", "target_size", "target_texture", "container_color",
                             "container_texture"]))
    k = target if change.startswith("target") else rec
    body = scene.bodies[k]
    angle = float(rng.choice([-1, 1])) * (0.5 + 1.8 * min(m, 1.0))
    if change.endswith("color"):
        new = _recolor(body, angle)
    elif change.endswith("size"):
        grow = 2 * body.hx * (1 + 0.2 * m) <= 0.09 and rng.random() < 0.5
        new = body.scaled(1 + 0.2 * m if grow else 1 / (1 + 0.25 * m))
    else:
        new = _retexture(body, rng)
    bodies = list(scene.bodies)
    bodies[k] = replace(new, name=body.name)
    return replace(scene, bodies=bodies)


# --- task --------------------------------------------------------------------------------------------
def _task(scene: Scene, task: Task, m: float, rng) -> Scene:
    goals = list(scene.goals)
    if scene.suite == "object":
        goals = [Goal(int(rng.choice(range(2, len(scene.names)))), goals[0].receptacle)]
    elif scene.suite == "spatial":
        goals = [task.alt]
    elif scene.suite == "goal":
        goals = [Goal(*GOAL_HELD_OUT[int(rng.integers(len(GOAL_HELD_OUT)))])]
    else:
        used = {g.obj for g in goals} | {g.receptacle for g in goals}
        spare = [i for i in range(len(scene.names)) if i not in used and scene.bodies[i].movable]
        goals[1] = Goal(int(rng.choice(spare)), goals[1].receptacle)
    text = compose(scene.suite, scene.names, goals)
    return replace(scene, goals=goals, instruction=text)


# --- environment -------------------------------------------------------------------------------------
_TABLES = (("marble", (0.86, 0.86, 0.84)), ("cloth", (0.35, 0.45, 0.62)), ("plain", (0.5, 0.52, 0.46)),
           ("wood", (0.42, 0.27, 0.16)))


def _mix(a, b, w: float):
    return tuple(float(x + (y - x) * w) for x, y in zip(a, b, strict=True))


def _environment(scene: Scene, task: Task, m: float, rng) -> Scene:
    w = min(m, 1.0)
    base = Style()
    table, color = _TABLES[int(rng.integers(len(_TABLES)))]
    theta = rng.uniform(0, 2 * np.pi)
    light_dir = (0.6 * np.cos(theta), 0.6 * np.sin(theta), -1.0)
    style = Style(
        table=table if w >= 0.5 else base.table,
        table_color=_mix(base.table_color, color, w),
        light_dir=_mix(base.light_dir, light_dir, w),
        light=float(1.0 + w * rng.choice([-0.3, 0.2])),
        tint=_mix(base.tint, tuple(rng.uniform(0.8, 1.05, 3)), w),
        spot=_mix(base.spot, tuple(rng.uniform(-0.3, 0.3, 2)), w),
        background=_mix(base.background, tuple(rng.uniform(0.15, 0.85, 3)), w),
    )
    scene = replace(scene, style=style)
    return _add_distractors(scene, int(round(2 * m)), rng)


def _add_distractors(scene: Scene, n: int, rng) -> Scene:
    names, bodies, on = list(scene.names), list(scene.bodies), list(scene.on)
    xy, means = scene.xy.copy(), scene.means.copy()
    pool = [o for o in LIBERO_OBJECTS if o not in names]
    for _ in range(n):
        if not pool:
            break
        name = pool.pop(int(rng.integers(len(pool))))
        radii = np.array([b.radius for b in bodies] + [CATALOG[name].radius])
        for _ in range(300):
            p = rng.uniform([X_RANGE[0], Y_RANGE[0]], [X_RANGE[1], Y_RANGE[1]])
            trial = np.concatenate([xy, p[None]])
            if layout_ok(trial, radii, on + [-1]):
                names.append(name)
                bodies.append(CATALOG[name])
                on.append(-1)
                xy, means = trial, np.concatenate([means, p[None]])
                break
    return replace(scene, names=names, bodies=bodies, on=on, xy=xy, means=means)


def _blur(scene: Scene, task: Task, m: float, rng) -> Scene:
    return replace(scene, blur=1.0 * m)


def blur_image(img: np.ndarray, radius: float) -> np.ndarray:
    """(H, W, 3) uint8 -> the same blurred by two box passes of `radius` pixels (close to a Gaussian)."""
    if radius <= 0:
        return img
    r = max(1, int(round(radius)))
    out = img.astype(np.float32)
    for _ in range(2):
        for axis in (0, 1):
            pad = [(0, 0)] * 3
            pad[axis] = (r + 1, r)
            c = np.cumsum(np.pad(out, pad, mode="edge"), axis=axis)
            n = out.shape[axis]
            hi = np.take(c, np.arange(2 * r + 1, 2 * r + 1 + n), axis=axis)
            lo = np.take(c, np.arange(0, n), axis=axis)
            out = (hi - lo) / (2 * r + 1)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


_FAMILIES = {"language": _language, "position": _position, "object": _object, "task": _task,
             "environment": _environment, "blur": _blur}
