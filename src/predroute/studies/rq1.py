"""The RQ1 study: does the prediction interface shape what the visual stream learns? (Section 4,
Appendix B, Tables B.2-B.3, Figure 2; controls of Appendix B.4.)

For every seed it trains the vision-token and the special-token interface with the same target,
horizon, backbone and optimisation (reusing finished runs), then runs on the frozen encoders the
decoded-forecast evaluation (`diagnostics.decoder`), the ridge probes (`diagnostics.probes`; the
special-token model is probed on its visual grid and on its special-token stream) and the effective
rank (`diagnostics.rank`). Its output folder holds

    runs/<interface>_<positions>_<target>_seed<s>/   training runs (predroute.train)
    diagnostics/<run name>/diagnostics.json          per-run results, reused when the scale matches
    results.json                                     per seed and aggregated (mean, std over seeds)
    table_b2.md, table_b3.md                         Tables B.2 and B.3 layouts
    decoded_forecasts.png, probe_radar.png, effective_rank.png

Controls (Appendix B.4) are options of the same study: `--target frozen-run:DIR` (a frozen
forecast-trained teacher) or `frozen-encoder:PATH` (a local pretrained encoder), and
`--positions rope` (1-D RoPE; special token i then sits at RoPE index N + i, "anchored"). Under a
frozen target both interfaces share one teacher feature space, so one pixel decoder per seed serves
both (the paper's "one shared pixel decoder").
"""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from predroute.errors import UserError
from predroute.io import atomic_json, atomic_npz, atomic_text, json_safe, save_figure
from predroute.stats.aggregate import format_cell
from predroute.stats.aggregate import seed_cell as seed_stats

INTERFACES = ("vision", "special")
MIN_DECODER_EPISODES = 2  # held-out episodes the decoded-forecast evaluation needs (fit and score sets)
COLUMNS = (("vision", "visual", "Vision-token visual"), ("special", "visual", "Special-token visual"),
           ("special", "special", "Special-token stream"))
PROBE_ROWS = (("position", "Position"), ("identity", "Identity"), ("displacement", "Future displacement"),
              ("action", "Action chunk"), ("geometry", "Geometry"))


@dataclass(frozen=True)
class DiagnosticScale:
    """How large the frozen diagnostics are at one training preset."""

    decoder: str  # decoder preset (predroute.diagnostics.decoder.PRESETS)
    probe_clips: int  # clip bank of the probes (the paper: 2,000)
    rank_clips: int  # clips of the effective-rank sample (the paper: 128, x 64 tokens)
    min_episodes: int = 0  # generated episodes at least (the smoke preset's 3 leave no held-out pair)


SCALES = {"paper": DiagnosticScale("paper", 2000, 128), "cpu": DiagnosticScale("cpu", 2000, 128),
          "smoke": DiagnosticScale("smoke", 200, 16, min_episodes=60)}


