"""The four suites, shaped like LIBERO's, and the per-task layout distributions (Appendix B.1, B.3).

Every task has a task-specific mean position for each body plus an isotropic spread, truncated at
two standard deviations: the near-center / spatial-tail split (distance of the target from its task
mean, Appendix B.3) then means something, and the `position` perturbation can place things beyond
the training spread.

- object:  'pick up the {object} and place it in the basket', ten LIBERO-Object identities, the
           target among four distractors.
- spatial: two identical black bowls told apart only by where they are ('... the black bowl next to
           the ramekin ...'), placed on the plate.
- goal:    one scene (one layout distribution), ten goals.
- long:    two-stage tasks: two objects, in the named order.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from predroute.data.tabletop.objects import CATALOG, LIBERO_OBJECTS, PHRASES
from predroute.data.tabletop.render import Style
from predroute.data.tabletop.world import Body

SPREAD = 0.02  # training spread of every placement (metres, per axis), truncated at 2 sigma
TRUNCATE = 2.0  # offsets from the task mean are at most TRUNCATE * SPREAD
X_RANGE = (-0.28, 0.28)  # where placements may lie (metres)
Y_RANGE = (-0.19, 0.22)
GAP = 0.012  # minimum clearance between footprints


@dataclass(frozen=True)
class Goal:
    """One stage: move `obj` into/onto `receptacle`."""

    obj: int  # index of the body to move
    receptacle: int  # index of the body to put it in or on
    relation: str = ""  # how a spatial instruction names obj ("next to the ramekin")


@dataclass(frozen=True)
class Task:
    """One task of a suite: its scene, its layout distribution and its goals."""

    suite: str  # "object" | "spatial" | "goal" | "long"
    task_id: int  # index within the suite
    instruction: str  # the training instruction
    objects: tuple[str, ...]  # catalog names, in scene order (ground-truth order)
    means: tuple[tuple[float, float], ...]  # task-specific mean (x, y) of each body
    goals: tuple[Goal, ...]  # in order; goals[0].obj is the target
    on: tuple[int, ...] = ()  # per body: the body it starts on, -1 = the table
    alt: Goal | None = None  # spatial: the other bowl, named by its own place (task perturbation)

    @property
    def target_index(self) -> int:
        return self.goals[0].obj


@dataclass
class Scene:
    """One episode's initial scene: what the world, the renderer and the expert are built from."""

    suite: str
    task_id: int
    instruction: str
    bodies: list[Body]
    names: list[str]
    xy: np.ndarray  # (K, 2) float64 base positions on their supports
    on: list[int]
    goals: list[Goal]
    means: np.ndarray  # (K, 2) task-specific means
    eef0: np.ndarray  # (3,) initial grip point
    style: Style = field(default_factory=Style)
    blur: float = 0.0  # main-camera blur radius in pixels at 128 x 128 (the `blur` perturbation)

    def base(self) -> np.ndarray:
        """(K, 3) base centres: a body standing on another starts on its top surface."""
        z = np.array([0.0 if j < 0 else self.bodies[j].floor if self.bodies[j].inner else self.bodies[j].height
                      for j in self.on])
        return np.concatenate([self.xy, z[:, None]], 1)


def prep(receptacle: str) -> str:
    return "in" if receptacle == "basket" else "on"


def compose(suite: str, objects: tuple[str, ...] | list[str], goals) -> str:
    """The training instruction, in the style of the suite's LIBERO instructions."""
    def noun(g: Goal) -> str:
        return (PHRASES[objects[g.obj]] + (" " + g.relation if g.relation else "")).strip()
    g0 = goals[0]
    r0 = objects[g0.receptacle]
    if suite in ("object", "spatial"):
        return f"pick up the {noun(g0)} and place it {prep(r0)} the {PHRASES[r0]}"
    if len(goals) == 1:
        return f"put the {noun(g0)} {prep(r0)} the {PHRASES[r0]}"
    g1 = goals[1]
    r1 = objects[g1.receptacle]
    if g0.receptacle == g1.receptacle:
        return f"put both the {noun(g0)} and the {noun(g1)} {prep(r0)} the {PHRASES[r0]}"
    return f"put the {noun(g0)} {prep(r0)} the {PHRASES[r0]} and then the {noun(g1)} {prep(r1)} the {PHRASES[r1]}"


# --- layouts ----------------------------------------------------------------------------------------
def _radii(objects) -> np.ndarray:
    return np.array([CATALOG[n].radius for n in objects])


