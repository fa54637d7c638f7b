"""What the closed-loop evaluator drives: a batched environment backend and a batched policy (Section 6,
Appendix D.2; issue 14).

An evaluation is a grid of cells (suite x condition); a cell is a batch of B episodes (task, trial,
episode seed) that one `BatchEnv` steps together. The runner (`predroute.eval.runner`) asks the policy
for one action chunk per replanning step for all live episodes at once, executes its first `replan`
actions, and masks each episode out when it succeeds or reaches the suite's episode limit.

Pairing: trial k of task t gets the same episode seed under every condition (`episode_seed`), so a
backend must make the condition change only what it names and draw everything else from the seed.

A backend is registered by import path in `BACKENDS` ("name" -> "module:object"); the object is a
`Backend` (the tabletop's is `predroute.eval.tabletop:BACKEND`). The LIBERO backend plugs in the same way.

Observations (all batched over the L live episodes, in the order of `obs["index"]`):
    "agentview":   uint8 (L, S, S, 3) upright main camera
    "wrist":       uint8 (L, S, S, 3) wrist camera (only when the env was made with wrist=True)
    "state":       float32 (L, 7) eef xyz, axis-angle, gripper opening (tabletop STATE_FIELDS)
    "instruction": list[str] of length L (the perturbed one under `language` / `task`)
    "seed":        int64 (L,) episode seeds;  "t": int64 (L,) each episode's current step
    "index":       int64 (L,) each live episode's position in the batch given to `reset`
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

ACTION_DIM = 7  # LIBERO delta end-effector: dx, dy, dz, three rotation deltas, gripper (> 0 close)
DEFAULT_IMAGE_SIZE = 128  # camera side when the policy leaves `image_size` None

# backend name -> "module:attribute" of its `Backend` object (imported on first use)
BACKENDS: dict[str, str] = {
    "tabletop": "predroute.eval.tabletop:BACKEND",
    "tabletop-centring": "predroute.eval.tabletop:CENTRING",  # the tabletop with a centring grasp (World)
    "libero": "predroute.eval.libero:BACKEND",  # needs the predroute[libero] extra
}


@runtime_checkable
class Policy(Protocol):
    """A batched policy (the contract the learned VLA policy implements; Section 6)."""

    name: str  # "expert", "random", or the run's name
    image_size: int | None  # side S the environment renders the cameras at (None: DEFAULT_IMAGE_SIZE)
    wrist: bool  # whether obs carries the wrist camera
    replan: int  # actions of each returned chunk the evaluator executes before asking again

    def reset(self, seeds: np.ndarray) -> None:
        """A new batch of episodes starts; seeds: int64 (B,) their episode seeds."""

    def act(self, obs: dict) -> np.ndarray:
        """obs of the L live episodes (module docstring) -> float32 (L, H, 7) action chunk, H >= 1."""


@runtime_checkable
class BatchEnv(Protocol):
    """B episodes of one suite under one condition, stepped together; finished episodes are masked out.

    After `reset`, `live`, `success`, `steps` and `first_success` are (B,) arrays over the whole batch;
    `observe` and `step` see only the live episodes, in increasing batch order (`obs["index"]`).
    """

    suite: str
    condition: str  # canonical condition name ("none", "position", "blur:2", ...)
    size: int  # camera side S
    wrist: bool
    max_steps: int  # episode limit of this suite (steps)
    tasks: np.ndarray  # int64 (B,): task ids given to `reset`
    trials: np.ndarray  # int64 (B,): trial indices given to `reset`
    seeds: np.ndarray  # int64 (B,): episode seeds given to `reset`
    live: np.ndarray  # bool (B,): not yet succeeded and under the limit
    success: np.ndarray  # bool (B,): succeeded (an episode ends at its first success)
    steps: np.ndarray  # int64 (B,): steps taken
    first_success: np.ndarray  # int64 (B,): step of the first success, -1 if none

    def reset(self, tasks: np.ndarray, trials: np.ndarray, seeds: np.ndarray) -> None:
        """Start B episodes: task ids, trial indices and episode seeds, each int64 (B,)."""

    def observe(self, images: bool = True) -> dict:
        """The live episodes' obs (module docstring); images=False leaves the cameras out (policies
        that read only state or privileged information)."""

    def step(self, actions: np.ndarray) -> np.ndarray:
        """Apply float (L, 7) actions to the L live episodes (in `observe` order); returns bool (L,):
        which of them finished with this step (success or limit). They are then masked out."""

    def frames(self, index: np.ndarray) -> np.ndarray:
        """uint8 (n, S, S, 3) current main-camera frames of episodes `index` (rollout videos)."""

    def instructions(self) -> list[str]:
        """The B episodes' instructions (as given to the policy)."""

    def privileged(self) -> list[Any]:
        """Backend-specific per-episode simulator state for a scripted expert; never part of obs."""


class Backend(Protocol):
    """One family of environments (tabletop, LIBERO): suites, conditions, limits, construction."""

    name: str
    suites: tuple[str, ...]  # suite names in table order
    default_conditions: tuple[str, ...]  # the paper's six: none + the five LIBERO-PRO families

    def n_tasks(self, suite: str) -> int:
        """Tasks in `suite`."""

    def max_steps(self, suite: str) -> int:
        """Episode limit of `suite` (about 1.5-2x the expert's longest episode)."""

    def condition(self, spec: str) -> str:
        """Canonical name of a condition spec ('none', 'position:0.5', ...); UserError if unknown."""

    def make(self, suite: str, condition: str, size: int, wrist: bool) -> BatchEnv:
        """A batch environment for one cell."""

    def expert(self, env: BatchEnv, belief: float | str | None = None) -> Policy:
        """The scripted expert bound to `env` (reads `env.privileged()`); UserError if the backend has none.
        `belief` (metres, or "blind"): it plans from positions that far off (UserError where unsupported)."""


def episode_seed(seed: int, suite: str, task: int, trial: int) -> int:
    """Episode seed of trial `trial` of task `task`: the same under every condition (pairing), fixed by
    the evaluation seed (Appendix D.2: "ten trials per task under a fixed evaluation seed")."""
    words = [int(seed), *suite.encode(), 0, int(task), int(trial)]
    return int(np.random.SeedSequence(words).generate_state(1, np.uint32)[0])


def load_backend(name: str) -> Backend:
    """The registered backend `name` (`BACKENDS`)."""
    import importlib

    from predroute.errors import UserError

    if name not in BACKENDS:
        raise UserError(f"--backend: unknown backend {name!r}; expected one of {', '.join(BACKENDS)}")
    module, attr = BACKENDS[name].split(":")
    return getattr(importlib.import_module(module), attr)
