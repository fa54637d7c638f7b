"""Can the policy's vision tower localize the target at all? Directly supervised, from one camera frame.

The `cpu` policy's descent point does not follow the target's placement (`policy_failures.py`). This
benchmark asks the question without the action loss in the way: an encoder of the policy's shape reads
one frame and regresses, under plain MSE, where the target is, and is scored on held-out episodes.

- `--target offset`: the target's placement offset from its task mean (`Task.means`), in cm, from the
  main camera, on frames before anything has moved it. This is what the approach needs from the image:
  the offset is drawn per episode (2 cm per axis, `tasks.SPREAD`), and no state shows it.
- `--target relative`: the target's horizontal position relative to the gripper, in cm (for the wrist
  camera, which sees it from above as the gripper approaches).

The encoder reads the frame plus a task embedding (which object is the target), and a task-conditioned
attention pools its tokens: `vit` is the policy's vision tower (`models.vit.VisionTransformer`, the
`cpu` preset's 4 x 96, 2 heads); `cnn` is a small convolutional net with a spatial soft-argmax
(keypoints, Levine et al. 2016), the usual behaviour-cloning readout, for comparison. Episodes are split
by index (every fifth held out), so no held-out placement is seen in training. `blind` is the error of
predicting the training mean: an encoder that ignores the image.

`--init-tower DIR --freeze-tower` probes a trained tower instead (a policy run's, or a saved one): its
tokens are computed once and only the readout trains, so the held-out error says what its features hold
about the target's placement.

    python benchmarks/policy_localization.py --suites object --out runs/localization/vit64
    python benchmarks/policy_localization.py --scenes 250 --suites object spatial goal long \
        --init-tower runs/policy-none --freeze-tower --out runs/localization/probe-none
    python benchmarks/policy_localization.py --summarize runs/localization/*/localization.json --plot curves.png
    python benchmarks/policy_localization.py --summarize runs/localization/probe-*/localization.json --by-step towers.png
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

PHASE = (0.0, 0.4)  # share of each episode the frames are taken from (the approach)


def localization_set(episodes, suite_tasks: list[int], target: str, camera: str, window=PHASE, stride: int = 4):
    """-> (frames (N, S, S, 3) uint8, y (N, 2) cm, episode (N,), task (N,)).

    episodes: [(suite, episode index within its file, Episode)]; suite_tasks: the first global task id
    of each episode's suite (task ids are global across suites). Only frames at which the target has
    not moved from its start are kept (it has not been touched yet)."""
    from predroute.data.tabletop import SUITES

    if not 0.0 <= window[0] < window[1] <= 1.0:
        raise ValueError(f"window: expected 0 <= FROM < TO <= 1 (shares of an episode), got {window}")
    frames, ys, eps, tasks = [], [], [], []
    for (suite, index, ep), first in zip(episodes, suite_tasks, strict=True):
        gt = ep.gt
        if gt is None or gt.object_pos is None:
            raise ValueError(f"episode {index} of {suite}: no ground-truth object positions (gt/object_pos)")
        k, n = gt.target_index, len(ep)
        ts = np.arange(int(window[0] * n), int(window[1] * n), stride)
        ts = ts[np.linalg.norm(gt.object_pos[ts, k, :2] - gt.object_pos[0, k, :2], axis=1) < 1e-4]
        if target == "offset":
            mean = np.asarray(SUITES[suite][ep.task_id].means, np.float64)[k]
            y = np.repeat((gt.object_pos[0, k, :2] - mean)[None], len(ts), 0)
        elif target == "relative":
            y = gt.object_pos[ts, k, :2] - gt.eef_pos[ts, :2]
        else:
            raise ValueError(f"target: expected offset or relative, got {target!r}")
        images = ep.agentview if camera == "main" else ep.wrist
        if images is None:
            raise ValueError(f"episode {index} of {suite}: no {camera} camera frames")
        frames.append(images[ts])
        ys.append(y * 100.0)
        eps.append(np.full(len(ts), index))
        tasks.append(np.full(len(ts), first + ep.task_id))
    return (np.concatenate(frames), np.concatenate(ys).astype(np.float32), np.concatenate(eps),
            np.concatenate(tasks))


def scene_set(suite: str, scenes: int, size: int, target: str, camera: str, first: int = 0, seed: int = 0):
    """-> (frames, y cm, scene index, task), as `localization_set`, from `scenes` independent placements per
    task of `suite`: the first frame of a fresh reset (no episode is run), so every frame is its own
    placement. Scene i of task t is seeded by `scene_seed(seed, t, i)`, a range disjoint from the
    demonstrations' episode seeds; the scene index stands in for the episode index of the split."""
    from predroute.data.tabletop import SUITES
    from predroute.data.tabletop.env import TabletopEnv

    if scenes < 5:
        raise ValueError(f"scenes: expected at least 5 placements per task (every fifth is held out), got {scenes}")
    frames, ys, index, tasks = [], [], [], []
    for t in range(len(SUITES[suite])):
        env = TabletopEnv(suite, t, size=size, wrist=camera == "wrist")
        for i in range(scenes):
            obs = env.reset(scene_seed(seed, t, i))
            gt = env.ground_truth()
            k = env.scene.goals[0].obj
            if target == "offset":
                y = gt["object_pos"][k, :2] - np.asarray(env.task.means, np.float64)[k]
            elif target == "relative":
                y = gt["object_pos"][k, :2] - gt["eef_pos"][:2]
            else:
                raise ValueError(f"target: expected offset or relative, got {target!r}")
            frames.append(obs["agentview" if camera == "main" else "wrist"])
            ys.append(y * 100.0)
            index.append(i)
            tasks.append(first + t)
    return (np.stack(frames), np.asarray(ys, np.float32), np.asarray(index), np.asarray(tasks))


