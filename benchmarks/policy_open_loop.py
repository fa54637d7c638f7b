"""Open-loop action error of a trained policy on demonstrations it trained on and on unseen ones
(issue 13: is the `cpu` policy's gap in fitting, in generalizing, or in closing the loop?).

The scripted expert is rolled out again from the training data's own episode seeds (`train`: the
first --per-task demonstrations of every task, which the policy saw) and from the evaluator's episode
seeds (`unseen`: trial k of task t of `predroute eval policy --seed 0`, the same initial scenes as the
closed-loop trials). Every --every steps the policy is asked for a chunk on the expert's own
observation (teacher forcing: no compounding error), and its first --replan actions are compared with
the expert's next ones:

- translation error: the L2 norm of the difference of the xyz deltas, in action units (1 = the
  largest per-step move), split by phase: `reach` before the expert first closes the gripper,
  `carry` after; beside it the expert's own mean translation norm while reaching, for scale;
- gripper agreement: the share of actions whose gripper command has the expert's sign.

Small train error with a large unseen error means the policy memorizes rather than localizes; small
errors on both with closed-loop failures mean compounding error (the regime DART addresses). With
--records the unseen episodes are split by their closed-loop outcome in an evaluation folder.

The expert's own floor (--floor K). The expert draws per-episode parameters (speed, waypoint
jitter, hover height, grasp offsets, a smooth action noise) that no single observation reveals, so
even a perfect policy cannot predict its next actions exactly. At every reach query, K re-seeded
experts are started on a copy of the world in the recorded expert's own approach segment
(`ScriptedExpert(skip=...)`), and their next --replan actions are compared with the recorded ones,
split into the `approach` (to a jittered point above the object) and the `final` approach (onto the
hover point, then the descent):
- `one draw`: the mean error of one re-seeded expert, the error of a policy that samples the
  expert's own distribution;
- `mean of K`: the error of the mean of the K draws, near the best deterministic predictor;
- `policy`: the policy's error on those same queries, like for like.
The translation error is dominated by speed: the expert's cruise speed varies by +-25% per episode,
which no frame shows. The aiming error (`lateral_mm`) keeps only where the chunk's path ends to the
side of the recorded one, in mm: a policy that localizes the object badly shows there, beside the
re-seeded experts' aiming floor (their waypoint jitter). It is scored in the approach only: in the
final approach the expert's horizontal path over a chunk is a few mm, so "sideways" is undefined.

    OMP_NUM_THREADS=1 python benchmarks/policy_open_loop.py RUN [--suites object goal] [--per-task 2] \\
        [--records RUN/curve/step_0008000/records]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from predroute.data.tabletop.expert import ScriptedExpert  # noqa: E402
from predroute.data.tabletop.world import MAX_DELTA  # noqa: E402


def demo_seeds(data_seed: int, suite: str, per_task: int, tasks: int) -> dict[tuple[int, int], int]:
    """{(task, k): episode seed} of the first `per_task` training demonstrations of each task, as
    `data generate` (and the policy's data cache) assigns them: episode i is task i % tasks."""
    from predroute.data.cli import episode_seed

    return {(i % tasks, i // tasks): episode_seed(data_seed, i) for i in range(per_task * tasks)}


def teacher_obs(policy, ep, ts: np.ndarray, seed: int) -> dict:
    """The policy's batched obs at steps ts of the expert's episode (the state k steps before too,
    for a policy with state_history k)."""
    k = policy.model.cfg.state_history if hasattr(policy, "model") else 0  # a scripted stand-in has none
    return {"agentview": ep.agentview[ts], "wrist": ep.wrist[ts] if ep.wrist is not None else None,
            "state": ep.state[ts], "state_before": ep.state[np.maximum(ts - k, 0)],
            "instruction": [ep.instruction] * len(ts), "seed": np.full(len(ts), seed), "t": ts}


def policy_chunks(policy, ep, every: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(ts, chunks): the policy's action chunk at every `every`-th step of the expert's episode `ep`
    (teacher forcing), one batched call; both the plain errors and the floor score these chunks."""
    ts = np.arange(0, len(ep), every)
    return ts, policy.act(teacher_obs(policy, ep, ts, seed))


def errors(ep, ts: np.ndarray, chunks: np.ndarray, replan: int) -> dict:
    """Per-query errors of the policy's chunks (`policy_chunks`) on episode `ep`."""
    T = len(ep)
    closes = np.flatnonzero(ep.actions[:, 6] > 0)
    first_close = int(closes[0]) if len(closes) else T
    chunk = chunks[:, :replan]  # (Q, replan, 7)
    idx = np.minimum(ts[:, None] + np.arange(replan), T - 1)
    expert = ep.actions[idx]  # (Q, replan, 7)
    trans = np.linalg.norm(chunk[..., :3] - expert[..., :3], axis=-1).mean(1)  # (Q,)
    grip = (np.sign(chunk[..., 6]) == np.sign(expert[..., 6])).mean(1)
    reach = ts < first_close
    return {"reach": trans[reach].tolist(), "carry": trans[~reach].tolist(), "grip": grip.tolist(),
            "expert_reach": np.linalg.norm(expert[reach][..., :3], axis=-1).mean(1).tolist()}


class SegmentExpert(ScriptedExpert):
    """The scripted expert, counting its waypoint segments (`segment`: 1 the approach, 2 onto the
    hover point, 3 the descent, then the grasp and the rest). Counting draws nothing."""

    def __init__(self, scene, seed: int, skip: int = 0):
        super().__init__(scene, seed, skip)
        self.segment = skip

    def _goto(self, *args, **kwargs):
        self.segment += 1
        yield from super()._goto(*args, **kwargs)


PHASES = {"approach": (1,), "final": (2, 3)}
PHASE_KEYS = {"approach": ("one", "mean", "policy", "lateral_one", "lateral_mean", "lateral_policy"),
              "final": ("one", "mean", "policy")}


def floor_queries(suite: str, task: int, seed: int, every: int, replan: int, draws: int,
                  action_noise: float = 0.0) -> dict:
    """The expert floor of one episode (see the module docstring), on the world alone (no rendering):
    {"t": reach query steps, "segment": the recorded expert's segment there, "recorded": (Q, replan,
    7), "draws": (Q, K, replan, 7)}. Re-seeded experts use seeds above 2^32, which no demonstration
    or evaluation trial uses."""
    import copy

    from predroute.data.tabletop.env import TabletopEnv

    if not 1 <= draws <= 1000:
        raise SystemExit(f"--floor: expected 1 to 1000 re-seeded experts, got {draws}")
    if action_noise:
        raise SystemExit("--floor: DART-noised demonstrations are not supported (the replay needs the noise)")
    env = TabletopEnv(suite, task, 16, False)
    env.reset(seed)
    world, expert = env.world, SegmentExpert(env.scene, seed)
    actions, segments, starts = [], [], {}
    while len(actions) < env.max_steps and not world.success():
        if len(actions) % every == 0:
            starts[len(actions)] = copy.deepcopy(world)
        actions.append(expert.act(world))
        segments.append(expert.segment)
        world.step(actions[-1])
    actions = np.asarray(actions)
    closes = np.flatnonzero(actions[:, 6] > 0)
    first_close = int(closes[0]) if len(closes) else len(actions)
    ts = np.asarray([q for q in starts if q < first_close and q + replan <= len(actions) and segments[q] <= 3], int)
    out = np.zeros((len(ts), draws, replan, 7), np.float32)
    for i, q in enumerate(ts):
        for j in range(draws):
            w = copy.deepcopy(starts[q])
            other = SegmentExpert(env.scene, 2**32 + seed * 1000 + j, skip=segments[q] - 1)
            for r in range(replan):
                out[i, j, r] = other.act(w)
                w.step(out[i, j, r])
    recorded = actions[ts[:, None] + np.arange(replan)] if len(ts) else np.zeros((0, replan, 7), np.float32)
    return {"t": ts, "segment": np.asarray(segments)[ts], "recorded": recorded, "draws": out}


def lateral_mm(chunk: np.ndarray, recorded: np.ndarray) -> np.ndarray:
    """How far (mm) a chunk's horizontal path ends to the side of the recorded one's: the component of
    the difference of their summed xy displacements across the recorded direction. Speed differences
    (along the path) do not count, so this is the aiming error. (..., replan, >=2) -> (...)."""
    d_rec = recorded[..., :2].sum(-2) * MAX_DELTA * 1000
    diff = chunk[..., :2].sum(-2) * MAX_DELTA * 1000 - d_rec
    u = d_rec / np.maximum(np.linalg.norm(d_rec, axis=-1, keepdims=True), 1e-9)
    return np.abs(diff[..., 0] * u[..., 1] - diff[..., 1] * u[..., 0])


def floor_errors(ep, fq: dict, ts: np.ndarray, chunks: np.ndarray) -> dict:
    """{phase: {"one", "mean", "policy": per-query translation errors}} on the reach queries `fq` of
    episode `ep`: one re-seeded expert, the mean of the draws, and the policy's chunks (`policy_chunks`,
    asked at steps `ts`, which hold every query step); the approach also has "lateral_one",
    "lateral_mean" and "lateral_policy", the same queries' aiming errors in mm (`lateral_mm`)."""
    q = fq["t"]
    out = {phase: {k: [] for k in PHASE_KEYS[phase]} for phase in PHASES}
    if not len(q):
        return out
    np.testing.assert_allclose(fq["recorded"], ep.actions[q[:, None] + np.arange(fq["recorded"].shape[1])],
                               atol=1e-6, err_msg="the world-only replay must reproduce the demonstration")
    rows = np.searchsorted(ts, q)
    assert np.array_equal(ts[np.minimum(rows, len(ts) - 1)], q), "every floor query must be a policy query"
    rec, draws = fq["recorded"][..., :3], fq["draws"][..., :3]
    chunk = chunks[rows, :rec.shape[1], :3]
    scores = {"one": np.linalg.norm(draws - rec[:, None], axis=-1).mean(-1).mean(1),
              "mean": np.linalg.norm(draws.mean(1) - rec, axis=-1).mean(-1),
              "policy": np.linalg.norm(chunk - rec, axis=-1).mean(-1),
              "lateral_one": lateral_mm(draws, rec[:, None]).mean(1),
              "lateral_mean": lateral_mm(draws.mean(1), rec),
              "lateral_policy": lateral_mm(chunk, rec)}
    for phase, segs in PHASES.items():
        sel = np.isin(fq["segment"], segs)
        out[phase] = {k: scores[k][sel].tolist() for k in PHASE_KEYS[phase]}
    return out


def summarize(rows: list[dict]) -> dict:
    reach = [x for r in rows for x in r["reach"]]
    carry = [x for r in rows for x in r["carry"]]
    grip = [x for r in rows for x in r["grip"]]
    scale = [x for r in rows for x in r["expert_reach"]]
    mean = lambda v: float(np.mean(v)) if v else float("nan")  # noqa: E731
    out = {"episodes": len(rows), "reach": mean(reach), "carry": mean(carry), "grip": mean(grip),
           "expert_reach": mean(scale)}
    if rows and "floor" in rows[0]:
        out["floor"] = {phase: {**{k: mean([x for r in rows for x in r["floor"][phase][k]]) for k in PHASE_KEYS[phase]},
                                "queries": sum(len(r["floor"][phase]["one"]) for r in rows)} for phase in PHASES}
    return out


def main() -> None:
    import torch

    from predroute.data.tabletop import SUITES
    from predroute.data.tabletop.env import generate_episode
    from predroute.eval.protocol import episode_seed
    from predroute.io import atomic_text, json_safe
    from predroute.policies.runner import load_model, load_policy
    from predroute.provenance import git_commit

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="a policy run directory, or RUN/checkpoints/step_N")
    p.add_argument("--suites", nargs="+", default=["object", "spatial", "goal", "long"])
    p.add_argument("--per-task", type=int, default=2, help="train and unseen episodes per task")
    p.add_argument("--every", type=int, default=8, help="steps between policy queries")
    p.add_argument("--records", default=None, help="an evaluation's records folder: split unseen by outcome")
    p.add_argument("--noise-scale", type=float, default=1.0, help="the flow's initial noise times this (0: deterministic)")
    p.add_argument("--floor", type=int, default=0, metavar="K",
                   help="also measure the expert's own floor with K re-seeded experts (0: off)")
    p.add_argument("--out", default=None, help="write open_loop.json here")
    args = p.parse_args()

    git_commit()  # read now, so the file written at the end names the code that ran
    torch.set_num_threads(1)
    _, cfg = load_model(args.run)
    policy = load_policy(args.run, noise_scale=args.noise_scale)
    size, wrist = cfg.model.image_size, cfg.model.wrist
    outcome = {}
    if args.records:
        for path in Path(args.records).glob("*__none.jsonl"):
            for line in path.read_text().splitlines():
                r = json.loads(line)
                outcome[(r["suite"], int(r["task"]), int(r["trial"]))] = bool(r["success"])
    print(f"{args.run}: teacher-forced chunks every {args.every} steps, first {policy.replan} actions scored; "
          f"{args.per_task} train and {args.per_task} unseen episodes per task; noise scale {args.noise_scale}")
    print(f"{'suite':<8}{'episodes':<18}{'n':>4}{'|expert|':>10}{'reach err':>11}{'carry err':>11}{'gripper ok':>12}")
    def score(ep, suite, task, seed):
        ts, chunks = policy_chunks(policy, ep, args.every, seed)  # asked once, scored twice
        row = errors(ep, ts, chunks, policy.replan)
        if args.floor:
            fq = floor_queries(suite, task, seed, args.every, policy.replan, args.floor, cfg.demo_noise)
            row["floor"] = floor_errors(ep, fq, ts, chunks)
        return row

    table = {}
    for suite in args.suites:
        tasks = len(SUITES[suite])
        groups: dict[str, list[dict]] = {"train": [], "unseen": [], "unseen, success": [], "unseen, failure": []}
        for (task, _k), seed in demo_seeds(cfg.data_seed, suite, args.per_task, tasks).items():
            ep = generate_episode(suite, task, seed, size, wrist, action_noise=cfg.demo_noise)
            groups["train"].append(score(ep, suite, task, seed))
        for task in range(tasks):
            for k in range(args.per_task):
                seed = episode_seed(0, suite, task, k)
                row = score(generate_episode(suite, task, seed, size, wrist), suite, task, seed)
                groups["unseen"].append(row)
                if (suite, task, k) in outcome:
                    groups["unseen, " + ("success" if outcome[suite, task, k] else "failure")].append(row)
        table[suite] = {name: summarize(rows) for name, rows in groups.items() if rows}
        for name, s in table[suite].items():
            print(f"{suite:<8}{name:<18}{s['episodes']:>4}{s['expert_reach']:>10.3f}{s['reach']:>11.3f}{s['carry']:>11.3f}{s['grip']:>12.3f}")
            for phase, f in s.get("floor", {}).items():
                aim = (f"; aiming (mm over {policy.replan} steps): one draw {f['lateral_one']:.1f}, mean "
                       f"{f['lateral_mean']:.1f}, policy {f['lateral_policy']:.1f}" if "lateral_one" in f else "")
                print(f"{'':<10}{phase + ':':<10}{f['queries']:>4} queries, expert floor: one draw {f['one']:.3f}, "
                      f"mean of {args.floor} {f['mean']:.3f}; policy {f['policy']:.3f}{aim}")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        atomic_text(out / "open_loop.json", json.dumps(json_safe(
            {"run": args.run, "commit": git_commit(), "per_task": args.per_task, "every": args.every,
             "replan": policy.replan, "noise_scale": args.noise_scale, "floor_draws": args.floor,
             "table": table}), indent=1) + "\n")


if __name__ == "__main__":
    main()
