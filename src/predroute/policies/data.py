"""Policy training data: demonstrations, the tokenizer and norm stats, and the batch sampler (Appendix D.1).

Without `--data` the policy trains on generated tabletop demonstrations of every suite in
`data_suites` (one multi-task policy over their tasks, as the paper trains one policy over its
suites), `demos_per_task` per task, main and wrist cameras at `data_size`, cached like the forecast
data (`predroute.train.data`). With `--data` it reads LIBERO-layout files (official ones included:
the policy needs no ground truth).

`PolicySampler` draws every frame t of every episode (epoch-wise permutations, exact resume, as the
`ClipSampler` it extends) and returns the model's keyword inputs: the main and wrist frames at t, the
main frame at min(t + h, T - 1) for the forecast target, the instruction's tokens, the normalized
state, and the chunk of the next H normalized actions (the last action repeated past the end: after
success the expert holds still with the gripper open). With `state_history` k the state is
`with_history(state_t, state_{max(t - k, 0)})`. A `privileged` policy's state also holds the
bodies' centres relative to the grip point at t, from the episode's ground truth (`gt/object_pos`,
`gt/eef_pos`; `normalize.body_features`).

With `augment_shift` = s > 0 every camera frame is translated by a random offset in [-s, s] pixels
per axis (DrQ's random shift: edge-padded by s, then cropped back). The current and future main
frames share one offset, so the forecast residual measures motion rather than the shift; the wrist
frame draws its own. Offsets are seeded by (seed, epoch, episode, t), so a resumed run draws the
same ones and every DDP rank the same for the same row.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from predroute.data.clips import ClipSampler
from predroute.errors import UserError
from predroute.policies.normalize import (
    body_features,
    compute_norm_stats,
    normalizers,
    save_norm_stats,
    with_history,
)
from predroute.policies.tokenizer import WordTokenizer


def policy_data_paths(cfg) -> list[Path]:
    """The files the policy trains on: `cfg.data`, or the cached tabletop demonstrations of each suite."""
    from predroute.train.data import cached_tabletop

    if cfg.data is not None:
        if cfg.grasp != "strict":
            raise UserError(f"--grasp {cfg.grasp}: applies to generated tabletop demonstrations; "
                            f"--data {cfg.data} is read as it is (drop one of the two)")
        if cfg.demo_noise:
            raise UserError(f"--demo-noise {cfg.demo_noise}: applies to generated tabletop demonstrations; "
                            f"--data {cfg.data} is read as it is (drop one of the two)")
        path = Path(cfg.data).expanduser()
        if not path.exists():
            raise UserError(f"--data {cfg.data}: no such file or folder (expected LIBERO-layout HDF5)")
        return [path]
    from predroute.data.tabletop import SUITES

    return [cached_tabletop(s, cfg.demos_per_task * len(SUITES[s]), cfg.data_size, cfg.data_seed, wrist=cfg.model.wrist,
                            action_noise=cfg.demo_noise, grasp=cfg.grasp)
            for s in cfg.data_suites]


def load_policy_episodes(paths: list[Path], cfg) -> list:
    """Every episode of `paths`, frames area-resized to the policy's input side, wrist frames if used."""
    from predroute.data.hdf5 import read_episodes

    episodes = []
    for path in paths:
        found = read_episodes(path, image_size=cfg.model.image_size, wrist=cfg.model.wrist)
        if cfg.model.wrist and any(ep.wrist is None for ep in found):
            raise UserError(f"{path}: has no wrist frames (obs/eye_in_hand_rgb); train with --no-wrist "
                            "or give data with the wrist camera")
        episodes += found
    if not episodes:
        raise UserError(f"{', '.join(map(str, paths))}: holds no episodes")
    return episodes


