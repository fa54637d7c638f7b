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
from predroute.data.tabletop.expert import belief_offset
from predroute.data.tabletop.wrist import render_many
from predroute.errors import UserError
from predroute.eval.batch import EpisodeBatch
from predroute.eval.protocol import DEFAULT_IMAGE_SIZE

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

    def render(self, wrist: tuple | None = None) -> dict:
        """The obs of the current state; `wrist`: its wrist frame and ids, already rendered (`render_many`)."""
        return TabletopEnv._observe(self, wrist)


class TabletopBatchEnv(EpisodeBatch):
    """`BatchEnv` over B tabletop episodes of one suite under one condition (protocol docstring)."""

    def __init__(self, suite: str, condition: str, size: int = DEFAULT_IMAGE_SIZE, wrist: bool = False,
                 max_steps: int | None = None, grasp: str = "strict"):
        self.suite, self.condition, self.grasp = suite, canonical_condition(condition), grasp
        self.size, self.wrist = int(size), bool(wrist)
        self.max_steps = int(max_steps or EPISODE_LIMITS[suite])
        self.reset(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64))  # an empty batch

    def _open(self, tasks: np.ndarray, trials: np.ndarray, seeds: np.ndarray) -> list[_Episode]:
        perturb = None if self.condition == "none" else self.condition
        episodes = [_Episode(self.suite, int(t), self.size, self.wrist, perturb, max_steps=self.max_steps,
                             grasp=self.grasp) for t in tasks]
        for env, seed in zip(episodes, seeds, strict=True):
            env.reset(int(seed))
        return episodes

    def _state(self, episode: _Episode) -> np.ndarray:
        return _state(episode)

    def _instruction(self, episode: _Episode) -> str:
        return episode.scene.instruction

    def _render(self, episode: _Episode) -> dict:
        return episode.render()

    def _render_many(self, episodes: list[_Episode]) -> list[dict]:
        """The main cameras one by one, the wrist cameras in one `wrist.render_many` call (the same frames)."""
        if not self.wrist:
            return [e.render() for e in episodes]
        shots = render_many([e.wrist_renderer for e in episodes], [e.world for e in episodes])
        return [e.render(shot) for e, shot in zip(episodes, shots, strict=True)]

    def _advance(self, episode: _Episode, action: np.ndarray) -> tuple[bool, bool]:
        _, _, terminated, truncated, _ = episode.step(action)
        return bool(terminated), bool(truncated)


def _state(env: TabletopEnv) -> np.ndarray:
    """(7,) STATE_FIELDS of the current step, as `TabletopEnv` puts them in obs["state"]."""
    from predroute.data.tabletop.env import EEF_AXIS_ANGLE

    w = env.world
    return np.array([*w.eef, *EEF_AXIS_ANGLE, w.opening], np.float32)


class ExpertPolicy:
    """The privileged scripted expert (`ScriptedExpert`, the demonstrations' own) through the Policy
    protocol: one action per call (its plan reacts to the world every step), so replan = 1.

    `belief` (metres, or "blind"; None: none) makes it plan from wrong positions (`belief_offset`): the
    precision a policy's localization needs, measured through the same evaluator (`--policy expert:0.01`,
    `--policy expert:blind`)."""

    image_size, wrist, replan, uses_images = None, False, 1, False

    def __init__(self, env: TabletopBatchEnv, belief: float | str | None = None):
        self.env, self.belief = env, belief
        self.name = "expert" if belief is None else f"expert:{belief}"

    def reset(self, seeds: np.ndarray) -> None:
        self.experts = [ScriptedExpert(e.scene, int(s), belief=None if self.belief is None else
                                       belief_offset(e.scene, int(s), self.belief))
                        for e, s in zip(self.env.privileged(), seeds, strict=True)]

    def act(self, obs: dict) -> np.ndarray:  # -> (L, 1, 7)
        eps = self.env.privileged()
        return np.stack([self.experts[i].act(eps[i].world) for i in obs["index"]])[:, None].astype(np.float32)


def backend_name(grasp: str) -> str:
    """The registered name (`protocol.BACKENDS`) of the tabletop backend with grasp rule `grasp`."""
    return "tabletop" if grasp == "strict" else f"tabletop-{grasp}"


class TabletopBackend:
    """The `Backend` of the embedded tabletop (protocol docstring). `grasp` is the world's grasp rule
    (`World`): "strict" is `tabletop`, the scenes' default; "centring" is `tabletop-centring`, fingers
    that push an off-centre body to their centre line as real ones do."""

    suites = tuple(SUITES)
    default_conditions = CONDITIONS

    def __init__(self, grasp: str = "strict"):
        self.grasp = grasp
        self.name = backend_name(grasp)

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
        return TabletopBatchEnv(suite, condition, size, wrist, grasp=self.grasp)

    def expert(self, env: TabletopBatchEnv, belief: float | str | None = None) -> ExpertPolicy:
        return ExpertPolicy(env, belief)

    @staticmethod
    def _check(suite: str) -> None:
        if suite not in SUITES:
            raise UserError(f"--suites: unknown tabletop suite {suite!r}; expected some of {', '.join(SUITES)}")


BACKEND = TabletopBackend()
CENTRING = TabletopBackend("centring")