def layout_ok(xy: np.ndarray, radii: np.ndarray, on: list[int] | tuple[int, ...], gap: float = GAP) -> bool:
    """No two footprints on the table overlap and every placement is in the workspace."""
    inside = (xy[:, 0] >= X_RANGE[0]) & (xy[:, 0] <= X_RANGE[1]) & (xy[:, 1] >= Y_RANGE[0]) & (xy[:, 1] <= Y_RANGE[1])
    if not inside.all():
        return False
    for i in range(len(xy)):
        for j in range(i):
            stacked = bool(on) and (on[i] == j or on[j] == i)
            if not stacked and np.hypot(*(xy[i] - xy[j])) < radii[i] + radii[j] + gap:
                return False
    return True


def _auto_means(objects: tuple[str, ...], seed: int) -> tuple[tuple[float, float], ...]:
    """Fixed task-specific means, far enough apart that the training spread rarely collides."""
    rng = np.random.default_rng(seed)
    radii = _radii(objects)
    for slack in (0.1, 0.085, 0.07, 0.06, 0.05):
        for _ in range(200):
            xy = []
            for i in range(len(objects)):
                for _ in range(300):
                    p = rng.uniform([X_RANGE[0] + 0.02, Y_RANGE[0] + 0.02], [X_RANGE[1] - 0.02, Y_RANGE[1] - 0.02])
                    if all(np.hypot(*(p - q)) >= radii[i] + radii[j] + slack for j, q in enumerate(xy)):
                        xy.append(p)
                        break
                else:
                    break
            if len(xy) == len(objects):
                return tuple((round(float(x), 3), round(float(y), 3)) for x, y in xy)
    raise RuntimeError(f"no layout for {objects}")


def sample_layout(task: Task, rng: np.random.Generator) -> np.ndarray:
    """(K, 2) placements: task means plus truncated Gaussian offsets, resampled until collision-free."""
    means = np.asarray(task.means, np.float64)
    on = list(task.on) or [-1] * len(means)
    radii = _radii(task.objects)
    xy = means.copy()
    for _ in range(500):
        off = rng.normal(0, SPREAD, means.shape)
        norm = np.linalg.norm(off, axis=1, keepdims=True)
        off = np.where(norm > TRUNCATE * SPREAD, off * (TRUNCATE * SPREAD / np.maximum(norm, 1e-12)), off)
        xy = means + off
        for i, j in enumerate(on):
            if j >= 0:  # a body standing on another stays (almost) centred on it
                xy[i] = xy[j] + off[i] * 0.15
        if layout_ok(xy, radii, on):
            return xy
    return means.copy()


# --- the suites -------------------------------------------------------------------------------------
def _object_suite() -> list[Task]:
    tasks = []
    for i, name in enumerate(LIBERO_OBJECTS):
        distract = [LIBERO_OBJECTS[(i + k) % 10] for k in (1, 3, 6, 8)]
        objects = ("basket", name, *distract)
        goals = (Goal(1, 0),)
        tasks.append(Task("object", i, compose("object", objects, goals), objects,
                          _auto_means(objects, 1000 + i), goals))
    return tasks


_SPATIAL = [  # (relation of the target bowl, means of [target bowl, other bowl, plate, ramekin, cookie box],
    #            the body the target stands on, the other bowl's relation)
    ("between the plate and the ramekin", [(0.0, 0.05), (0.0, -0.15), (0.2, 0.05), (-0.17, 0.05), (-0.19, -0.14)], -1, "at the front"),
    ("next to the ramekin", [(-0.05, 0.16), (0.17, -0.12), (0.16, 0.12), (-0.22, 0.16), (-0.18, -0.1)], -1, "on the right"),
    ("from table center", [(0.0, 0.03), (-0.21, 0.15), (0.2, -0.1), (0.2, 0.15), (-0.2, -0.12)], -1, "on the left"),
    ("on the cookie box", [(0.12, 0.12), (-0.15, -0.08), (-0.12, 0.14), (0.18, -0.12), (0.12, 0.12)], 4, "at the front"),
    ("next to the cookie box", [(-0.02, -0.12), (0.1, 0.17), (0.21, 0.0), (-0.2, 0.14), (-0.2, -0.1)], -1, "at the back"),
    ("on the ramekin", [(-0.12, -0.1), (0.18, 0.14), (0.15, -0.1), (-0.12, -0.1), (-0.15, 0.15)], 3, "at the back"),
    ("next to the plate", [(0.2, 0.12), (-0.18, -0.12), (0.0, 0.12), (-0.2, 0.1), (0.16, -0.12)], -1, "at the front"),
    ("on the left", [(-0.22, 0.02), (0.22, 0.02), (0.0, 0.14), (0.12, -0.14), (-0.06, -0.15)], -1, "on the right"),
    ("at the front", [(0.05, -0.14), (-0.05, 0.16), (0.2, 0.08), (-0.2, 0.02), (-0.19, -0.15)], -1, "at the back"),
    ("at the back", [(0.1, 0.17), (-0.02, -0.12), (-0.18, 0.1), (0.22, -0.14), (0.19, 0.02)], -1, "at the front"),
]


