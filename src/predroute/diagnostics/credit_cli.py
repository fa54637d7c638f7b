"""`predroute audit credit`: where forecast credit lands, for a trained run or untrained initializations.

    predroute audit credit RUN_DIR [--out DIR]
    predroute audit credit --init --preset paper --interface vision|special|shuffled --seeds 0 1 2 --json
    predroute audit credit POLICY_RUN [--layers 0 2 3] [--clips 60] [--out DIR]   (Table D.3)

Implements the measurement of Appendix C.1 (Table C.1, controlled model at initialization): the
same-region gradient share and the centered gradient rank at the input of the first block, on a few
clips of the embedded tabletop suite at the model's own image size. "shuffled" is the vision-token
model with `readout_route="shuffle"` (the shuffled-route reference). Means and standard deviations
(ddof = 1, as "mean +- std over initializations"; std null for a single seed, as in the study
tables: `stats.aggregate.seed_cell`) are over seeds; every seed sees the same clips.
The shuffled route's permutations come from the model's fixed diagnostic generator (route_seed, set
to the seed here), so within one seed every batch of `--batch` clips reuses the same permutations.
Clips whose forecast loss has no gradient (static clips: all motion weights zero) are left out of the
means and counted in `undefined_clips`.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Annotated, Literal

import tyro

from predroute.errors import UserError, check_number
from predroute.io import atomic_json, check_writable, strict_json
from predroute.stats.aggregate import format_cell, seed_cell

INTERFACES = ("vision", "special", "shuffled")


def clip_batch(suite: str, size: int, horizon: int, clips: int, episodes: int, seed: int):
    """`clips` (frame t, frame t + h) pairs uint8 (n, H, W, 3) from `episodes` fresh tabletop episodes."""
    from predroute.data.clips import ClipSampler
    from predroute.data.tabletop import SUITES, generate_episode

    if suite not in SUITES:
        raise UserError(f"--suite {suite!r}: expected one of {', '.join(sorted(SUITES))}")
    n_tasks = len(SUITES[suite])
    eps = [generate_episode(suite, i % n_tasks, seed * 1_000_003 + 7919 + i, size=size) for i in range(episodes)]
    return ClipSampler(eps, horizon, seed=seed).sample(clips)


def init_config(preset: str, interface: str):
    """Model config of `preset` for one Table C.1 interface ("shuffled": vision tokens, shuffled route)."""
    from predroute.train.presets import get_preset

    if interface not in INTERFACES:
        raise UserError(f"--interface {interface!r}: expected one of {', '.join(INTERFACES)}")
    cfg = get_preset(preset)
    model = cfg.model
    if interface == "shuffled":
        model = dataclasses.replace(model, interface="vision", readout_route="shuffle")
    else:
        model = dataclasses.replace(model, interface=interface)
    return dataclasses.replace(cfg, model=model)


def audit_model(model, frames_t, frames_th, grid: int, batch: int, seed: int) -> dict:
    """Per-sample credit diagnostics of `model` (its `credit_terms`) over all clips, `batch` at a time."""
    n = len(frames_t)
    pairs = [(frames_t[s:s + batch], frames_th[s:s + batch]) for s in range(0, n, batch)]
    return audit_terms(model.credit_terms, pairs, grid, seed)


def audit_terms(terms, batches, grid: int, seed: int) -> dict:
    """Per-sample credit diagnostics of a `credit.Terms` over batches [(obs_t, obs_th), ...]:
    {"share", "shuffled", "rank": (n,), "routing": (R, N), "regions": (R, R)} (routing and regions
    averaged over the n samples, a sample's NaN rows counted as zero)."""
    import torch
    from tqdm.auto import tqdm

    from predroute.diagnostics import credit

    gen = torch.Generator().manual_seed(seed)
    audits = [credit.audit_batch(terms, obs_t, obs_th, grid=grid, generator=gen)
              for obs_t, obs_th in tqdm(batches, desc="credit", disable=None, leave=False)]
    sizes = [len(a.same_region_share) for a in audits]
    n = sum(sizes)
    return {"share": torch.cat([a.same_region_share for a in audits]),
            "shuffled": torch.cat([a.shuffled_share for a in audits]),
            "rank": torch.cat([a.centered_grad_rank for a in audits]),
            "routing": sum(a.routing.nan_to_num() * k / n for a, k in zip(audits, sizes, strict=True)),
            "regions": sum(a.regions.nan_to_num() * k / n for a, k in zip(audits, sizes, strict=True))}


def _summary(values: list[float]) -> dict:
    """`stats.aggregate.seed_cell` over the seeds' values, as the tables have it: std (ddof=1) null
    for one seed, and a NaN seed (a blocked route has no share) null and left out of the mean."""
    cell = seed_cell(values)
    return {"mean": cell["mean"], "std": cell["std"], "per_seed": cell["seeds"]}


def _write_outputs(out: Path, result: dict, routing, regions, grid: int, source: int, name: str) -> None:
    from predroute.diagnostics import credit

    out.mkdir(parents=True, exist_ok=True)
    share = {name: result["same_region_share"]["mean"]}
    credit.plot_credit_maps({name: credit.credit_map(routing, source)}, source, grid,
                            out / "credit_map.png", share)
    credit.plot_region_matrices({name: regions}, out / "region_routing.png", share)
    atomic_json(out / "credit.json", result)


def audit_credit(
    run: Annotated[Path | None, tyro.conf.Positional] = None,
    init: bool = False,
    preset: str = "paper",
    interface: Literal["vision", "special", "shuffled"] = "vision",
    seeds: tuple[int, ...] = (0,),
    clips: int = 16,
    episodes: int = 4,
    suite: str = "object",
    data_seed: int = 12345,
    batch: int = 8,
    grid: int = 4,
    source: int = 5,
    out: Path | None = None,
    json: bool = False,
    layers: tuple[int, ...] | None = None,
) -> dict:
    """Same-region gradient share and centered gradient rank of a run or of initializations (App. C.1).

    Args:
        run: a training run directory (loaded with predroute.train.load_run); omit with --init.
        init: audit untrained initializations of --preset/--interface, one per --seeds.
        preset: model-shape preset for --init (smoke, cpu, paper). paper by default, unlike `train`'s cpu:
            an audit at initialization trains nothing, so Table C.1's own architecture is affordable on a CPU.
        interface: vision, special (unindexed special tokens) or shuffled (vision, shuffled route).
        seeds: initialization seeds for --init.
        clips: number of (t, t + h) clips audited.
        episodes: fresh tabletop episodes the clips are drawn from.
        suite: tabletop suite of those episodes.
        data_seed: seed of the episodes and of the clip draw (kept apart from training data seeds).
        batch: clips per batched backward (memory: grid^2 x batch backward passes at once).
        grid: region grid side (4: the paper's 4x4 grid, chance = 1/16).
        source: forecast region drawn in the credit-map figure (5: a central 2x2-patch region).
        out: folder for credit.json, credit_map.png and region_routing.png (a policy run: credit.json
            and credit.md).
        json: print the result as one JSON object.
        layers: a policy run only: prefix layers to measure at (0 = the prefix input; default the prefix
            input, every other layer and the last one the special tokens read). A policy run reads
            --clips frames from --episodes demonstrations of each of its data files (Table D.3).
    """
    for flag, value in (("--clips", clips), ("--batch", batch), ("--episodes", episodes), ("--grid", grid)):
        check_number(flag, value, low=1, integer=True)
    if not 0 <= source < grid * grid:
        raise UserError(f"--source {source}: expected a region index in 0..{grid * grid - 1}")
    if init == (run is not None):
        raise UserError("audit credit: give either a RUN directory or --init (not both)")
    if run is not None and _is_policy_run(Path(run)):
        from predroute.diagnostics.policy_audit import audit_policy_run

        return audit_policy_run(Path(run), layers, clips, episodes, batch, data_seed, grid, out, json)
    if layers is not None:
        raise UserError("--layers: only for a policy run (the controlled model is audited at its first block)")
    import torch  # here, after the flags are checked: a wrong flag answers without loading torch

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")) or 1)
    models, name, cfg = (_init_models(preset, interface, seeds) if init else _run_model(run))
    if out is not None:
        check_writable(Path(out) / "credit.json")  # before the audit, which may take minutes
    frames_t, frames_th = clip_batch(suite, cfg.model.image_size, cfg.horizon, clips, episodes, data_seed)
    per_seed, routing, regions = [], 0.0, 0.0
    for seed, model in models:
        a = audit_model(model, frames_t, frames_th, grid, batch, seed)
        per_seed.append(a)
        routing, regions = routing + a["routing"], regions + a["regions"]
    routing, regions = routing / len(per_seed), regions / len(per_seed)  # averaged over initializations
    result = {
        "source": "init" if init else str(run), "preset": preset if init else None, "interface": name,
        "seeds": list(seeds) if init else None, "clips": clips, "grid": grid, "chance": 1 / grid**2,
        "same_region_share": _summary([a["share"].nanmean().item() for a in per_seed]),
        "centered_grad_rank": _summary([a["rank"].nanmean().item() for a in per_seed]),
        "shuffled_reference_share": _summary([a["shuffled"].nanmean().item() for a in per_seed]),
        # clips without forecast credit (static: all motion weights zero) are left out of the means
        "undefined_clips": [int(a["share"].isnan().sum()) for a in per_seed],
    }
    if out is not None:
        _write_outputs(Path(out), result, routing, regions, grid, source, name)
    if json:
        print(strict_json(result))
    else:
        s, r = result["same_region_share"], result["centered_grad_rank"]
        fmt = lambda c, d: format_cell(c, digits=d, missing="n/a")
        print(f"{name}: same-region share {fmt(s, 3)} (chance {1 / grid**2:.4f}), "
              f"centered gradient rank {fmt(r, 2)}")
    return result


def _is_policy_run(run: Path) -> bool:
    """True when RUN (or RUN/checkpoints/step_N) has a policy config.json (kind "policy")."""
    from predroute.policies.runner import run_and_weights
    from predroute.train.presets import PolicyTrainConfig, load_config

    config = run_and_weights(run)[0] / "config.json"
    return config.is_file() and isinstance(load_config(config), PolicyTrainConfig)


def _init_models(preset: str, interface: str, seeds: tuple[int, ...]):
    from predroute.models.forecast import build_model

    cfg = init_config(preset, interface)
    if not seeds:
        raise UserError("--seeds: expected at least one seed")

    def gen():
        for seed in seeds:
            # the initialization and the shuffled route's permutations both come from the seed
            yield seed, build_model(dataclasses.replace(cfg.model, route_seed=seed), seed=seed).eval()

    return gen(), interface, cfg


def _run_model(run: Path):
    from predroute.train import load_run
    from predroute.train.presets import load_config

    run = Path(run)
    if not run.is_dir():
        raise UserError(f"{run}: no such run directory")
    cfg = load_config(run / "config.json")
    model = load_run(run)
    name = cfg.model.interface if cfg.model.readout_route == "native" else f"{cfg.model.interface}+{cfg.model.readout_route}"
    return iter([(0, model)]), name, cfg
