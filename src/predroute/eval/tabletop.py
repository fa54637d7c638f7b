"""The tabletop backend of the closed-loop evaluator: B `TabletopEnv` episodes stepped together (issue 14).

Each episode is the tabletop's own `TabletopEnv` (the same reset, perturbation, physics and success
check as data generation), with rendering deferred: an episode's cameras are rendered only when the
evaluator observes them, so a privileged expert or a state-only policy costs no rendering.

Conditions are every spec `parse_perturbation` accepts ('none', 'language', 'position:0.5', 'blur:2').
Episode limits are about 1.5x the scripted expert's longest episode per suite (`EPISODE_LIMITS`).
"""

from __future__ import annotations

import numpy as np

from predroute.data.tabletop import SUITES, ScriptedExpert, TabletopEnv, parse_perturbation
from predroute.errors import UserError
from predroute.eval.protocol import ACTION_DIM, DEFAULT_IMAGE_SIZE

# The scripted expert's longest successful episode per suite over 1,440 episodes (10 tasks x 24 seeds x
# the six conditions, seeds 50,000+; `python benchmarks/rollout.py --lengths 24`, where it succeeds in
# 99.7-100% of them); the limits are 1.5x that, rounded up to ten steps (LIBERO's: 280/220/300/520).
EXPERT_LONGEST = {"object": 307, "spatial": 283, "goal": 290, "long": 428}
EPISODE_LIMITS = {s: int(np.ceil(1.5 * n / 10) * 10) for s, n in EXPERT_LONGEST.items()}
CONDITIONS = ("none", "language", "position", "object", "task", "environment")  # Table 1's six


def canonical_condition(spec: str) -> str:
    """'none', a family name at magnitude 1 ('position'), or 'name:magnitude' ('position:0.5')."""
    name, magnitude = parse_perturbation(spec)
    if name is None:
        return "none"
    return name if magnitude == 1.0 else f"{name}:{magnitude:g}"


class _Episode(TabletopEnv):
    """A `TabletopEnv` whose step does not render; `render()` gives the obs of the current state."""

    def _observe(self) -> None:
        self._success = self.world.success()

    def render(self) -> dict:
        return TabletopEnv._observe(self)