def run_config(preset: str, interface: str, seed: int, data: str | None, target: str, positions: str,
               steps: int | None = None):
    """The TrainConfig of one run: the preset with this interface, target, positions and seed."""
    from predroute.train.presets import get_preset

    base = get_preset(preset)
    if steps is not None:
        base = dataclasses.replace(base, steps=steps, warmup=min(base.warmup, steps // 5))
    if data is None and base.data_episodes < SCALES[preset].min_episodes:
        base = dataclasses.replace(base, data_episodes=SCALES[preset].min_episodes)
    special_index = "anchored" if positions == "rope" and interface != "vision" else "learned"
    model = dataclasses.replace(base.model, interface=interface, target=target, positions=positions,
                                special_index=special_index)
    return dataclasses.replace(base, model=model, seed=seed, data=data)


def run_name(interface: str, seed: int, target: str, positions: str, steps: int | None = None) -> str:
    tag = "ema" if target == "ema" else re.sub(r"[^A-Za-z0-9_.-]+", "-", target.replace(":", "-"))[:60]
    return f"{interface}_{positions}_{tag}" + ("" if steps is None else f"_steps{steps}") + f"_seed{seed}"


def main(preset: str = "cpu", seeds: tuple[int, ...] = (0,), data: str | None = None, out: str = "runs/rq1",
         target: str = "ema", positions: str = "learned", device: str = "auto", steps: int | None = None,
         jobs: int = 2) -> dict:
    """RQ1: train both interfaces per seed, then decoded forecasts, probes and effective rank.

    Args:
        preset: training preset: paper (GPU), cpu (minutes per run on a laptop), smoke (seconds).
        seeds: training seeds; each trains a vision-token and a special-token run.
        data: LIBERO-layout HDF5 file or folder (with gt/); default: the embedded tabletop suite.
        out: the study's output folder (runs, diagnostics, results.json, tables, figures).
        target: ema | frozen-run:DIR | frozen-encoder:PATH (Appendix B.4 controls).
        positions: learned | rope (1-D RoPE, special tokens anchored at N + i).
        device: auto | cpu | cuda, for the frozen diagnostics.
        steps: training steps instead of the preset's (a shorter study; runs are named by it).
        jobs: runs at a time, each a one-thread local process (2 = both interfaces at once on a
            2-core laptop); 1 trains in this process. On the CPU with EMA targets each worker diagnoses
            its run as soon as it has trained it, so no core waits on another run's training.
    """
    from predroute.train import train

    if positions not in ("learned", "rope"):
        raise UserError(f"--positions {positions!r}: expected learned or rope")
    check_study_args(preset, seeds)
    root = Path(out)
    planned = {(interface, seed): (root / "runs" / run_name(interface, seed, target, positions, steps),
                                   run_config(preset, interface, seed, data, target, positions, steps))
               for seed in seeds for interface in INTERFACES}
    device = resolve_device(device)
    if jobs > 1 and device == "cpu" and target == "ema":
        train_and_diagnose_in_parallel(planned, SCALES[preset], root, jobs)
    elif jobs > 1:
        train_in_parallel(list(planned.values()), jobs)
    runs = {key: (train(cfg, run_dir), cfg) for key, (run_dir, cfg) in planned.items()}
    per_run = diagnose_runs(runs, SCALES[preset], root, device, jobs)
    results = summarize_study(per_run, dict(preset=preset, seeds=list(seeds), data=data, target=target,
                                            positions=positions, steps=steps or runs[(INTERFACES[0], seeds[0])][1].steps))
    results["provenance"] = study_provenance(runs, SCALES[preset])
    write_outputs(root, results, per_run)
    print(f"RQ1 study written to {root}: results.json, table_b2.md, table_b3.md, figures")
    print((root / "table_b2.md").read_text() + "\n" + (root / "table_b3.md").read_text())
    return results


def study_provenance(runs: dict, scale: DiagnosticScale) -> dict:
    """The commit and every config behind results.json: each run's TrainConfig, the diagnostic scale,
    the decoder's and the probes' configs."""
    from predroute.diagnostics.decoder import get_decoder_preset
    from predroute.diagnostics.probes import ProbeConfig
    from predroute.provenance import provenance

    horizon = next(iter(runs.values()))[1].horizon
    return json_safe(provenance(scale=scale, decoder=dataclasses.replace(get_decoder_preset(scale.decoder), horizon=horizon),
                                probes=ProbeConfig(horizon=horizon, n_clips=scale.probe_clips),
                                runs={Path(run_dir).name: dataclasses.asdict(cfg) for run_dir, cfg in runs.values()}))


def check_study_args(preset: str, seeds) -> None:
    """The checks every study makes of its --preset and --seeds."""
    if preset not in SCALES:
        raise UserError(f"--preset {preset!r}: expected one of {', '.join(SCALES)}")
    if not seeds:
        raise UserError("--seeds: expected at least one seed")
    if len(set(seeds)) != len(seeds):
        raise UserError(f"--seeds {' '.join(map(str, seeds))}: a seed is repeated")


def fill_data_caches(cfgs) -> None:
    """Generate (or find) the cached data of every config here, before worker processes start, so
    that no two of them generate the same file concurrently."""
    from predroute.train.data import data_path

    for path in {str(data_path(cfg)) for cfg in cfgs}:
        print(f"data: {path}", flush=True)


def train_in_parallel(planned: list, jobs: int) -> None:
    """Train the unfinished runs as `jobs` local processes (predroute.train.launch; the presets use one
    torch thread per process).

    The data cache is filled first, in this process, so the workers never generate it concurrently.
    """
    from predroute.train.checkpoint import final_weights
    from predroute.train.launch import launch_local, prepare_runs

    todo = [(run_dir, cfg) for run_dir, cfg in planned if not final_weights(run_dir).is_file()]
    if not todo:
        return
    fill_data_caches([cfg for _, cfg in todo])
    names = ", ".join(run_dir.name for run_dir, _ in todo)
    print(f"training {len(todo)} runs, {jobs} at a time ({names}); logs: RUN/train.log", flush=True)
    launch_local(prepare_runs([cfg for _, cfg in todo], [run_dir for run_dir, _ in todo]), jobs=jobs)


def train_and_diagnose_in_parallel(planned: dict, scale: DiagnosticScale, root: Path, jobs: int) -> None:
    """Each planned run not yet trained or not yet diagnosed at this scale as one task of `jobs`
    one-thread worker processes: train it (resuming a checkpoint), then diagnose it into the cache that
    `diagnose_runs` reads. EMA targets only: each run is its own decoder's feature space, so no run's
    diagnosis waits on another's. A worker's output goes to RUN/train.log, as a training subprocess's does."""
    from predroute.studies.workers import run_tasks
    from predroute.train.checkpoint import final_weights
    from predroute.train.loop import check_config

    todo = {key: (run_dir, cfg) for key, (run_dir, cfg) in planned.items()
            if not final_weights(run_dir).is_file() or not _is_cached(root, run_dir, scale)}
    if not todo:
        return
    for run_dir, cfg in todo.values():  # a started run of another config is refused before any worker starts
        check_config(run_dir, cfg)
    fill_data_caches([cfg for _, cfg in todo.values()])
    names = ", ".join(run_dir.name for run_dir, _ in todo.values())
    print(f"training and diagnosing {len(todo)} runs, {jobs} at a time ({names}); logs: RUN/train.log", flush=True)
    run_tasks(_train_and_diagnose, {key: (run_dir, cfg, scale, root) for key, (run_dir, cfg) in todo.items()},
              jobs, label="trained and diagnosed", name=lambda key: todo[key][0].name)


def _train_and_diagnose(run_dir: Path, cfg, scale: DiagnosticScale, root: Path) -> None:
    """One run's training (a finished run returns at once) and, unless cached, its diagnostics."""
    import contextlib

    from predroute.train import train
    from predroute.train.launch import LOG

    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / LOG, "a", buffering=1) as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        train(cfg, run_dir)
        if not _is_cached(root, run_dir, scale):
            print(f"diagnosing {run_dir.name}: decoder, probes, effective rank", flush=True)
            _diagnose_and_cache(run_dir, cfg, scale, root, "cpu")


def resolve_device(device: str) -> str:
    import torch

    if device not in ("auto", "cpu", "cuda"):
        raise UserError(f"--device {device!r}: expected auto, cpu or cuda")
    return ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device


# ----------------------------------------------------------------------------- diagnostics per run


def load_study_data(cfg):
    """(episodes, validation ids, near-center per episode) of the data a run trained on."""
    from predroute.data.clips import episode_split, spatial_split
    from predroute.train.data import data_path, load_episodes

    episodes = load_episodes(data_path(cfg), cfg.data_size)
    return episodes, episode_split(len(episodes))[1], spatial_split(episodes)


def diagnose_runs(runs: dict, scale: DiagnosticScale, root: Path, device: str, jobs: int = 1) -> dict:
    """{(interface, seed): {"decoder", "probes", "rank", "samples", "examples"}} for every run,
    read from diagnostics/<run>/ when a previous call computed it at the same scale.

    With jobs > 1 on the CPU and EMA targets (each run has its own decoder), the missing runs are
    diagnosed first in `jobs` worker processes, which fill the same cache.
    """
    first_cfg = next(iter(runs.values()))[1]
    folder = lambda run_dir: root / "diagnostics" / Path(run_dir).name
    out = {k: _read_cached(folder(run_dir), _cache_key(run_dir, scale)) for k, (run_dir, _) in runs.items()}
    todo = [k for k, record in out.items() if record is None]
    if jobs > 1 and device == "cpu" and len(todo) > 1 and all(runs[k][1].model.target == "ema" for k in todo):
        from predroute.studies.workers import run_tasks

        print(f"diagnosing {len(todo)} runs, {jobs} at a time", flush=True)
        run_tasks(_diagnose_and_cache, {k: (*runs[k], scale, root, device) for k in todo}, jobs,
                  label="diagnosed", name=lambda k: Path(runs[k][0]).name)
        out.update({k: _read_cached(folder(runs[k][0]), _cache_key(runs[k][0], scale)) for k in todo})
    data = None
    shared: dict[int, object] = {}  # seed -> decoder shared by both interfaces under a frozen target
    for (interface, seed), (run_dir, cfg) in runs.items():
        key = _cache_key(run_dir, scale)
        cached = out[(interface, seed)]
        if cached is None:
            data = data or load_study_data(first_cfg)
            cached = diagnose_run(run_dir, cfg, data, scale, device, shared, seed)
            _write_cached(folder(run_dir), key, cached)
        out[(interface, seed)] = cached
    return out


def _diagnose_and_cache(run_dir, cfg, scale: DiagnosticScale, root: Path, device: str) -> None:
    """One run's diagnostics, as a worker task: computed from its own data and written to the cache."""
    record = diagnose_run(run_dir, cfg, load_study_data(cfg), scale, device, {}, cfg.seed)
    _write_cached(root / "diagnostics" / Path(run_dir).name, _cache_key(run_dir, scale), record)


def diagnose_run(run_dir: Path, cfg, data, scale: DiagnosticScale, device: str, shared: dict, seed: int) -> dict:
    """Decoder, probes and effective rank of one frozen run (Appendices B.2, B.3)."""
    from predroute.data.clips import clip_starts
    from predroute.diagnostics.decoder import get_decoder_preset, run_decoder
    from predroute.diagnostics.probes import ProbeConfig, run_probes
    from predroute.diagnostics.rank import encoder_rank
    from predroute.train import load_run

    episodes, val_ids, near = data
    model = load_run(run_dir).to(device)
    dec_cfg = dataclasses.replace(get_decoder_preset(scale.decoder), horizon=cfg.horizon)
    frozen = cfg.model.target != "ema"
    skipped = {}
    if len(val_ids) < MIN_DECODER_EPISODES:
        skipped["decoder"] = (f"not computed: the decoder fits on held-out episodes and is scored on others "
                              f"(at least {MIN_DECODER_EPISODES}), and this set of {len(episodes)} episodes holds out "
                              f"{len(val_ids)} (every tenth, Appendix B.1)")
        dec = {"metrics": None, "samples": {}, "examples": {}}
        skipped["probes"] = (f"not computed: a probe is fit on some held-out episodes and scored on others, and "
                             f"this set holds out {len(val_ids)}")
    else:
        dec = run_decoder(model, episodes, val_ids, near, dec_cfg, decoder=shared.get(seed) if frozen else None,
                          device=device)
    if frozen and "decoder" in dec:
        shared[seed] = dec["decoder"]
    probes = run_probes(model, episodes, val_ids, near, ProbeConfig(horizon=cfg.horizon, n_clips=scale.probe_clips))
    starts = clip_starts(episodes, cfg.horizon, val_ids)
    streams = ("visual", "special") if cfg.model.interface != "vision" else ("visual",)
    rank = {s: dataclasses.asdict(encoder_rank(model, episodes, starts, s, n_clips=scale.rank_clips))
            for s in streams}
    return {"decoder": dec["metrics"], "probes": probes, "rank": rank, "samples": dec["samples"],
            "examples": dec["examples"], "skipped": skipped}


def _cache_key(run_dir: Path, scale: DiagnosticScale) -> dict:
    """Cached diagnostics are reused only for the same scale, the same decoder and probe configs (a
    recalibrated decoder preset keeps its name) and the same final weights."""
    from predroute.diagnostics.decoder import get_decoder_preset
    from predroute.train.checkpoint import final_weights

    weights = final_weights(run_dir)
    key = {"scale": dataclasses.asdict(scale), "decoder": dataclasses.asdict(get_decoder_preset(scale.decoder)),
           "weights_mtime_ns": weights.stat().st_mtime_ns}
    return json.loads(json.dumps(json_safe(key)))  # as it reads back from diagnostics.json (tuples -> lists)


def _cached_record(folder: Path, key: dict) -> dict | None:
    """diagnostics.json of `folder` when it was written under `key`, else None (the arrays not read)."""
    path = folder / "diagnostics.json"
    if not path.is_file():
        return None
    record = json.loads(path.read_text())
    return record if record.get("cache_key") == key else None


def _is_cached(root: Path, run_dir: Path, scale: DiagnosticScale) -> bool:
    """Whether the study in `root` holds this trained run's diagnostics at `scale` (`_cache_key`)."""
    return _cached_record(root / "diagnostics" / Path(run_dir).name, _cache_key(run_dir, scale)) is not None


def _read_cached(folder: Path, key: dict) -> dict | None:
    record = _cached_record(folder, key)
    if record is None:
        return None
    with np.load(folder / "samples.npz") as f:
        record["samples"] = {k: f[k] for k in f.files}
    examples: dict = {}
    with np.load(folder / "examples.npz") as f:
        for key in f.files:
            split, name = key.split("/", 1)
            examples.setdefault(split, {})[name] = f[key] if f[key].ndim else f[key].item()
    record["examples"] = examples
    return record


def _write_cached(folder: Path, key: dict, record: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    atomic_npz(folder / "samples.npz", record["samples"])
    atomic_npz(folder / "examples.npz", {f"{s}/{k}": np.asarray(v) for s, ex in record["examples"].items()
                                          for k, v in ex.items()})
    body = {k: v for k, v in record.items() if k not in ("samples", "examples")}
    atomic_text(folder / "diagnostics.json", json.dumps(json_safe({"cache_key": key, **body}), indent=1))


# ----------------------------------------------------------------------------- aggregation


def summarize_study(per_run: dict, study: dict) -> dict:
    """results.json: the study, every run's results, and the aggregate over seeds."""
    from predroute.diagnostics.decoder import aggregate_seeds

    seeds = study["seeds"]
    agg: dict = {"decoder": {}, "probes": {}, "rank": {}}
    skipped = {}
    for record in per_run.values():
        for what, reason in record.get("skipped", {}).items():
            skipped.setdefault(what, reason)
    for interface in INTERFACES:
        runs = [per_run[(interface, s)] for s in seeds]
        agg["decoder"][interface] = (None if any(r["decoder"] is None for r in runs) else
                                     aggregate_seeds([{"metrics": r["decoder"], "samples": r["samples"]} for r in runs]))
    for interface, stream, _ in COLUMNS:
        runs = [per_run[(interface, s)] for s in seeds]
        col = f"{interface}/{stream}"
        agg["probes"][col] = {name: {split: seed_stats([r["probes"]["streams"][stream][name][split] for r in runs])
                                     for split in ("near", "tail")} for name, _ in PROBE_ROWS}
        agg["rank"][col] = {**seed_stats([r["rank"][stream]["rank"] for r in runs]),
                            "n_tokens": runs[0]["rank"][stream]["n_tokens"]}
    per_seed = {f"{i}/seed{s}": {"decoder": per_run[(i, s)]["decoder"], "probes": per_run[(i, s)]["probes"],
                                 "rank": per_run[(i, s)]["rank"]} for i in INTERFACES for s in seeds}
    return json_safe({"study": study, "skipped": skipped, "aggregate": agg, "runs": per_seed})


# ----------------------------------------------------------------------------- tables


def _pm(cell: dict, scale: float = 1.0, digits: int = 3) -> str:
    return format_cell(cell, scale, digits, missing="n/a")


def table_b2(results: dict) -> str:
    """Table B.2's layout: gap closure (percent) by split, then the forecast diagnostics."""
    dec = results["aggregate"]["decoder"]
    if any(dec[i] is None for i in INTERFACES):
        reason = results.get("skipped", {}).get("decoder", "not computed")
        return f"**Decoded-forecast results** (Table B.2 layout): {reason}.\n"
    lines = ["**Decoded-forecast results** (Table B.2 layout). Gap closure in percent; mean ± std over "
             f"{len(results['study']['seeds'])} seed(s); change-map correlation: pooled median [range of seed medians].",
             "", "| Split | All pixels: Vision | All pixels: Special | Moving pixels: Vision | Moving pixels: Special |",
             "|---|---:|---:|---:|---:|"]
    for split, label in (("all", "All"), ("near", "Near-center"), ("tail", "Spatial tail")):
        cells = [_pm(dec[i][split][k], 100.0, 1) for k in ("gap_closure", "gap_closure_moving") for i in INTERFACES]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += ["", "| Forecast diagnostic | Vision | Special |", "|---|---:|---:|"]
    for key, label in (("decoded_change_slope", "Decoded-change slope"), ("oracle_change_slope", "Oracle-change slope")):
        lines.append(f"| {label} | " + " | ".join(_pm(dec[i]["all"][key]) for i in INTERFACES) + " |")
    corr = [dec[i]["all"]["change_map_correlation"] for i in INTERFACES]
    lines.append("| Change-map correlation | " + " | ".join(_median_range(c) for c in corr) + " |")
    return "\n".join(lines) + "\n"


def _median_range(c: dict) -> str:
    if c.get("pooled_median") is None:
        return "n/a"
    lo, hi = c.get("seed_median_min"), c.get("seed_median_max")
    return f"{c['pooled_median']:.3f} [{lo:.3f}, {hi:.3f}]" if lo is not None and hi is not None else f"{c['pooled_median']:.3f}"


def table_b3(results: dict) -> str:
    """Table B.3's layout: probes by target and split for the three readouts, then effective rank."""
    probes, rank = results["aggregate"]["probes"], results["aggregate"]["rank"]
    cols = [f"{i}/{s}" for i, s, _ in COLUMNS]
    lines = ["**Frozen-feature probes** (Table B.3 layout). Mean ± std over "
             f"{len(results['study']['seeds'])} seed(s); identity is accuracy, the rest R^2 (relative to the "
             "training-set mean).", "", "| Target | Split | " + " | ".join(t for _, _, t in COLUMNS) + " |",
             "|---|---|---:|---:|---:|"]
    for name, label in PROBE_ROWS:
        for split, split_label in (("near", "Near"), ("tail", "Tail")):
            row = [label if split == "near" else "", split_label] + [_pm(probes[c][name][split]) for c in cols]
            lines.append("| " + " | ".join(row) + " |")
    n_tokens = {rank[c]["n_tokens"] for c in cols}
    lines.append("| Effective rank | | " + " | ".join(_pm(rank[c], digits=1) for c in cols) + " |")
    lines += ["", f"Effective rank on {', '.join(map(str, sorted(n_tokens)))} tokens per model "
              "(ranks from different sample sizes are not comparable)."]
    if "probes" in results.get("skipped", {}):
        lines.append(f"Probes: {results['skipped']['probes']}.")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- figures and files


def write_outputs(root: Path, results: dict, per_run: dict) -> None:
    """results.json, the two tables and the three figures, each written atomically."""
    from predroute.diagnostics.decoder import plot_decoded_forecasts

    root.mkdir(parents=True, exist_ok=True)
    atomic_json(root / "results.json", results, indent=1)  # strict: a NaN cell becomes null
    atomic_text(root / "table_b2.md", table_b2(results))
    atomic_text(root / "table_b3.md", table_b3(results))
    seed = results["study"]["seeds"][0]
    examples = {f"{i}-token (seed {seed})": per_run[(i, seed)]["examples"] for i in INTERFACES
                if per_run[(i, seed)]["examples"]}
    if examples:
        plot_decoded_forecasts(examples, root / "decoded_forecasts.png")
    plot_probe_radar(results, root / "probe_radar.png")
    plot_rank_bars(results, root / "effective_rank.png")


def plot_probe_radar(results: dict, path: Path) -> None:
    """Figure 2(d): one radar per readout, solid near-center and dashed spatial tail, effective rank
    below. Values are clipped to [0, 1] for drawing (negative R^2 sits at the centre)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    probes, rank = results["aggregate"]["probes"], results["aggregate"]["rank"]
    angles = np.linspace(0, 2 * np.pi, len(PROBE_ROWS), endpoint=False)
    closed = np.concatenate([angles, angles[:1]])
    fig, axes = plt.subplots(1, len(COLUMNS), subplot_kw={"projection": "polar"}, figsize=(4 * len(COLUMNS), 4.2))
    for ax, (interface, stream, title) in zip(axes, COLUMNS, strict=True):
        col = f"{interface}/{stream}"
        for split, style in (("near", "-"), ("tail", "--")):
            vals = [probes[col][name][split]["mean"] for name, _ in PROBE_ROWS]
            vals = np.clip([0.0 if v is None else v for v in vals], 0, 1)
            ax.plot(closed, np.concatenate([vals, vals[:1]]), style, label="near-center" if split == "near" else "spatial tail")
        ax.set_xticks(angles, [label for _, label in PROBE_ROWS], fontsize=8)
        ax.set_ylim(0, 1)
        ax.tick_params(axis="y", labelsize=7)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(f"effective rank {_pm(rank[col], digits=1)}", fontsize=9)
    axes[0].legend(loc="lower left", fontsize=8, bbox_to_anchor=(-0.1, -0.25))
    fig.tight_layout()
    save_figure(fig, path)


def plot_rank_bars(results: dict, path: Path) -> None:
    """Effective rank per readout: mean over seeds, error bar one standard deviation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rank = results["aggregate"]["rank"]
    cols = [f"{i}/{s}" for i, s, _ in COLUMNS]
    means = [rank[c]["mean"] or 0.0 for c in cols]
    stds = [rank[c]["std"] or 0.0 for c in cols]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.bar(range(len(cols)), means, yerr=stds, capsize=4, color=["tab:blue", "tab:orange", "tab:red"])
    ax.set_xticks(range(len(cols)), [t for _, _, t in COLUMNS], fontsize=8)
    ax.set_ylabel(f"effective rank ({rank[cols[0]]['n_tokens']} tokens)")
    fig.tight_layout()
    save_figure(fig, path)
