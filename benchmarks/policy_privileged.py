"""Is it perception or control? Behaviour cloning with perfect perception, and with none (issue 13).

The `cpu` policy succeeds in about one episode in ten and descends farther from the target than a
policy ignoring the images would (docs/results/policy_cpu). This script trains, on the policy's own
demonstrations (25 per task over the four suites, the cached `cpu`-preset data), a small MLP that
regresses the next 16 normalized actions (MSE) from
- `blind`: the normalized proprioceptive state and a one-hot of the task (40): no perception at all;
- `privileged`: the same plus every body's centre relative to the gripper, read from the simulator
  (padded to 7 bodies, with a mask): perfect perception.
It is then evaluated closed loop through `predroute eval policy`'s evaluator (`evaluate` with its own
`make_policy`, replanning every 8 actions as the `cpu` policy does, paired episodes), optionally with
the privileged positions off by a per-episode Gaussian belief error (`--eval-errors`, the expert's
`belief_offset`). `privileged` bounds what this recipe reaches when perception is solved; `blind` is
the learned counterpart of `--policy expert:blind` (benchmarks/expert_precision.py).

`--vla RUN` asks the same of the VLA itself: a run trained with `predroute train policy --privileged True`
reads the same body features in its state token (`policies.normalize.body_features`), and is evaluated
here with the simulator's bodies handed in (the evaluator's observations never carry them).

    python benchmarks/policy_privileged.py --out runs/privileged [--modes blind privileged] [--steps 6000]
        [--eval-errors 0 5 10 20] [--trials 10] [--suites object spatial goal long]
    python benchmarks/policy_privileged.py --summarize runs/privileged
    python benchmarks/policy_privileged.py --out runs/privileged_centring --grasp centring
    python benchmarks/policy_privileged.py --out runs/privileged_b32 --grasp centring --steps 4000 --batch 32
    predroute train policy --preset cpu --grasp centring --privileged True --blind True --out runs/oracle-vla
    python benchmarks/policy_privileged.py --out runs/privileged_vla --grasp centring --vla runs/oracle-vla [--curve]

`--grasp centring` trains on demonstrations generated with the world's centring grasp rule and
evaluates on `--backend tabletop-centring` (fingers that push an off-centre body to their centre
line, as real ones do; `World`).

OUT/<mode>/model.pt and train.json (loss per window, CPU seconds; a finished model is reused),
OUT/<mode>/eval_<error>mm/ evaluation folders (resumable), OUT/privileged.json and privileged.md.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402

HORIZON = 16  # the cpu policy's action chunk
REPLAN = 8  # ... of which it executes this many
SUITES = ("object", "spatial", "goal", "long")


def task_row(suite: str, task_id: int) -> int:
    from predroute.data.tabletop import SUITES as TASKS

    return sum(len(TASKS[s]) for s in SUITES[:SUITES.index(suite)]) + int(task_id)


def features(mode: str, state_n: np.ndarray, eef: np.ndarray, centers: np.ndarray, row: int) -> np.ndarray:
    """One input row: normalized state (7), task one-hot (40) and, for `privileged`, each body's centre
    minus the gripper's over BODY_SCALE and a presence mask (`policies.normalize.body_features`)."""
    onehot = np.zeros(40, np.float32)
    onehot[row] = 1
    parts = [np.asarray(state_n, np.float32), onehot]
    if mode == "privileged":
        from predroute.policies.normalize import body_features

        parts.append(body_features(centers, eef))
    return np.concatenate(parts)


def in_dim(mode: str) -> int:
    from predroute.policies.config import BODIES

    return 7 + 40 + (BODIES * 4 if mode == "privileged" else 0)


def build(mode: str, width: int = 512, objective: str = "mse") -> nn.Module:
    """The MLP: inputs -> the chunk (`mse`), or inputs, a noisy chunk and its flow time -> the velocity (`flow`)."""
    extra = HORIZON * 7 + 1 if objective != "mse" else 0
    net = nn.Sequential(nn.Linear(in_dim(mode) + extra, width), nn.GELU(), nn.Linear(width, width), nn.GELU(),
                        nn.Linear(width, width), nn.GELU(), nn.Linear(width, HORIZON * 7))
    net.objective = objective
    return net