def scene_seed(seed: int, task: int, i: int) -> int:
    """Seed of placement i of task `task` (above 2**40: never one of `episode_seed`'s demonstration seeds)."""
    return (1 << 40) + (seed * 1000 + task) * 1_000_000 + i


def pixel_scale(episodes) -> np.ndarray:
    """(2, 2) least-squares pixels per metre of the main camera: rows of the result are the world x and
    y axes, columns the image row and column, fitted on every object's first-frame centre."""
    world = np.concatenate([ep.gt.object_pos[0, :, :2] for _, _, ep in episodes])
    pixel = np.concatenate([ep.gt.object_centers_px[0] for _, _, ep in episodes])
    coef, *_ = np.linalg.lstsq(np.c_[world, np.ones(len(world))], pixel, rcond=None)
    return coef[:2]


def held_out(episode: np.ndarray) -> np.ndarray:
    """Every fifth episode of each file is held out (bool mask over frames)."""
    return episode % 5 == 4


def slope(pred: np.ndarray, y: np.ndarray) -> float:
    """Least-squares slope of the prediction on the truth, both centred, axes pooled (1: follows it)."""
    yc, pc = y - y.mean(0), pred - pred.mean(0)
    return float((pc * yc).sum() / max(float((yc * yc).sum()), 1e-12))


def build_encoder(kind: str, tasks: int, size: int, patch: int):
    import torch
    import torch.nn as nn

    from predroute.models.config import visual_stream

    class SpatialSoftmax(nn.Module):
        """(B, C, H, W) -> (B, 2C) expected (row, column) of each channel's softmax over the grid."""

        def forward(self, f):
            b, c, h, w = f.shape
            p = f.flatten(2).softmax(-1).view(b, c, h, w)
            rows, cols = torch.linspace(-1, 1, h), torch.linspace(-1, 1, w)
            return torch.cat(((p.sum(3) * rows).sum(-1), (p.sum(2) * cols).sum(-1)), 1)

    class Localizer(nn.Module):
        def __init__(self):
            super().__init__()
            self.kind = kind
            self.task = nn.Embedding(tasks, 96)
            if kind == "vit":
                self.enc, width = visual_stream(tower_config(size, patch)), 96
            elif kind == "cnn":
                self.enc = nn.Sequential(nn.Conv2d(3, 32, 5, 2, 2), nn.ReLU(), nn.Conv2d(32, 32, 3, 1, 1), nn.ReLU(),
                                         nn.Conv2d(32, 32, 3, 1, 1), nn.ReLU(), nn.Conv2d(32, 64, 3, 1, 1))
                self.keypoints, width = SpatialSoftmax(), 128
            else:
                raise ValueError(f"encoder: expected vit or cnn, got {kind!r}")
            self.query = nn.Linear(96, 96)
            self.head = nn.Sequential(nn.Linear(width + 96, 256), nn.GELU(), nn.Linear(256, 2))

        def forward(self, x, t):
            te = self.task(t)
            if self.kind == "vit":
                tok = self.enc(x)  # (B, N, 96): attention pooling with a task-conditioned query
                att = (torch.einsum("bnd,bd->bn", tok, self.query(te)) / math.sqrt(96)).softmax(-1)
                f = torch.einsum("bn,bnd->bd", att, tok)
            else:
                f = self.keypoints(self.enc(x))
            return self.head(torch.cat((f, te), 1))

    return Localizer()


