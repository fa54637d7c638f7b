"""`predroute train forecast`: train the controlled forecasting model (Appendix B.1)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Literal, TypeVar

import tyro

from predroute.errors import UserError

T = TypeVar("T")


def Preset(kind: type[T], choices: str | None = None) -> type[T | None]:  # noqa: N802 - a type alias
    """An optional flag whose unset value means "the preset's": help shows the choices and that default,
    not a None choice (issue 18)."""
    return Annotated[kind | None, tyro.conf.arg(metavar=choices, help_behavior_hint="(default: the preset's)")]


Seeds = Annotated[tuple[int, ...] | None, tyro.conf.arg(metavar="INT [INT ...]",
                                                       help_behavior_hint="(default: one run, --seed)")]
DataPath = Annotated[Path | None, tyro.conf.arg(metavar="PATH", help_behavior_hint="(default: generated)")]
RunPath = Annotated[Path | None, tyro.conf.arg(metavar="RUN", help_behavior_hint="(default: random init)")]
OutPath = Annotated[Path | None, tyro.conf.arg(metavar="PATH", help_behavior_hint="(default: runs/...)")]
SlurmPartition = Annotated[str | None, tyro.conf.arg(metavar="STR", help_behavior_hint="(default: the cluster's)")]


def forecast(
    preset: str = "cpu",
    interface: Preset(Literal["vision", "special", "aligned"], "{vision,special,aligned}") = None,
    gamma: Preset(float, "FLOAT") = None,
    positions: Preset(Literal["learned", "rope"], "{learned,rope}") = None,
    special_index: Preset(Literal["learned", "native", "anchored"], "{learned,native,anchored}") = None,
    untied: Preset(bool, "{True,False}") = None,
    target: Preset(str, "STR") = None,
    seed: int = 0,
    seeds: Seeds = None,
    horizon: Preset(int, "INT") = None,
    data: DataPath = None,
    out: OutPath = None,
    steps: Preset(int, "INT") = None,
    batch_size: Preset(int, "INT") = None,
    lr: Preset(float, "FLOAT") = None,
    warmup: Preset(int, "INT") = None,
    checkpoint_every: Preset(int, "INT") = None,
    device: Preset(Literal["auto", "cpu", "cuda"], "{auto,cpu,cuda}") = None,
    num_threads: Preset(int, "INT") = None,
    launcher: Literal["local", "slurm"] = "local",
    nproc: int = 1,
    jobs: int = 1,
    slurm_partition: SlurmPartition = None,
    slurm_timeout_min: int = 240,
    slurm_gpus: int = 1,
) -> int:
    """Train the forecasting model: one run, or one per seed (local processes or Slurm).

    Args:
        preset: named preset: paper (GPU), cpu (minutes), smoke (seconds); the flags below override it.
        interface: prediction interface: vision | special | aligned.
        gamma: aligned-path strength (interface aligned).
        positions: learned absolute positions or 1-D RoPE.
        special_index: RoPE index of special token i: learned (shared), native (cumulative) or anchored (N + i).
        untied: separate weights for the special-token stream.
        target: ema | frozen-run:DIR | frozen-encoder:PATH.
        seed: training seed of a single run (written to --out itself).
        seeds: several training seeds; each trains into OUT/seed_<s>.
        horizon: h, frames between the current and the future observation (clips and targets).
        data: LIBERO-layout HDF5 file or folder; default: generate (and cache) the tabletop object suite.
        out: run directory (default runs/forecast-<preset>-<interface>-<positions>).
        steps: optimizer steps.
        batch_size: global batch (split over --nproc ranks).
        lr: peak learning rate.
        warmup: warm-up steps.
        checkpoint_every: steps between checkpoints.
        device: auto | cpu | cuda.
        num_threads: torch threads per process (0 = torch's default).
        launcher: where several seeds (or --nproc > 1) run: local processes or Slurm (submitit).
        nproc: DDP processes per run (torchrun locally, tasks per job on Slurm).
        jobs: local runs at the same time.
        slurm_partition: Slurm partition.
        slurm_timeout_min: Slurm wall-clock limit per job, minutes.
        slurm_gpus: GPUs per Slurm job.
    """
    from predroute.train.data import user_data_path

    check_paths_and_seeds(out, seeds)  # before the presets (and torch) are imported
    data = None if data is None else user_data_path(data)
    from predroute.train.presets import get_preset

    cfg = get_preset(preset)
    model_over = dict(interface=interface, gamma=gamma, positions=positions, special_index=special_index,
                      untied=untied, target=None if target is None else resolved_target(target), horizon=horizon)
    train_over = dict(horizon=horizon, steps=steps, batch_size=batch_size, lr=lr, warmup=warmup, device=device,
                      checkpoint_every=checkpoint_every, num_threads=num_threads,
                      data=None if data is None else str(data))
    cfg = override(cfg, model_over, train_over)
    runs = seed_runs(cfg, seed, seeds, Path(out) if out is not None else default_out(preset, cfg))
    for run in launch_runs(runs, launcher, nproc, jobs, slurm_partition, slurm_timeout_min, slurm_gpus):
        print(run)
    return 0


def policy(
    interface: Literal["none", "special16", "special_full", "anchored_full", "vision", "vision_shuffled"] = "none",
    preset: Literal["paper", "cpu", "smoke"] = "cpu",
    seed: int = 0,
    seeds: Seeds = None,
    data: DataPath = None,
    out: OutPath = None,
    demos_per_task: Preset(int, "INT") = None,
    augment_shift: Preset(int, "INT") = None,
    demo_noise: Preset(float, "FLOAT") = None,
    grasp: Preset(Literal["strict", "centring"], "{strict,centring}") = None,
    init_vision: RunPath = None,
    freeze_vision: Preset(bool, "{True,False}") = None,
    wrist: Preset(bool, "{True,False}") = None,
    state_history: Preset(int, "INT") = None,
    vision_positions: Preset(Literal["learned", "sincos"], "{learned,sincos}") = None,
    image_size: Preset(int, "INT") = None,
    patch_size: Preset(int, "INT") = None,
    forecast_weight: Preset(float, "FLOAT") = None,
    time_conditioning: Preset(Literal["adanorm", "concat"], "{adanorm,concat}") = None,
    action_loss: Preset(Literal["flow", "regression"], "{flow,regression}") = None,
    state_site: Preset(Literal["prefix", "expert"], "{prefix,expert}") = None,
    blind: Preset(bool, "{True,False}") = None,
    blank_cameras: Preset(bool, "{True,False}") = None,
    camera_dropout: Preset(float, "FLOAT") = None,
    privileged: Preset(bool, "{True,False}") = None,
    steps: Preset(int, "INT") = None,
    batch_size: Preset(int, "INT") = None,
    lr: Preset(float, "FLOAT") = None,
    warmup: Preset(int, "INT") = None,
    checkpoint_every: Preset(int, "INT") = None,
    keep_checkpoints: Preset(int, "INT") = None,
    device: Preset(Literal["auto", "cpu", "cuda"], "{auto,cpu,cuda}") = None,
    num_threads: Preset(int, "INT") = None,
    launcher: Literal["local", "slurm"] = "local",
    nproc: int = 1,
    jobs: int = 1,
    slurm_partition: SlurmPartition = None,
    slurm_timeout_min: int = 240,
    slurm_gpus: int = 1,
) -> int:
    """Train the compact pi0.5-style VLA policy with a prediction interface (Section 6, Appendix D.1).

    Args:
        interface: none (action only) | special16 | special_full | anchored_full | vision | vision_shuffled.
        preset: paper (GPU: the paper's 10,000 x 32 schedule) | cpu (one core, under an hour) | smoke (seconds).
        seed: training seed of a single run (written to --out itself).
        seeds: several training seeds; each trains into OUT/seed_<s>.
        data: LIBERO-layout HDF5 file or folder; default: generate (and cache) demonstrations of the four
            tabletop suites with main and wrist cameras.
        out: run directory (default runs/policy-<preset>-<interface>).
        demos_per_task: generated demonstrations per tabletop task.
        augment_shift: random-shift augmentation of the camera frames, in pixels (0: off; DrQ's pad and crop).
        init_vision: a forecasting run directory (`predroute train forecast`, a `study rq1` run) whose
            trained visual stream initializes the vision tower and its EMA target (default: random), or a
            tower saved by `benchmarks/policy_localization.py --save-tower`.
        freeze_vision: keep the vision tower as it starts (with --init-vision: the pretrained tower as it
            is); the projections, prefix and action expert train. A forecast loss at the vision tokens then
            shapes the prefix alone, and the EMA target stays the frozen tower (to fp32 rounding).
        demo_noise: DART demonstrations: std of the noise on the expert's executed translation, in action
            units (0: clean demonstrations; the labels are always the expert's own actions).
        grasp: the tabletop world's grasp rule of the generated demonstrations: strict (the default) or
            centring (the closing fingers push the body to their centre line, as LIBERO's do; evaluate
            such a policy with `predroute eval policy --backend tabletop-centring`).
        wrist: whether the wrist camera enters the prefix (--no-wrist: main camera only).
        state_history: k > 0: the state token also reads the state's change over the last k steps (a
            memory of the motion; the policy then replans every k steps). 0: off, as in pi0.5.
        vision_positions: the vision tower's patch positions: learned (absolute, as in SigLIP) | sincos
            (fixed 2-D sine-cosine, MAE's: each patch's row and column from the first step).
        image_size: camera side S of both cameras, in the demonstrations and at the vision tower (the
            `paper` preset's 128 with --patch-size 16 keeps the cpu preset's 8 x 8 token grid).
        patch_size: vision-tower patch side p; N = (S / p)^2 tokens per camera.
        forecast_weight: lambda, the weight of the forecast loss added to flow matching.
        time_conditioning: adanorm (pi0.5) | concat (pi0).
        action_loss: flow (pi0's flow matching, the default) | regression (the action expert regresses the
            chunk with MSE in one pass, no noise: an ablation of the objective, not pi0's).
        state_site: where the state token enters: prefix (pi0.5's place, the default) | expert (pi0's: the
            action expert's first token, read directly by the action tokens).
        blind: no camera enters the policy (instruction and state only; no vision tower): an ablation
            beside the blind MLP of benchmarks/policy_privileged.py, interface none only.
        blank_cameras: feed mid-grey frames to the vision tower at training and inference (the camera tokens
            stay, with no content): an ablation, the counterpart of --blind with the tokens kept.
        camera_dropout: share of the training samples whose camera tokens are masked out, so the policy also
            learns to act without them (interface none; evaluation always shows the cameras).
        privileged: oracle perception, an instrument rather than a policy: the state token also reads every
            body's centre relative to the gripper (from the demonstrations' ground truth; at evaluation from
            the simulator, through `benchmarks/policy_privileged.py --vla RUN`), so it measures what this VLA
            reaches once perception is solved.
        steps: optimizer steps.
        batch_size: global batch (split over --nproc ranks).
        lr: peak learning rate.
        warmup: warm-up steps.
        checkpoint_every: steps between checkpoints.
        keep_checkpoints: most recent checkpoints kept (more: a learning curve over them, see README).
        device: auto | cpu | cuda.
        num_threads: torch threads per process (0 = torch's default).
        launcher: where several seeds (or --nproc > 1) run: local processes or Slurm (submitit).
        nproc: DDP processes per run (torchrun locally, tasks per job on Slurm).
        jobs: local runs at the same time.
        slurm_partition: Slurm partition.
        slurm_timeout_min: Slurm wall-clock limit per job, minutes.
        slurm_gpus: GPUs per Slurm job.
    """
    from predroute.train.data import user_data_path

    check_paths_and_seeds(out, seeds)
    data = None if data is None else user_data_path(data)
    from predroute.train.presets import get_policy_preset

    cfg = get_policy_preset(preset)
    model_over = dict(interface=interface, wrist=wrist, state_history=state_history,
                      vision_positions=vision_positions, forecast_weight=forecast_weight,
                      time_conditioning=time_conditioning, action_loss=action_loss, image_size=image_size,
                      patch_size=patch_size, state_site=state_site, blind=blind,
                      blank_cameras=blank_cameras, camera_dropout=camera_dropout, privileged=privileged)
    train_over = dict(steps=steps, batch_size=batch_size, lr=lr, warmup=warmup, device=device,
                      checkpoint_every=checkpoint_every, keep_checkpoints=keep_checkpoints, num_threads=num_threads,
                      demos_per_task=demos_per_task, augment_shift=augment_shift, demo_noise=demo_noise, grasp=grasp,
                      init_vision=None if init_vision is None else str(Path(init_vision).expanduser().resolve()),
                      freeze_vision=freeze_vision,
                      data=None if data is None else str(data), data_size=image_size)
    cfg = override(cfg, model_over, train_over)
    runs = seed_runs(cfg, seed, seeds, Path(out) if out is not None else Path("runs") / f"policy-{preset}-{interface}")
    for run in launch_runs(runs, launcher, nproc, jobs, slurm_partition, slurm_timeout_min, slurm_gpus):
        print(run)
    return 0


def override(cfg, model_over: dict, train_over: dict):
    """`cfg` with the given (non-None) model and training fields replaced."""
    model_over = {k: v for k, v in model_over.items() if v is not None}
    train_over = {k: v for k, v in train_over.items() if v is not None}
    try:
        model = dataclasses.replace(cfg.model, **model_over)
        return dataclasses.replace(cfg, model=model, **train_over)
    except (TypeError, ValueError) as err:  # an unknown field or a value the config rejects
        raise UserError(f"train: {err}") from None
    except UserError as err:  # name the flag the user typed, not only the config field it sets
        given = {**model_over, **train_over}
        field = str(err).split(":", 1)[0].rsplit(".", 1)[-1]
        if field in given:
            raise UserError(f"--{field.replace('_', '-')} {given[field]}: {str(err).split(': ', 1)[-1]}") from None
        raise


def check_paths_and_seeds(out: Path | None, seeds: tuple[int, ...] | None) -> None:
    """Refuse, before anything starts, an --out that is a file (or lies under one) and a repeated seed
    (two processes would train one folder)."""
    if out is not None:
        check_out(Path(out))
    if seeds is not None and len(set(seeds)) != len(seeds):
        twice = sorted({s for s in seeds if seeds.count(s) > 1})
        raise UserError(f"--seeds {' '.join(map(str, seeds))}: seed(s) {', '.join(map(str, twice))} given "
                        "more than once; each seed trains one run folder")


def seed_runs(cfg, seed: int, seeds: tuple[int, ...] | None, root: Path) -> list:
    """[(cfg, run folder)]: one run in `root`, or one per seed in root/seed_<s>."""
    check_paths_and_seeds(root, seeds)
    if seeds:
        return [(dataclasses.replace(cfg, seed=s), root / f"seed_{s}") for s in seeds]
    return [(dataclasses.replace(cfg, seed=seed), root)]


def resolved_target(spec: str) -> str:
    """frozen-run:DIR / frozen-encoder:PATH with the path made absolute, so that the same teacher
    named from two folders is the same config (issue 18); "ema" as it is."""
    kind, sep, where = spec.partition(":")
    if sep and where and kind in ("frozen-run", "frozen-encoder"):
        return f"{kind}:{Path(where).expanduser().resolve()}"
    return spec


def check_out(root: Path) -> None:
    """--out must be a folder (or not exist yet): refuse a file before anything is computed."""
    for path in (root, *root.parents):
        if path.exists():
            if not path.is_dir():
                raise UserError(f"--out {root}: {path} is a file; expected a run folder (or a path that does not exist)")
            return


def default_out(preset: str, cfg) -> Path:
    name = f"forecast-{preset}-{cfg.model.interface}-{cfg.model.positions}"
    if cfg.model.interface == "aligned":
        name += f"-g{cfg.model.gamma:g}"
    return Path("runs") / name


def launch_runs(runs, launcher: str, nproc: int, jobs: int, partition, timeout_min: int, gpus: int) -> list:
    """Train `runs` [(cfg, run_dir)]: in this process when it is one local single-process run."""
    from predroute.train import launch

    if nproc < 1 or jobs < 1:
        raise UserError(f"--nproc {nproc} / --jobs {jobs}: expected positive integers")
    if runs[0][0].batch_size % nproc:
        raise UserError(f"--batch-size {runs[0][0].batch_size}: expected a multiple of --nproc {nproc}")
    if launcher == "local" and nproc == 1 and len(runs) == 1:
        from predroute.train.loop import train

        return [train(*runs[0])]
    dirs = launch.prepare_runs([c for c, _ in runs], [d for _, d in runs])
    if launcher == "local":
        return launch.launch_local(dirs, nproc=nproc, jobs=jobs)
    options = launch.SlurmOptions(partition=partition, timeout_min=timeout_min, gpus_per_node=gpus)
    jobs_ = launch.launch_slurm(dirs, nproc=nproc, options=options)
    return [f"{d}  (slurm job {j.job_id})" for d, j in zip(dirs, jobs_, strict=True)]