def chunk_loss(net: nn.Module, x: torch.Tensor, y: torch.Tensor, objective: str) -> torch.Tensor:
    """MSE on the chunk, or the policy's flow matching (pi0, `policies.model.flow_loss`): x_t = t eps +
    (1 - t) a with t ~ Beta(1.5, 1), target velocity eps - a."""
    if objective == "mse":
        return nn.functional.mse_loss(net(x), y)
    noise = torch.randn(y.shape)
    if objective == "flow1":  # the flow at t = 1 only: one Euler step is the regression of the mean chunk
        t = torch.ones(len(y), 1)
        return nn.functional.mse_loss(net(torch.cat([x, noise, t], 1)), noise - y)
    t = torch.distributions.Beta(1.5, 1.0).sample((len(y), 1)) * 0.999 + 0.001
    return nn.functional.mse_loss(net(torch.cat([x, t * noise + (1 - t) * y, t], 1)), noise - y)


def sample_chunk(net: nn.Module, x: torch.Tensor, noise: torch.Tensor, objective: str, steps: int = 10) -> torch.Tensor:
    """The chunk (B, H * 7): the MLP's output, or Euler integration of its flow from noise at t = 1 to t = 0
    in `steps` steps (the policy's 10)."""
    if objective == "mse":
        return net(x)
    steps = 1 if objective == "flow1" else steps
    a, dt = noise, -1.0 / steps
    for i in range(steps):
        t = torch.full((len(x), 1), 1.0 + i * dt)
        a = a + dt * net(torch.cat([x, a, t], 1))
    return a


def dataset(mode: str, demos_per_task: int, size: int = 64, grasp: str = "strict"):
    """(x, y, norm_stats): every frame of the cached demonstrations of the four suites."""
    from predroute.data.hdf5 import read_episodes
    from predroute.data.tabletop import SUITES as TASKS
    from predroute.policies.normalize import compute_norm_stats, normalizers
    from predroute.train.data import cached_tabletop

    episodes = []
    for suite in SUITES:
        path = cached_tabletop(suite, demos_per_task * len(TASKS[suite]), size, 0, wrist=True, grasp=grasp)
        episodes += [(suite, ep) for ep in read_episodes(path, image_size=size, wrist=False)]
    stats = compute_norm_stats([ep for _, ep in episodes])
    action_n, state_n = normalizers(stats)
    xs, ys = [], []
    for suite, ep in episodes:
        row, acts, states = task_row(suite, ep.task_id), action_n(ep.actions), state_n(ep.state)
        last = len(ep) - 1
        for t in range(len(ep)):
            xs.append(features(mode, states[t], ep.gt.eef_pos[t], ep.gt.object_pos[t], row))
            ys.append(acts[np.minimum(t + np.arange(HORIZON), last)].ravel())
        ep.agentview = None  # frames are not needed: free them as we go
    return np.stack(xs), np.stack(ys).astype(np.float32), stats, len(episodes)


def train(mode: str, out: Path, steps: int, demos_per_task: int, seed: int, batch: int = 256, lr: float = 1e-3,
          grasp: str = "strict", objective: str = "mse"):
    from predroute.io import atomic_json, atomic_path

    folder = out / mode
    if (folder / "model.pt").exists():
        saved = torch.load(folder / "model.pt", weights_only=False)
        net = build(mode, objective=saved.get("objective", "mse"))
        net.load_state_dict(saved["model"])
        return net.eval(), saved["stats"]
    folder.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    torch.set_num_threads(1)
    x, y, stats, n_eps = dataset(mode, demos_per_task, grasp=grasp)
    x_t, y_t = torch.from_numpy(x), torch.from_numpy(y)
    net = build(mode, objective=objective)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    rng = np.random.default_rng(seed)
    start, window, curve = time.process_time(), [], []
    print(f"{mode}: {len(x)} frames of {n_eps} episodes, {steps} steps x batch {batch}", flush=True)
    for step in range(1, steps + 1):
        for group in opt.param_groups:
            group["lr"] = lr * min(1.0, step / 200) * 0.5 * (1 + math.cos(math.pi * step / steps))
        rows = torch.from_numpy(rng.integers(0, len(x), batch))
        loss = chunk_loss(net, x_t[rows], y_t[rows], objective)
        opt.zero_grad()
        loss.backward()
        opt.step()
        window.append(loss.item())
        if step % 500 == 0 or step == steps:
            curve.append({"step": step, "loss": float(np.mean(window)), "cpu_s": time.process_time() - start})
            window = []
            print(json.dumps(curve[-1]), flush=True)
    with atomic_path(folder / "model.pt") as tmp:
        torch.save({"model": net.state_dict(), "stats": stats, "mode": mode, "objective": objective}, tmp)
    atomic_json(folder / "train.json", {"mode": mode, "steps": steps, "batch": batch, "lr": lr, "seed": seed,
                                        "demos_per_task": demos_per_task, "frames": len(x), "episodes": n_eps,
                                        "grasp": grasp, "objective": objective,
                                        "curve": curve})
    return net.eval(), stats