def run(args) -> dict:
    import torch
    import torch.nn.functional as F

    from predroute.data.hdf5 import read_episodes
    from predroute.data.tabletop import SUITES
    from predroute.train.data import cached_tabletop

    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    episodes, firsts, first, parts = [], [], 0, []
    scenes = getattr(args, "scenes", 0)
    for suite in args.suites:
        if scenes:
            parts.append(scene_set(suite, scenes, args.size, args.target, args.camera, first, args.seed))
        else:
            path = cached_tabletop(suite, args.demos_per_task * len(SUITES[suite]), args.size, 0, wrist=True)
            for i, ep in enumerate(read_episodes(path, image_size=args.size, wrist=args.camera == "wrist")):
                episodes.append((suite, i, ep))
                firsts.append(first)
        first += len(SUITES[suite])
    if scenes:
        frames, y, ep_index, task = (np.concatenate(c) for c in zip(*parts, strict=True))
    else:
        frames, y, ep_index, task = localization_set(episodes, firsts, args.target, args.camera, tuple(args.window))
    x = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255
    y_t, task_t = torch.from_numpy(y), torch.from_numpy(task).long()
    test = held_out(ep_index)
    train_rows, test_rows = np.where(~test)[0], np.where(test)[0]
    blind = float(np.sqrt(((y[test_rows] - y[train_rows].mean(0)) ** 2).mean()))
    net = build_encoder(args.encoder, first, args.size, args.patch)
    if getattr(args, "init_tower", None):
        net.enc.load_state_dict(tower_weights(args.init_tower))
    if getattr(args, "freeze_tower", False):  # a probe of the tower's features: its tokens once, then only the readout
        with torch.no_grad():
            net.enc.eval()
            x = torch.cat([net.enc(x[i:i + 256]) for i in range(0, len(x), 256)])
        net.enc = torch.nn.Identity()
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    rng = np.random.default_rng(args.seed)

    def score():
        net.eval()
        with torch.no_grad():
            pred = torch.cat([net(x[test_rows[i:i + 256]], task_t[test_rows[i:i + 256]])
                              for i in range(0, len(test_rows), 256)]).numpy()
        net.train()
        return float(np.sqrt(((pred - y[test_rows]) ** 2).mean())), slope(pred, y[test_rows])

    print(f"{len(x)} frames ({len(train_rows)} train, {len(test_rows)} held out, "
          f"{len(set(ep_index[test_rows]))} held-out episodes per file); blind RMSE {blind:.2f} cm", flush=True)
    curve, start, window = [], time.process_time(), []
    for step in range(1, args.steps + 1):
        lr = args.lr * min(1.0, step / 100) * 0.5 * (1 + math.cos(math.pi * step / args.steps))
        for group in opt.param_groups:
            group["lr"] = lr
        rows = rng.choice(train_rows, args.batch)
        loss = F.mse_loss(net(x[rows], task_t[rows]), y_t[rows])
        opt.zero_grad()
        loss.backward()
        opt.step()
        window.append(loss.item())
        if step % args.eval_every == 0 or step == args.steps:
            rmse, follows = score()
            curve.append({"step": step, "train_rmse_cm": float(np.sqrt(np.mean(window))), "test_rmse_cm": rmse,
                          "slope": follows, "cpu_s": time.process_time() - start})
            window = []
            print(json.dumps(curve[-1]), flush=True)
    if getattr(args, "save_tower", None) and args.encoder == "vit":
        save_tower(net.enc, args.size, args.patch, Path(args.save_tower))
    return {"args": vars(args), "frames": len(x), "train_frames": len(train_rows), "test_frames": len(test_rows),
            "blind_rmse_cm": blind, "curve": curve}


