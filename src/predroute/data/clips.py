"""Clips, splits and the clip sampler (paper Appendix B.1 and B.3).

A clip is (episode, t, h): the current frame t and the future frame t + h of one episode. Training
uses every valid clip start of the training episodes (Table B.1); every tenth episode is held out;
the near-center / spatial-tail split puts an episode near-center when its target object starts
within its task's median distance of the task-specific mean target position (Appendix B.3).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from predroute.data.schema import Episode
from predroute.errors import GroundTruthUnavailable, UserError

HOLDOUT_EVERY = 10  # Appendix B.1: every tenth episode held out (450 train / 50 validation of 500)


def episode_split(n_episodes: int, task_ids: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(train_ids, val_ids) int64, every tenth episode held out (Appendix B.1).

    One episode of each consecutive block of ten is held out, at position b % 10 in block b, so the
    held-out set covers every residue mod 10: it is task-balanced both for LIBERO's task-major
    ordering (a folder of per-task files) and for the interleaved order `predroute data generate`
    writes (task = i % n_tasks); a strict stride (9, 19, 29, ...) would hold out only task 9 there.
    task_ids: apply the rule within each task instead (ordinals counted per task).
    """
    if n_episodes < 0:
        raise UserError(f"n_episodes is {n_episodes}; expected a count >= 0")
    ordinal = np.arange(n_episodes)
    if task_ids is not None:
        task_ids = np.asarray(task_ids)
        if task_ids.shape != (n_episodes,):
            raise UserError(f"task_ids has shape {task_ids.shape}; expected ({n_episodes},)")
        for task in np.unique(task_ids):
            ordinal[task_ids == task] = np.arange(int((task_ids == task).sum()))
    block = ordinal // HOLDOUT_EVERY
    held = ordinal % HOLDOUT_EVERY == block % HOLDOUT_EVERY
    ids = np.arange(n_episodes, dtype=np.int64)
    return ids[~held], ids[held]


def clip_starts(episodes: Sequence[Episode], horizon: int,
                episode_ids: Sequence[int] | None = None) -> np.ndarray:
    """(n, 2) int64 rows [episode_index, t] for every t with t + horizon < T (Appendix B.1).

    episode_index indexes `episodes` (not `episode_ids`); rows are sorted by episode, then t.
    """
    if horizon < 1:
        raise UserError(f"horizon is {horizon}; expected a number of frames >= 1")
    ids = range(len(episodes)) if episode_ids is None else [int(i) for i in episode_ids]
    rows = []
    for i in ids:
        if not 0 <= i < len(episodes):
            raise UserError(f"episode id {i} is out of range; expected an index in [0, {len(episodes)})")
        n = max(len(episodes[i]) - horizon, 0)
        rows.append(np.stack([np.full(n, i), np.arange(n)], axis=1))
    return np.concatenate(rows).astype(np.int64) if rows else np.zeros((0, 2), np.int64)


def _require_gt(episodes: Sequence[Episode], feature: str) -> None:
    for i, ep in enumerate(episodes):
        if ep.gt is None:
            source = ep.meta.get("source", "in memory")
            raise GroundTruthUnavailable(
                f"episode {i} ({source} {ep.meta.get('demo', '')}) has no gt/ group: {feature} needs "
                "per-frame ground truth, which official LIBERO files do not carry")


def target_initial_positions(episodes: Sequence[Episode]) -> tuple[np.ndarray, str]:
    """((n, d) float64 target position at frame 0, unit): world table-plane xy in metres when every
    episode has gt.object_pos, else main-camera (row, col) pixels."""
    _require_gt(episodes, "the target position")
    if all(ep.gt.object_pos is not None for ep in episodes):
        pos = [ep.gt.object_pos[0, ep.gt.target_index, :2] for ep in episodes]
        return np.asarray(pos, np.float64).reshape(len(episodes), 2), "m"
    pos = [ep.gt.object_centers_px[0, ep.gt.target_index] for ep in episodes]
    return np.asarray(pos, np.float64).reshape(len(episodes), 2), "px"


def task_keys(episodes: Sequence[Episode]) -> list[tuple[str, int]]:
    """(suite, task_id) per episode: tasks of different suites never share a mean."""
    return [(ep.suite, int(ep.task_id)) for ep in episodes]