class MLPPolicy:
    """The trained MLP through the evaluator's Policy protocol; reads the simulator's bodies (privileged)
    from `env.privileged()`, optionally through a per-episode belief error (metres)."""

    image_size, wrist, replan, uses_images = None, False, REPLAN, False

    def __init__(self, env, net: nn.Module, stats: dict, mode: str, error: float = 0.0, replan: int = REPLAN):
        from predroute.policies.normalize import normalizers

        self.env, self.net, self.mode, self.error, self.replan = env, net, mode, float(error), int(replan)
        self.action_n, self.state_n = normalizers(stats)
        self.name = f"bc-{mode}" + (f"-err{1000 * self.error:g}mm" if self.error else "")

    def reset(self, seeds: np.ndarray) -> None:
        self.offsets = belief_offsets(self.env, seeds, self.error)

    @torch.no_grad()
    def act(self, obs: dict) -> np.ndarray:
        from predroute.policies.runner import episode_noise

        eps = self.env.privileged()
        rows = [features(self.mode, self.state_n(obs["state"][j]), eps[i].world.eef,
                         eps[i].world.centers() + self.offsets[i], task_row(self.env.suite, self.env.tasks[i]))
                for j, i in enumerate(obs["index"])]
        noise = episode_noise(obs["seed"], obs["t"], (HORIZON, 7)).reshape(len(rows), HORIZON * 7)  # the VLA's draws
        pred = sample_chunk(self.net, torch.from_numpy(np.stack(rows)), noise, self.net.objective)
        pred = pred.numpy().reshape(len(rows), HORIZON, 7)
        return self.action_n.inverse(pred)


def belief_offsets(env, seeds: np.ndarray, error: float) -> list[np.ndarray]:
    """Per episode of `env`, its bodies' (K, 3) belief error: the expert's `belief_offset` of that size
    (metres per axis, horizontal), drawn from the episode seed; zeros for error 0."""
    from predroute.data.tabletop.expert import belief_offset

    return [np.concatenate([belief_offset(e.scene, int(s), error), np.zeros((len(e.scene.bodies), 1))], 1)
            for e, s in zip(env.privileged(), seeds, strict=True)]


class VLAWithBodies:
    """A VLA run trained with `--privileged True` through the evaluator: each observation gains the
    simulator's bodies (`obs["bodies"]`, `policies.normalize.body_features`), optionally off by a
    per-episode belief error (metres), which the evaluator never hands a policy itself."""

    def __init__(self, env, runner, error: float = 0.0):
        self.env, self.runner, self.error = env, runner, float(error)
        self.image_size, self.wrist, self.replan = runner.image_size, runner.wrist, runner.replan
        self.name = runner.name + (f"-err{1000 * self.error:g}mm" if self.error else "")

    def reset(self, seeds: np.ndarray) -> None:
        self.offsets = belief_offsets(self.env, seeds, self.error)
        self.runner.reset(seeds)

    def act(self, obs: dict) -> np.ndarray:
        from predroute.policies.normalize import body_features

        eps = self.env.privileged()
        bodies = [body_features(eps[i].world.centers() + self.offsets[i], eps[i].world.eef) for i in obs["index"]]
        return self.runner.act({**obs, "bodies": np.stack(bodies)})