def tower_weights(path: str) -> dict:
    """The vision tower's tensors of a policy run (its final weights, or RUN/checkpoints/step_N), or the
    visual stream of a forecasting run or of a tower this benchmark saved (`--save-tower`)."""
    from predroute.models.config import load_visual_stream
    from predroute.policies.runner import load_model, run_and_weights

    run, _ = run_and_weights(path)
    if (run / "norm_stats.json").is_file():  # a policy run: every one writes its normalization statistics
        return load_model(path)[0].vision.state_dict()
    return load_visual_stream(path).state_dict()


def tower_config(size: int, patch: int):
    """The forecasting-model config whose visual stream is this benchmark's ViT (and the `cpu` policy's
    vision tower): 4 x 96, 2 heads, learned positions."""
    from predroute.models.config import ForecastModelConfig

    return ForecastModelConfig(image_size=size, patch_size=patch, depth=4, width=96, heads=2)


def save_tower(encoder, size: int, patch: int, out: Path) -> None:
    """Write the trained ViT as a run directory that `predroute train policy --init-vision OUT` reads
    (`models.config.load_visual_stream`): `config.json` (a bare model config) and
    `final/model.safetensors` with the visual stream's tensors under `encoder.visual.`."""
    import dataclasses

    from safetensors.torch import save_file

    from predroute.io import atomic_json, atomic_path

    (out / "final").mkdir(parents=True, exist_ok=True)
    state = {f"encoder.visual.{k}": v.detach().contiguous() for k, v in encoder.state_dict().items()}
    with atomic_path(out / "final" / "model.safetensors") as tmp:
        save_file(state, str(tmp))
    atomic_json(out / "config.json", dataclasses.asdict(tower_config(size, patch)), indent=1)