class PolicySampler(ClipSampler):
    """Training batches for `VLAPolicy.forward(**batch)` over every frame of the episodes."""

    def __init__(self, episodes, model_cfg, tokenizer: WordTokenizer, norm_stats: dict, seed: int = 0,
                 augment_shift: int = 0):
        self.augment_shift = int(augment_shift)
        rows = np.concatenate([np.stack([np.full(len(ep), i), np.arange(len(ep))], 1)
                               for i, ep in enumerate(episodes)]).astype(np.int64)
        super().__init__(episodes, model_cfg.horizon, seed=seed, rows=rows)
        self.cfg = model_cfg
        action_norm, state_norm = normalizers(norm_stats)
        self.tokens = tokenizer.encode([ep.instruction for ep in episodes])  # (E, L)
        self.actions = [action_norm(ep.actions) for ep in episodes]
        self.states = [state_norm(ep.state) for ep in episodes]
        if model_cfg.privileged:  # (T, BODIES * 4) per episode; setup_policy checked every episode has them
            # in float64, as the evaluator computes them from the simulator's state
            self.bodies = [body_features(ep.gt.object_pos.astype(np.float64), ep.gt.eef_pos.astype(np.float64))
                           for ep in episodes]

    def batch(self, clips: np.ndarray) -> dict[str, np.ndarray]:
        eps, ts = clips[:, 0], clips[:, 1]
        last = np.array([len(self.episodes[e]) - 1 for e in eps])
        chunk = np.minimum(ts[:, None] + np.arange(self.cfg.action_horizon), last[:, None])
        out = {
            "images": np.stack([self.episodes[e].agentview[t] for e, t in clips]),
            "tokens": self.tokens[eps],
            "state": np.stack([self.states[e][t] for e, t in clips]),
            "actions": np.stack([self.actions[e][c] for e, c in zip(eps, chunk, strict=True)]),
        }
        if self.cfg.state_history:
            before = np.maximum(ts - self.cfg.state_history, 0)
            out["state"] = with_history(out["state"], np.stack([self.states[e][t] for e, t in zip(eps, before, strict=True)]))
        if self.cfg.privileged:
            out["state"] = np.concatenate([out["state"], np.stack([self.bodies[e][t] for e, t in clips])], axis=1)
        if self.cfg.wrist:
            out["wrist"] = np.stack([self.episodes[e].wrist[t] for e, t in clips])
        if self.cfg.forecasts:
            future = np.minimum(ts + self.horizon, last)
            out["future"] = np.stack([self.episodes[e].agentview[t] for e, t in zip(eps, future, strict=True)])
        if self.augment_shift:
            offsets = self.shift_offsets(clips)  # (B, 2 cameras, 2 axes)
            for key in ("images", "future"):
                if key in out:
                    out[key] = random_shift(out[key], offsets[:, 0], self.augment_shift)
            if "wrist" in out:
                out["wrist"] = random_shift(out["wrist"], offsets[:, 1], self.augment_shift)
        return out

    def shift_offsets(self, clips: np.ndarray) -> np.ndarray:
        """(B, 2, 2) int offsets in [-s, s]: main and wrist camera, (dy, dx), seeded per row and epoch."""
        s = self.augment_shift
        return np.stack([np.random.default_rng([self.seed, 0xA06, self.epoch, int(e), int(t)])
                         .integers(-s, s + 1, size=(2, 2)) for e, t in clips])


def random_shift(frames: np.ndarray, offsets: np.ndarray, pad: int) -> np.ndarray:
    """(B, H, W, C) frames, frame b translated by offsets[b] = (dy, dx) pixels (|d| <= pad), edges
    repeated: the content at output (y, x) is the input's at (y - dy, x - dx), clamped to the frame."""
    b, h, w = frames.shape[:3]
    padded = np.pad(frames, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    out = np.empty_like(frames)
    for i, (dy, dx) in enumerate(np.asarray(offsets)):
        y0, x0 = pad - int(dy), pad - int(dx)
        out[i] = padded[i, y0:y0 + h, x0:x0 + w]
    return out


def check_ground_truth(episodes, paths: list[Path]) -> None:
    """A `privileged` policy reads the bodies' positions from the data's ground truth: every episode needs
    `gt/object_pos` and `gt/eef_pos` (generated tabletop demonstrations have them, official LIBERO files not)."""
    for i, ep in enumerate(episodes):
        gt = ep.gt
        if gt is None or gt.object_pos is None or gt.eef_pos is None:
            raise UserError(f"{', '.join(map(str, paths))}: episode {i} has no ground truth (gt/object_pos and "
                            "gt/eef_pos); --privileged reads the bodies' positions from it, so it trains on "
                            "generated tabletop demonstrations (drop --data or --privileged)")


def setup_policy(cfg, paths: list[Path], run: Path, is_main: bool):
    """(model, sampler) of a policy run; rank 0 writes the run's tokenizer.json and norm_stats.json."""
    from predroute.policies.model import build_policy, init_vision_tower

    episodes = load_policy_episodes(paths, cfg)
    dims = {ep.state.shape[1] for ep in episodes if ep.state is not None}
    if dims and dims != {cfg.model.state_dim}:
        raise UserError(f"policy data: states of {sorted(dims)} dims (robot_states); the model expects "
                        f"state_dim={cfg.model.state_dim}")
    if cfg.model.privileged:
        check_ground_truth(episodes, paths)
    tokenizer = WordTokenizer.fit([ep.instruction for ep in episodes], cfg.model.max_lang,
                                  cfg.model.vocab_size)
    stats = compute_norm_stats(episodes)
    if is_main:
        tokenizer.save(run)
        save_norm_stats(stats, run)
    model = build_policy(cfg.model, seed=cfg.seed)
    if cfg.init_vision is not None:  # before any checkpoint is loaded over it (a resumed run keeps its own)
        init_vision_tower(model, cfg.init_vision)
    if cfg.freeze_vision:  # no gradient reaches the tower: the optimizer holds none of it, nothing backpropagates through it
        model.vision.requires_grad_(False)
    return model, PolicySampler(episodes, cfg.model, tokenizer, stats, seed=cfg.seed,
                                augment_shift=cfg.augment_shift)