def oracle_factory(where: Path, error_mm: float):
    """The evaluator's `make_policy` for a `--privileged True` VLA run (or one of its checkpoints). The
    runner is the one `make_config` loaded to read what the environment renders (`eval.baselines.load_run`
    keeps it), not a second copy."""
    from predroute.eval.baselines import load_run

    runner = load_run(str(where))
    if not runner.privileged:
        raise SystemExit(f"--vla {where}: not trained with --privileged True (evaluate it with `predroute eval policy`)")
    return lambda backend, env: VLAWithBodies(env, runner, error_mm / 1000)


def evaluate_vla(run: Path, error_mm: float, out: Path, suites, trials: int, seed: int, backend: str,
                 videos: int = 1) -> dict:
    """Evaluate a `--privileged True` VLA run closed loop (paired episodes, as `predroute eval policy`)."""
    from predroute.eval.evaluate import evaluate, make_config

    cfg = make_config(run=str(run), policy=None, suites=tuple(suites), conditions=("none",), trials=trials,
                      seed=seed, replan=None, backend=backend, batch=0, videos=videos)
    return evaluate(cfg, out / f"vla-{Path(run).name}" / f"eval_{error_mm:g}mm",
                    make_policy=oracle_factory(run, error_mm))


def vla_curve(run: Path, error_mm: float, out: Path, suites, trials: int, seed: int) -> dict:
    """`predroute eval curve`'s learning curve (every kept checkpoint and the final weights, the same
    episodes at each) of a `--privileged True` VLA run, into OUT/vla-<run>/curve_<error>mm/."""
    from predroute.eval.curve import write_curve

    return write_curve(Path(run), trials, tuple(suites), seed, out / f"vla-{Path(run).name}" / f"curve_{error_mm:g}mm",
                       policy_for=lambda where: oracle_factory(where, error_mm))


def evaluate_mlp(net, stats, mode: str, error_mm: float, out: Path, suites, trials: int, seed: int,
                 grasp: str = "strict", replan: int = REPLAN) -> dict:
    from predroute.eval.evaluate import evaluate, make_config
    from predroute.eval.tabletop import backend_name

    backend = backend_name(grasp)
    cfg = make_config(run=None, policy="expert", suites=tuple(suites), conditions=("none",), trials=trials,
                      seed=seed, replan=None, backend=backend, batch=0, videos=0)
    tag = f"{error_mm:g}mm" + ("" if replan == REPLAN else f"_replan{replan}")
    cfg = replace(cfg, policy=f"bc-{mode}-err{tag}", replan=replan)
    return evaluate(cfg, out / mode / f"eval_{tag}",
                    make_policy=lambda backend, env: MLPPolicy(env, net, stats, mode, error_mm / 1000, replan))