def summarize(files: list[str]) -> str:
    rows = ["| run | encoder | camera, side / patch | target | demos (or scenes) per task | steps "
            "| train RMSE (last window) | held-out RMSE | blind | slope |", "|---|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for f in files:
        r = json.loads(Path(f).read_text())
        a, last = r["args"], r["curve"][-1]
        grid = f"{a['size']} / {a['patch']}" if a["encoder"] == "vit" else str(a["size"])
        window = a.get("window", list(PHASE))
        frames = "" if list(window) == list(PHASE) else f", frames {window[0]:.0%}-{window[1]:.0%}"
        frames += "" if a["suites"] == ["object"] else f", {'+'.join(a['suites'])}"
        demos = f"{a['scenes']} scenes" if a.get("scenes") else str(a["demos_per_task"])
        encoder = a["encoder"] + (f" from {tower_name(a['init_tower'])}" if a.get("init_tower") else "")
        encoder += ", frozen" if a.get("freeze_tower") else ""
        rows.append(f"| {Path(f).parent.name} | {encoder} | {a['camera']}, {grid}{frames} | "
                    f"{a['target']} | {demos} | {last['step']} | {last['train_rmse_cm']:.2f} | "
                    f"{last['test_rmse_cm']:.2f} | {r['blind_rmse_cm']:.2f} | {last['slope']:.2f} |")
    return "\n".join(rows)


def tower_name(path: str) -> str:
    """RUN, or RUN@step_N for one of its checkpoints."""
    path = Path(path)
    return f"{path.parent.parent.name}@{path.name}" if is_checkpoint(path) else path.name


def is_checkpoint(path: Path) -> bool:
    """Whether `path` is one of a run's checkpoints, RUN/checkpoints/step_N."""
    from predroute.train.checkpoint import CHECKPOINTS

    return path.parent.name == CHECKPOINTS and path.name.startswith("step_")


def tower_step(path: str) -> int | None:
    """The training step of the policy tower at `path`: a checkpoint's, or the last step of a finished
    policy run (its final weights); None for any other tower (a saved or a forecasting run's)."""
    from predroute.train.checkpoint import FINAL, WEIGHTS, checkpoint_step
    from predroute.train.presets import load_config

    path = Path(path)
    if is_checkpoint(path):
        return checkpoint_step(path)
    if (path / "norm_stats.json").is_file() and (path / FINAL / WEIGHTS).is_file():  # a finished policy run
        return load_config(path / "config.json").steps  # as `eval curve` places a run's final weights
    return None


def tower_curves(files: list[str]) -> tuple[dict[str, list[tuple[int, float]]], list[tuple[str, float]]]:
    """Frozen probes grouped by the policy run whose checkpoint they read: {RUN: [(step, held-out RMSE /
    blind), ...] by step; a run's final weights at its last step}, and the other frozen probes (a saved
    tower, a random tower) as [(name, RMSE / blind)], the references the curves start from or fall toward."""
    from predroute.train.checkpoint import checkpoint_step

    runs: dict[str, list[tuple[int, float]]] = {}
    refs = []
    for f in files:
        r = json.loads(Path(f).read_text())
        a = r["args"]
        if not a.get("freeze_tower"):
            continue
        value = r["curve"][-1]["test_rmse_cm"] / r["blind_rmse_cm"]
        tower = Path(a["init_tower"]) if a.get("init_tower") else None
        checkpoint = tower is not None and is_checkpoint(tower)
        step = r.get("tower_step", checkpoint_step(tower) if checkpoint else None)  # recorded by the probe
        if step is not None:
            runs.setdefault(tower.parent.parent.name if checkpoint else tower.name, []).append((step, value))
        else:
            refs.append((tower.name if tower is not None else "random tower", value))
    return {run: sorted(points) for run, points in sorted(runs.items())}, refs


def plot_by_step(files: list[str], path: str) -> None:
    """Held-out RMSE of a frozen probe over the blind one against the training step of the policy whose
    tower it reads: how much of the placement its tower keeps as the policy trains."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from predroute.io import save_figure

    runs, refs = tower_curves(files)
    if not runs:
        raise SystemExit("--by-step: none of the files is a frozen probe of a policy checkpoint "
                         "(--init-tower RUN/checkpoints/step_N --freeze-tower)")
    fig, ax = plt.subplots(figsize=(7.2, 3.6))
    for i, (run, points) in enumerate(runs.items()):
        ax.plot([s for s, _ in points], [v for _, v in points], color=f"C{i % 10}", marker="o", ms=4, label=run)
    for j, (name, value) in enumerate(refs):
        ax.axhline(value, color="0.4", lw=0.9, ls=("--", "-.", (0, (1, 1)))[j % 3], label=name)
    ax.axhline(1.0, color="k", lw=0.8, ls=":", label="blind")
    ax.set_xlabel("policy training step (batch 32)")
    ax.set_ylabel("frozen probe: held-out RMSE / blind")
    ax.set_title("the placement in the policy's vision tower", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside the curves, not over them
    fig.tight_layout()
    save_figure(fig, Path(path))


def plot(files: list[str], path: str) -> None:
    """Held-out (solid) and training (dashed) RMSE over the blind one, against step: 1 is an encoder that
    ignores the image; a training curve falling while the held-out one stays at or above 1 is memorization."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from predroute.io import save_figure

    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for i, f in enumerate(files):
        r = json.loads(Path(f).read_text())
        steps = [p["step"] for p in r["curve"]]
        colour = f"C{i % 10}"
        ax.plot(steps, [p["test_rmse_cm"] / r["blind_rmse_cm"] for p in r["curve"]], color=colour, marker="o",
                ms=3, label=f"{Path(f).parent.name}, held out")
        ax.plot(steps, [p["train_rmse_cm"] / r["blind_rmse_cm"] for p in r["curve"]], color=colour, ls="--",
                label=f"{Path(f).parent.name}, train")
    ax.axhline(1.0, color="k", lw=0.8, ls=":")
    ax.set_xlabel("step (batch 64)")
    ax.set_ylabel("RMSE / blind RMSE")
    ax.set_title("localizing the target from one frame, directly supervised")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    save_figure(fig, Path(path))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suites", nargs="+", default=["object"])
    ap.add_argument("--demos-per-task", type=int, default=25)
    ap.add_argument("--scenes", type=int, default=0,
                    help="instead of the demonstrations' frames: this many independent placements per task, one "
                         "reset frame each (every fifth held out)")
    ap.add_argument("--encoder", choices=["vit", "cnn"], default="vit")
    ap.add_argument("--camera", choices=["main", "wrist"], default="main")
    ap.add_argument("--target", choices=["offset", "relative"], default="offset")
    ap.add_argument("--window", type=float, nargs=2, default=list(PHASE), metavar=("FROM", "TO"),
                    help="the share of each episode the frames come from (default: the first 40%%)")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--patch", type=int, default=8)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--eval-every", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="folder for localization.json")
    ap.add_argument("--save-tower", default=None, metavar="DIR",
                    help="vit only: write the trained ViT where `predroute train policy --init-vision DIR` reads it")
    ap.add_argument("--init-tower", default=None, metavar="DIR",
                    help="start the vit from a policy run's vision tower (RUN or RUN/checkpoints/step_N), a "
                         "forecasting run's visual stream or a --save-tower folder")
    ap.add_argument("--freeze-tower", action="store_true",
                    help="probe the tower as it is: its tokens are computed once and only the task-conditioned "
                         "readout trains (with --init-tower: what that tower's features hold)")
    ap.add_argument("--summarize", nargs="+", default=None, metavar="JSON", help="print a table of finished runs")
    ap.add_argument("--plot", default=None, metavar="PNG", help="with --summarize: also draw their curves")
    ap.add_argument("--by-step", default=None, metavar="PNG",
                    help="with --summarize: draw the frozen probes of policy checkpoints against the policy's step")
    ap.add_argument("--pixel-scale", action="store_true",
                    help="print the main camera's pixels per metre at --size (no training) and the spread in pixels")
    args = ap.parse_args()
    if args.pixel_scale:
        from predroute.data.hdf5 import read_episodes
        from predroute.data.tabletop import SUITES
        from predroute.data.tabletop.tasks import SPREAD
        from predroute.train.data import cached_tabletop

        suite = args.suites[0]
        path = cached_tabletop(suite, args.demos_per_task * len(SUITES[suite]), args.size, 0, wrist=True)
        scale = np.abs(pixel_scale([(suite, i, ep) for i, ep in enumerate(read_episodes(path, image_size=args.size))]))
        along, across = scale.max(1)
        print(f"{suite}, {args.size}x{args.size}: {along:.1f} px/m along world x, {across:.1f} px/m along world y; "
              f"the placement spread ({SPREAD * 100:.0f} cm per axis) is {SPREAD * along:.2f} and {SPREAD * across:.2f} px")
        return
    if args.summarize:
        print(summarize(args.summarize))
        if args.plot:
            plot(args.summarize, args.plot)
        if args.by_step:
            plot_by_step(args.summarize, args.by_step)
        return
    for flag, given in (("--save-tower", args.save_tower), ("--init-tower", args.init_tower),
                        ("--freeze-tower", args.freeze_tower)):
        if given and args.encoder != "vit":
            ap.error(f"{flag}: only a vit encoder is a policy tower (got --encoder {args.encoder})")
    if args.save_tower and args.freeze_tower:
        ap.error("--save-tower with --freeze-tower: a frozen tower is saved already (it is --init-tower's)")
    from predroute.provenance import provenance

    started = provenance()  # the code that runs: read before training, not when the file is written
    result = run(args)
    step = tower_step(args.init_tower) if args.init_tower else None
    if step is not None:
        result["tower_step"] = step  # where --by-step places it, read while the run is here
    if args.out:
        from predroute.io import atomic_json

        result["provenance"] = started
        Path(args.out).mkdir(parents=True, exist_ok=True)
        atomic_json(Path(args.out) / "localization.json", result, indent=1)


if __name__ == "__main__":
    main()
