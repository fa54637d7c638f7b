"""The bookkeeping every `BatchEnv` shares (protocol docstring; issues 14 and 16): B episodes, each its
own simulator, stepped together, finished ones masked out, cameras rendered only when observed.

A backend subclasses `EpisodeBatch` and says how to open its episodes and read one of them
(`_open`, `_state`, `_instruction`, `_render`, `_advance`); the masking, the observation layout and
the success bookkeeping live here once.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from predroute.errors import UserError
from predroute.eval.protocol import ACTION_DIM


class EpisodeBatch:
    """Base of the tabletop and LIBERO batch environments (module docstring)."""

    suite: str
    condition: str
    size: int
    wrist: bool
    max_steps: int

    # ------------------------------------------------------------------------------ backend hooks
    def _open(self, tasks: np.ndarray, trials: np.ndarray, seeds: np.ndarray) -> list[Any]:
        """The B episodes, reset to their first step."""
        raise NotImplementedError

    def _state(self, episode) -> np.ndarray:
        """(7,) STATE_FIELDS of the episode's current step."""
        raise NotImplementedError

    def _instruction(self, episode) -> str:
        raise NotImplementedError

    def _render(self, episode) -> dict:
        """{"agentview": (S, S, 3) uint8 upright[, "wrist"]} of the current step."""
        raise NotImplementedError

    def _render_many(self, episodes: list) -> list[dict]:
        """`_render` of several episodes; a backend that renders a batch faster together overrides it."""
        return [self._render(e) for e in episodes]

    def _advance(self, episode, action: np.ndarray) -> tuple[bool, bool]:
        """Step one episode: (succeeded, hit its limit)."""
        raise NotImplementedError

    def _finished(self, i: int) -> None:
        """Called once episode `i` ends: free what it holds (render its last frame first if videos need it)."""

    # -------------------------------------------------------------------------------- protocol
    def reset(self, tasks: np.ndarray, trials: np.ndarray, seeds: np.ndarray) -> None:
        tasks, trials, seeds = (np.asarray(x, np.int64) for x in (tasks, trials, seeds))
        self.episodes = self._open(tasks, trials, seeds)
        b = len(self.episodes)
        self.tasks, self.trials, self.seeds = tasks, trials, seeds
        self.live = np.ones(b, bool)
        self.success = np.zeros(b, bool)
        self.steps = np.zeros(b, np.int64)
        self.first_success = np.full(b, -1, np.int64)
        self._cache: dict[int, dict] = {}  # batch index -> rendered obs of the current step

    def _rendered(self, i: int) -> dict:
        if i not in self._cache:
            self._cache[i] = self._render(self.episodes[i])
        return self._cache[i]

    def observe(self, images: bool = True) -> dict:
        idx = np.flatnonzero(self.live)
        eps = [self.episodes[i] for i in idx]
        obs = {"index": idx.astype(np.int64), "seed": self.seeds[idx], "t": self.steps[idx].copy(),
               "instruction": [self._instruction(e) for e in eps],
               "state": np.array([self._state(e) for e in eps], np.float32).reshape(len(eps), 7)}
        if images:
            missing = [int(i) for i in idx if int(i) not in self._cache]
            if missing:  # rendered together: a backend may batch its cameras (`_render_many`)
                self._cache.update(zip(missing, self._render_many([self.episodes[i] for i in missing]), strict=True))
            shots = [self._cache[int(i)] for i in idx]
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
            succeeded, truncated = self._advance(self.episodes[i], actions[j])
            self._cache.pop(int(i), None)
            self.steps[i] += 1
            if succeeded:
                self.success[i], self.first_success[i] = True, self.steps[i]
            done[j] = succeeded or truncated
        self.live[idx[done]] = False
        for i in idx[done]:
            self._finished(int(i))
        return done

    def frames(self, index: np.ndarray) -> np.ndarray:
        s = self.size
        return np.array([self._rendered(int(i))["agentview"] for i in np.asarray(index).reshape(-1)],
                        np.uint8).reshape(-1, s, s, 3)

    def instructions(self) -> list[str]:
        return [self._instruction(e) for e in self.episodes]

    def privileged(self) -> list[Any]:
        return self.episodes