def _spatial_suite() -> list[Task]:
    objects = ("black_bowl", "black_bowl", "plate", "ramekin", "cookie_box")
    tasks = []
    for i, (rel, means, on_t, alt_rel) in enumerate(_SPATIAL):
        goals = (Goal(0, 2, rel),)
        on = (on_t, -1, -1, -1, -1)
        tasks.append(Task("spatial", i, compose("spatial", objects, goals), objects, tuple(means), goals, on,
                          Goal(1, 2, alt_rel)))
    return tasks


GOAL_OBJECTS = ("plate", "basket", "tray", "black_bowl", "mug", "wine_bottle", "cream_cheese")
GOAL_MEANS = ((0.0, -0.145), (0.19, 0.13), (-0.19, 0.13), (0.0, 0.14), (0.2, -0.1), (-0.2, -0.1), (0.0, 0.0))
GOAL_PAIRS = ((3, 0), (6, 1), (5, 1), (4, 0), (6, 0), (3, 1), (4, 1), (5, 2), (6, 2), (3, 2))
GOAL_HELD_OUT = ((4, 2), (5, 0))  # (object, receptacle) pairs no training task asks for


def _goal_suite() -> list[Task]:
    return [Task("goal", i, compose("goal", GOAL_OBJECTS, (Goal(o, r),)), GOAL_OBJECTS, GOAL_MEANS, (Goal(o, r),))
            for i, (o, r) in enumerate(GOAL_PAIRS)]


_LONG = [  # (first object, its receptacle, second object, its receptacle, distractors)
    ("alphabet_soup", "basket", "tomato_sauce", "basket", ("cream_cheese", "ketchup")),
    ("cream_cheese", "basket", "butter", "basket", ("milk", "orange_juice")),
    ("black_bowl", "plate", "mug", "basket", ("chocolate_pudding",)),
    ("ketchup", "basket", "milk", "plate", ("bbq_sauce",)),
    ("milk", "basket", "orange_juice", "basket", ("butter", "salad_dressing")),
    ("salad_dressing", "basket", "bbq_sauce", "basket", ("alphabet_soup",)),
    ("mug", "plate", "chocolate_pudding", "tray", ("ketchup",)),
    ("butter", "basket", "ketchup", "tray", ("milk",)),
    ("alphabet_soup", "basket", "cream_cheese", "basket", ("tomato_sauce",)),
    ("black_bowl", "plate", "milk", "basket", ("orange_juice",)),
]


def _long_suite() -> list[Task]:
    tasks = []
    for i, (o1, r1, o2, r2, distract) in enumerate(_LONG):
        recs = list(dict.fromkeys([r1, r2]))
        objects = (*recs, o1, o2, *distract)
        goals = (Goal(len(recs), recs.index(r1)), Goal(len(recs) + 1, recs.index(r2)))
        tasks.append(Task("long", i, compose("long", objects, goals), objects, _auto_means(objects, 2000 + i), goals))
    return tasks


SUITES: dict[str, list[Task]] = {
    "object": _object_suite(),
    "spatial": _spatial_suite(),
    "goal": _goal_suite(),
    "long": _long_suite(),
}
SUITE_INDEX = {name: i for i, name in enumerate(SUITES)}

# independent random streams of an episode: a perturbation never shifts the draws of another stream
STREAM_LAYOUT, STREAM_GRIPPER, STREAM_EXPERT, STREAM_PERTURB, STREAM_DART, STREAM_BELIEF = 0, 1, 2, 3, 4, 5


def stream(seed: int, kind: int, task: Task, sub: int = 0) -> np.random.Generator:
    return np.random.default_rng([int(seed), kind, SUITE_INDEX[task.suite], task.task_id, sub])


def sample_scene(task: Task, seed: int) -> Scene:
    """The unperturbed initial scene of episode `seed` of `task`."""
    xy = sample_layout(task, stream(seed, STREAM_LAYOUT, task))
    g = stream(seed, STREAM_GRIPPER, task)
    eef0 = np.array([g.uniform(-0.06, 0.06), g.uniform(-0.14, -0.08), g.uniform(0.24, 0.3)])
    on = list(task.on) or [-1] * len(task.objects)
    return Scene(task.suite, task.task_id, task.instruction, [CATALOG[n] for n in task.objects], list(task.objects),
                 xy, on, list(task.goals), np.asarray(task.means, np.float64), eef0)