class TabletopBatchEnv:
    """`BatchEnv` over B tabletop episodes of one suite under one condition (protocol docstring)."""

    def __init__(self, suite: str, condition: str, size: int = DEFAULT_IMAGE_SIZE, wrist: bool = False,
                 max_steps: int | None = None):
        self.suite, self.condition = suite, canonical_condition(condition)
        self.size, self.wrist = int(size), bool(wrist)
        self.max_steps = int(max_steps or EPISODE_LIMITS[suite])
        self.episodes: list[_Episode] = []
        self._cache: dict[int, dict] = {}  # batch index -> rendered obs of the current step
        self.reset(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64))  # an empty batch

    def reset(self, tasks: np.ndarray, trials: np.ndarray, seeds: np.ndarray) -> None:
        tasks, seeds = np.asarray(tasks, np.int64), np.asarray(seeds, np.int64)
        perturb = None if self.condition == "none" else self.condition
        self.episodes = [_Episode(self.suite, int(t), self.size, self.wrist, perturb, max_steps=self.max_steps)
                         for t in tasks]
        for env, seed in zip(self.episodes, seeds, strict=True):
            env.reset(int(seed))
        b = len(self.episodes)
        self.tasks, self.trials, self.seeds = tasks, np.asarray(trials, np.int64), seeds
        self.live = np.ones(b, bool)
        self.success = np.zeros(b, bool)
        self.steps = np.zeros(b, np.int64)
        self.first_success = np.full(b, -1, np.int64)
        self._cache = {}

    def _rendered(self, i: int) -> dict:
        if i not in self._cache:
            self._cache[i] = self.episodes[i].render()
        return self._cache[i]

    def observe(self, images: bool = True) -> dict:
        idx = np.flatnonzero(self.live)
        eps = [self.episodes[i] for i in idx]
        obs = {"index": idx.astype(np.int64), "seed": self.seeds[idx], "t": self.steps[idx].copy(),
               "instruction": [e.scene.instruction for e in eps],
               "state": np.array([_state(e) for e in eps], np.float32).reshape(len(eps), 7)}
        if images:
            shots = [self._rendered(int(i)) for i in idx]
            s = self.size
            obs["agentview"] = np.array([o["agentview"] for o in shots], np.uint8).reshape(len(idx), s, s, 3)
            if self.wrist:
                obs["wrist"] = np.array([o["wrist"] for o in shots], np.uint8).reshape(len(idx), s, s, 3)
        return obs

    def step(self, actions: np.ndarray) -> np.ndarray:
        idx = np.flatnonzero(self.live)
        actions = np.asarray(actions)
        if actions.shape != (len(idx), ACTION_DIM):
            raise UserError(f"actions: expected shape ({len(idx)}, {ACTION_DIM}) for the live episodes, "
                            f"got {actions.shape}")
        done = np.zeros(len(idx), bool)
        for j, i in enumerate(idx):
            _, _, terminated, truncated, _ = self.episodes[i].step(actions[j])
            self._cache.pop(int(i), None)
            self.steps[i] += 1
            if terminated:
                self.success[i], self.first_success[i] = True, self.steps[i]
            done[j] = terminated or truncated
        self.live[idx[done]] = False
        return done

    def frames(self, index: np.ndarray) -> np.ndarray:
        s = self.size
        return np.array([self._rendered(int(i))["agentview"] for i in np.asarray(index).reshape(-1)],
                        np.uint8).reshape(-1, s, s, 3)

    def instructions(self) -> list[str]:
        return [e.scene.instruction for e in self.episodes]

    def privileged(self) -> list[_Episode]:
        return self.episodes


def _state(env: TabletopEnv) -> np.ndarray:
    """(7,) STATE_FIELDS of the current step, as `TabletopEnv` puts them in obs["state"]."""
    from predroute.data.tabletop.env import EEF_AXIS_ANGLE

    w = env.world
    return np.array([*w.eef, *EEF_AXIS_ANGLE, w.opening], np.float32)


class ExpertPolicy:
    """The privileged scripted expert (`ScriptedExpert`, the demonstrations' own) through the Policy
    protocol: one action per call (its plan reacts to the world every step), so replan = 1."""

    name, image_size, wrist, replan, uses_images = "expert", None, False, 1, False

    def __init__(self, env: TabletopBatchEnv):
        self.env = env

    def reset(self, seeds: np.ndarray) -> None:
        self.experts = [ScriptedExpert(e.scene, int(s)) for e, s in zip(self.env.privileged(), seeds, strict=True)]

    def act(self, obs: dict) -> np.ndarray:  # -> (L, 1, 7)
        eps = self.env.privileged()
        return np.stack([self.experts[i].act(eps[i].world) for i in obs["index"]])[:, None].astype(np.float32)


class TabletopBackend:
    """The `Backend` of the embedded tabletop (protocol docstring)."""

    name = "tabletop"
    suites = tuple(SUITES)
    default_conditions = CONDITIONS

    def n_tasks(self, suite: str) -> int:
        self._check(suite)
        return len(SUITES[suite])

    def max_steps(self, suite: str) -> int:
        self._check(suite)
        return EPISODE_LIMITS[suite]

    def condition(self, spec: str) -> str:
        return canonical_condition(spec)

    def make(self, suite: str, condition: str, size: int, wrist: bool) -> TabletopBatchEnv:
        self._check(suite)
        return TabletopBatchEnv(suite, condition, size, wrist)

    def expert(self, env: TabletopBatchEnv) -> ExpertPolicy:
        return ExpertPolicy(env)

    @staticmethod
    def _check(suite: str) -> None:
        if suite not in SUITES:
            raise UserError(f"--suites: unknown tabletop suite {suite!r}; expected some of {', '.join(SUITES)}")


BACKEND = TabletopBackend()
