"""The vectorized rollout runner: one policy call per replanning step for all live episodes (issue 14).

`rollout` resets a `BatchEnv` and the policy with a batch of episodes, then repeats: observe the live
episodes, ask the policy for one (L, H, 7) chunk, execute its first min(replan, H) actions (openpi's
LIBERO client executes 5 of 50), masking each episode out the step it succeeds or hits the limit.
Each finished episode's record goes to `on_done` at once (the evaluator appends it to the JSONL).
An episode's outcome depends only on its own seed and actions, so a batched rollout and a
one-episode-at-a-time rollout of the same policy give the same records (tests/test_eval.py).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np

from predroute.errors import UserError
from predroute.eval.protocol import ACTION_DIM, BatchEnv, Policy


class Timer:
    """Seconds spent in the policy and in the environment (benchmarks/rollout.py's split): wall seconds,
    and CPU seconds of this process (`*_cpu`: what a machine loaded by other jobs does not inflate)."""

    def __init__(self):
        self.policy = self.env = 0.0
        self.policy_cpu = self.env_cpu = 0.0
        self.steps = 0  # environment steps (one per live episode per executed action)
        self.calls = 0  # policy calls


def check_chunk(chunk, live: int, policy: Policy) -> np.ndarray:
    """The policy's output as float32 (L, H, 7); UserError naming the policy if it is not one."""
    arr = np.asarray(chunk, np.float32)
    if arr.ndim != 3 or arr.shape[0] != live or arr.shape[1] < 1 or arr.shape[2] != ACTION_DIM:
        raise UserError(f"policy {policy.name!r}: act() must return an (L={live}, H, {ACTION_DIM}) action "
                        f"chunk for the live episodes, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise UserError(f"policy {policy.name!r}: act() returned non-finite actions")
    return arr


def rollout(env: BatchEnv, policy: Policy, tasks: Sequence[int], trials: Sequence[int], seeds: Sequence[int],
            replan: int | None = None, on_done: Callable[[list[dict]], None] | None = None,
            film: Sequence[int] = (), timer: Timer | None = None) -> tuple[list[dict], dict[int, np.ndarray]]:
    """Run B episodes to the end; returns (records in finishing order, {batch index: uint8 (T+1, S, S, 3)
    main-camera frames} for the batch positions in `film`)."""
    k = int(replan or policy.replan)
    if k < 1:
        raise UserError(f"--replan: expected a positive number of actions per chunk, got {k}")
    timer = timer or Timer()
    tasks, trials, seeds = (np.asarray(x, np.int64) for x in (tasks, trials, seeds))
    t0 = time.perf_counter()
    env.reset(tasks, trials, seeds)
    timer.env += time.perf_counter() - t0
    policy.reset(seeds)
    images = bool(getattr(policy, "uses_images", True))
    film = sorted(set(int(i) for i in film))
    reels: dict[int, list[np.ndarray]] = {i: [] for i in film}
    records: list[dict] = []
    instructions = env.instructions()
    while env.live.any():
        t0, c0 = time.perf_counter(), time.process_time()
        obs = env.observe(images)
        t1, c1 = time.perf_counter(), time.process_time()
        chunk = check_chunk(policy.act(obs), len(obs["index"]), policy)
        t2, c2 = time.perf_counter(), time.process_time()
        timer.policy += t2 - t1
        timer.policy_cpu += c2 - c1
        timer.calls += 1
        index = obs["index"]
        for j in range(min(k, chunk.shape[1])):
            rows = env.live[index]
            if not rows.any():
                break
            _film(env, reels)
            done = env.step(chunk[rows, j])
            timer.steps += int(rows.sum())
            finished = index[rows][done]
            if len(finished):
                _film(env, reels, finished)
                new = [_record(env, int(i), instructions[i]) for i in finished]
                records.extend(new)
                if on_done is not None:
                    on_done(new)
        timer.env += (t1 - t0) + (time.perf_counter() - t2)
        timer.env_cpu += (c1 - c0) + (time.process_time() - c2)
    return records, {i: np.stack(frames) for i, frames in reels.items()}


def _film(env: BatchEnv, reels: dict[int, list], last: np.ndarray | None = None) -> None:
    """Add the current frame of the filmed live episodes (or, with `last`, the final frame of those
    among `last` that just finished)."""
    if not reels:
        return
    want = [i for i in reels if (env.live[i] if last is None else i in set(last.tolist()))]
    if want:
        for i, frame in zip(want, env.frames(np.array(want)), strict=True):
            reels[i].append(frame)


def _record(env: BatchEnv, i: int, instruction: str) -> dict:
    return {"suite": env.suite, "task": int(env.tasks[i]), "condition": env.condition, "trial": int(env.trials[i]),
            "seed": int(env.seeds[i]), "success": bool(env.success[i]), "steps": int(env.steps[i]),
            "first_success": int(env.first_success[i]), "instruction": instruction}