def target_distances(episodes: Sequence[Episode]) -> tuple[np.ndarray, dict[tuple[str, int], np.ndarray]]:
    """Each episode's target distance from its task-specific mean initial target position (Appendix B.3).

    Returns (distances (n,) float64, {(suite, task_id): mean position (d,)}).
    """
    pos, _ = target_initial_positions(episodes)
    keys = task_keys(episodes)
    means = {k: pos[[j for j, kj in enumerate(keys) if kj == k]].mean(axis=0) for k in dict.fromkeys(keys)}
    dist = np.array([np.linalg.norm(pos[j] - means[k]) for j, k in enumerate(keys)], np.float64)
    return dist, means


def spatial_split(episodes: Sequence[Episode]) -> np.ndarray:
    """(n_episodes,) bool, True = near-center: the target starts at most its task's median distance
    from the task-specific mean position; False = spatial tail (Appendix B.3, median split per task).

    Raises GroundTruthUnavailable when an episode has no ground truth.
    """
    _require_gt(episodes, "the near-center / spatial-tail split")
    dist, _ = target_distances(episodes)
    keys = task_keys(episodes)
    near = np.zeros(len(episodes), bool)
    for k in dict.fromkeys(keys):
        members = np.array([j for j, kj in enumerate(keys) if kj == k])
        near[members] = dist[members] <= np.median(dist[members])
    return near


class ClipSampler:
    """Batches of (frame t, frame t + h) pairs over every valid clip start of the given episodes.

    Clips are drawn without replacement in epochs, each epoch a fresh permutation seeded by
    (seed, epoch): the k-th call returns the same clips for the same seed, and `state_dict()` /
    `load_state_dict()` resume exactly (the state is just the epoch and the cursor in it).
    """

    def __init__(self, episodes: Sequence[Episode], horizon: int, episode_ids: Sequence[int] | None = None,
                 seed: int = 0, rows: np.ndarray | None = None):
        self.episodes = episodes
        self.horizon = int(horizon)
        self.seed = int(seed)
        # (n, 2) [episode_index, t]; a subclass may draw over other rows (the policy: every frame)
        self.clips = clip_starts(episodes, horizon, episode_ids) if rows is None else rows
        if len(self.clips) == 0:
            raise UserError(f"no clip of horizon {horizon} fits in the selected episodes; "
                            f"expected episodes longer than {horizon} frames")
        shapes = {episodes[i].agentview.shape[1:] for i in np.unique(self.clips[:, 0])}
        if len(shapes) > 1:
            raise UserError(f"episodes have frames of different shapes {sorted(shapes)}; expected one size "
                            "(read them with read_episodes(..., image_size=N))")
        self.epoch, self.cursor = 0, 0
        self._order = self._permutation(0)

    def _permutation(self, epoch: int) -> np.ndarray:
        return np.random.default_rng([self.seed, epoch]).permutation(len(self.clips))

    def sample_clips(self, batch: int) -> np.ndarray:
        """(batch, 2) int64 [episode_index, t] rows, the next ones of the epoch-wise permutation."""
        out = []
        while batch > 0:
            if self.cursor == len(self._order):
                self.epoch, self.cursor = self.epoch + 1, 0
                self._order = self._permutation(self.epoch)
            take = self._order[self.cursor:self.cursor + batch]
            out.append(self.clips[take])
            self.cursor += len(take)
            batch -= len(take)
        return np.concatenate(out)

    def frames(self, clips: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """uint8 (B, H, W, 3) frames at t and at t + h for (B, 2) clip rows."""
        now = np.stack([self.episodes[e].agentview[t] for e, t in clips])
        future = np.stack([self.episodes[e].agentview[t + self.horizon] for e, t in clips])
        return now, future

    def batch(self, clips: np.ndarray) -> dict[str, np.ndarray]:
        """The model's keyword inputs for (B, 2) clip rows: what the training loop feeds `forward(**batch)`."""
        now, future = self.frames(clips)
        return {"obs_t": now, "obs_th": future}

    def sample(self, batch: int) -> tuple[np.ndarray, np.ndarray]:
        """(frames_t, frames_th): uint8 (B, H, W, 3) each."""
        return self.frames(self.sample_clips(batch))

    def state_dict(self) -> dict:
        return {"seed": self.seed, "epoch": self.epoch, "cursor": self.cursor, "n_clips": len(self.clips),
                "horizon": self.horizon}

    def load_state_dict(self, state: dict) -> None:
        if int(state["n_clips"]) != len(self.clips) or int(state["horizon"]) != self.horizon:
            raise UserError(f"sampler state is for {state['n_clips']} clips of horizon {state['horizon']}; "
                            f"expected {len(self.clips)} clips of horizon {self.horizon} (same episodes)")
        self.seed, self.epoch, self.cursor = int(state["seed"]), int(state["epoch"]), int(state["cursor"])
        self._order = self._permutation(self.epoch)