def summarize(out: Path) -> dict:
    from predroute.io import atomic_json, atomic_text
    from predroute.provenance import git_commit

    rows = []
    for results in sorted(out.glob("*/eval_*mm*/results.json")):
        if not (results.parents[1] / "train.json").is_file():  # a --vla evaluation: compare it with `predroute eval compare`
            continue
        r = json.loads(results.read_text())
        mode, error = results.parts[-3], float(results.parts[-2][len("eval_"):].split("mm")[0])
        cells = {s: r["cells"][s]["none"] for s in r["config"]["suites"]}
        trained = json.loads((results.parents[1] / "train.json").read_text())
        rows.append({"mode": mode, "error_mm": error, "objective": trained.get("objective", "mse"), "cells": cells, "backend": r["config"]["backend"],
                     "replan": r["config"]["replan"] or REPLAN,
                     "mean": float(np.mean([c["estimate"] for c in cells.values()])),
                     "train_steps": trained["steps"], "train_batch": trained["batch"], "train_cpu_s": trained["curve"][-1]["cpu_s"],
                     "final_loss": trained["curve"][-1]["loss"], "eval_commit": r["commit"]})
    if not rows:
        raise SystemExit(f"{out}: no finished evaluations (run without --summarize first)")
    rows.sort(key=lambda r: (r["mode"], -r["replan"], r["error_mm"]))
    suites = list(rows[0]["cells"])
    lines = ["| inputs | backend | replan | belief error (mm, per axis) | " + " | ".join(suites)
             + " | mean | train steps x batch | train CPU min | final loss |", "|---|---|---:|---:|" + "---:|" * (len(suites) + 4)]
    for r in rows:
        cells = " | ".join(f"{c['estimate']:.1f} [{c['low']:.1f}, {c['high']:.1f}]" for c in r["cells"].values())
        lines.append(f"| {r['mode']}{'' if r['objective'] == 'mse' else ' (' + r['objective'] + ')'} | {r['backend']} | {r['replan']} | {r['error_mm']:g} | {cells} | {r['mean']:.1f} | {r['train_steps']} x {r['train_batch']} | "
                     f"{r['train_cpu_s'] / 60:.1f} | {r['final_loss']:.4f} |")
    result = {"rows": rows, "commit": git_commit()}
    lines += ["", "Closed-loop success (%) on the unperturbed tabletop suites with 95% episode-bootstrap intervals, "
              "MLP behaviour cloning of 16-action chunks (replan: actions executed per chunk); "
              "`benchmarks/policy_privileged.py`, "
              f"commit {result['commit']}."]
    atomic_json(out / "privileged.json", result)
    atomic_text(out / "privileged.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return result


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path)
    ap.add_argument("--modes", nargs="+", default=["blind", "privileged"], choices=["blind", "privileged"])
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--batch", type=int, default=256, help="samples per step (the cpu VLA preset's is 32)")
    ap.add_argument("--objective", default="mse", choices=["mse", "flow", "flow1"],
                    help="regress the chunk; learn its flow (the VLA's objective, 10 Euler steps at inference); "
                         "or the flow at t = 1 only, sampled in one Euler step (a regression through the flow's interface)")
    ap.add_argument("--demos-per-task", type=int, default=25)
    ap.add_argument("--eval-errors", type=float, nargs="+", default=[0.0],
                    help="belief errors (mm per axis) of the privileged positions at evaluation")
    ap.add_argument("--suites", nargs="+", default=list(SUITES))
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--replan", type=int, nargs="+", default=[REPLAN],
                    help="actions of each 16-action chunk executed before asking again (each one evaluation)")
    ap.add_argument("--grasp", default="strict", choices=["strict", "centring"],
                    help="the world's grasp rule of the demonstrations and of the evaluation")
    ap.add_argument("--vla", type=Path, nargs="+", default=None, metavar="RUN",
                    help="instead of training MLPs: evaluate VLA runs trained with `predroute train policy "
                         "--privileged True` (the same bodies, --eval-errors, --suites, --trials) into OUT/vla-<run>/")
    ap.add_argument("--backend", default=None, help="with --vla: the evaluation backend (default: the grasp's tabletop)")
    ap.add_argument("--curve", action="store_true",
                    help="with --vla: the learning curve over every kept checkpoint instead (as `predroute eval curve`)")
    ap.add_argument("--summarize", type=Path)
    args = ap.parse_args(argv)
    from predroute.provenance import git_commit

    git_commit()  # read now, so the file written at the end names the code that ran
    if args.summarize is None:
        if args.out is None:
            ap.error("give --out (train and evaluate) or --summarize (collect)")
        if args.vla:
            from predroute.eval.tabletop import backend_name

            for run in args.vla:
                for e in args.eval_errors:
                    if args.curve:  # the grasp rule is the run's own, as in `predroute eval curve`
                        vla_curve(run, e, args.out, args.suites, args.trials, args.seed)
                    else:
                        evaluate_vla(run, e, args.out, args.suites, args.trials, args.seed,
                                     args.backend or backend_name(args.grasp))
            return
        for mode in args.modes:
            net, stats = train(mode, args.out, args.steps, args.demos_per_task, args.seed, batch=args.batch,
                               grasp=args.grasp, objective=args.objective)
            for replan in args.replan:
                for e in (args.eval_errors if mode == "privileged" else [0.0]):
                    evaluate_mlp(net, stats, mode, e, args.out, args.suites, args.trials, args.seed, args.grasp, replan)
        args.summarize = args.out
    summarize(args.summarize)


if __name__ == "__main__":
    main()
