"""The RQ2 study: does forecast credit reach the visual stream, and does its route matter? (Section 5,
Appendix C, Tables C.1-C.5, Figure C.1.)

Four parts, each a list of conditions (ForecastModelConfig overrides of the preset) x seeds:

- credit   (Table C.1, controlled rows; Figure C.1(a) credit maps): untrained initializations of the
           vision-token, shuffled-route and unindexed special-token models and of the aligned path at
           gamma in {0.05, 0.2, 1}: same-region share, centered gradient rank, credit maps
           (`predroute.diagnostics.credit`); no training;
- aligned  (Tables C.2, C.3): special-token (gamma = 0), aligned gamma in {0.05, 0.2, 1} and
           vision-token runs; init share, effective rank, spatial-tail probes, gap closure with the
           path on and, for the aligned runs, off (gamma set to 0 after training, same decoder, no
           further optimization);
- backward (Table C.4): the M = N special-token model under 1-D RoPE with anchored indices, untied
           and shared streams, attention route native / blocked / shuffled (Appendix C.3), with the
           vision-token model on the same RoPE encoder and the RQ1 unindexed special-token model as
           references; plus the check that special token i attends most strongly to patch i;
- pool     (Table C.5): the vision-token model with readout_route pool16 / pool4 / pool1 / shuffle /
           block (Appendix C.4), and the vision- and special-token references.

Output folder:  runs/<part>/<condition>_seed<s>/ (training runs), diagnostics/<part>/<run>.json (cached
per-run results), results_<part>.json, table_<part>.md, figures (credit_maps.png, region_routing.png).
"""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from predroute.errors import UserError
from predroute.io import atomic_text, json_safe, save_figure
from predroute.stats.aggregate import format_cell
from predroute.stats.aggregate import seed_cell as seed_stats

PARTS = ("credit", "aligned", "backward", "pool")
GAMMAS = (0.05, 0.2, 1.0)
ROPE_SPECIAL = dict(interface="special", positions="rope", special_index="anchored")
CREDIT_CLIPS = {"paper": 256, "cpu": 64, "smoke": 4}  # clips of the initialization credit audit


def credit_clips(preset: str, cfg):
    """The initialization audit's fixed tabletop clips for `preset` (`cfg` gives image size and horizon)."""
    from predroute.diagnostics.credit_cli import clip_batch

    n = CREDIT_CLIPS[preset]
    return clip_batch("object", cfg.model.image_size, cfg.horizon, n, max(2, n // 4), 12345)


@dataclass(frozen=True)
class Condition:
    """One row of a table: a model variant trained (or audited) once per seed."""

    name: str  # row label, as in the paper
    model: dict = field(default_factory=dict)  # ForecastModelConfig overrides of the preset
    path_off: bool = False  # also evaluate with the aligned path switched off (gamma = 0)
    group: str = ""  # table section (Table C.4: untied / shared / references)


def conditions(part: str) -> list[Condition]:
    """The conditions of one part, in table order."""
    aligned = [Condition(f"gamma={g:g}", dict(interface="aligned", gamma=g), path_off=True) for g in GAMMAS]
    if part == "credit":
        return [Condition("Vision-token", dict(interface="vision")),
                Condition("Shuffled route", dict(interface="vision", readout_route="shuffle")),
                Condition("Special-token", dict(interface="special")),
                *[dataclasses.replace(c, path_off=False) for c in aligned]]
    if part == "aligned":
        return [Condition("Special-token (gamma=0)", dict(interface="special")), *aligned,
                Condition("Vision-token", dict(interface="vision"))]
    if part == "backward":
        rows = []
        for untied, group in ((True, "Untied special-token stream"), (False, "Shared block weights")):
            for route, label in (("native", "Native credit"), ("block", "Credit blocked"), ("shuffle", "Credit shuffled")):
                rows.append(Condition(label, dict(ROPE_SPECIAL, untied=untied, attn_route=route), group=group))
        return rows + [Condition("Vision-token, same RoPE encoder", dict(interface="vision", positions="rope"),
                                 group="References"),
                       Condition("RQ1 special-token, unindexed", dict(interface="special"), group="References")]
    if part == "pool":
        routes = (("pool16", "Pool-16"), ("pool4", "Pool-4"), ("pool1", "Pool-1"), ("shuffle", "Shuffle"),
                  ("block", "Block"))
        return [Condition("Vision-token", dict(interface="vision")),
                *[Condition(label, dict(interface="vision", readout_route=r)) for r, label in routes],
                Condition("Special-token", dict(interface="special"))]
    raise UserError(f"--part {part!r}: expected one of {', '.join(PARTS)}")


def select_conditions(part: str, names: tuple[str, ...] = ()) -> list[Condition]:
    """The part's conditions named in `names` (slugs or "Group: Name"), in table order; all if none."""
    conds = conditions(part)
    if not names:
        return conds
    known = {slug(c): c for c in conds} | {row_label(c).lower(): c for c in conds}
    unknown = [n for n in names if n.lower() not in known]
    if unknown:
        raise UserError(f"--conditions: {', '.join(map(repr, unknown))} not a condition of part {part!r}; "
                        f"expected some of {', '.join(slug(c) for c in conds)}")
    chosen = {id(known[n.lower()]) for n in names}
    return [c for c in conds if id(c) in chosen]


def row_label(cond: Condition) -> str:
    """The condition's row key in results_<part>.json: "Group: Name" (row names repeat across groups)."""
    return f"{cond.group}: {cond.name}" if cond.group else cond.name


def slug(cond: Condition) -> str:
    return re.sub(r"[^a-z0-9]+", "-", f"{cond.group} {cond.name}".lower()).strip("-")


def run_dir_of(root: Path, part: str, cond: Condition, seed: int, steps: int | None = None) -> Path:
    """Where one condition's run of one seed lives in a study folder (a --steps study: its own name)."""
    return root / "runs" / part / (slug(cond) + ("" if steps is None else f"_steps{steps}") + f"_seed{seed}")


def run_config(preset: str, cond: Condition, seed: int, steps: int | None = None):
    """TrainConfig of one condition and seed (the preset, its model overridden by the condition)."""
    from predroute.studies.rq1 import SCALES
    from predroute.train.presets import get_preset

    base = get_preset(preset)
    if steps is not None:
        base = dataclasses.replace(base, steps=steps, warmup=min(base.warmup, steps // 5))
    if base.data is None and base.data_episodes < SCALES[preset].min_episodes:
        base = dataclasses.replace(base, data_episodes=SCALES[preset].min_episodes)
    model = dataclasses.replace(base.model, **cond.model)
    if "shuffle" in (model.readout_route, model.attn_route):  # the permutations' stream follows the seed;
        model = dataclasses.replace(model, route_seed=seed)  # elsewhere unused, so equal runs stay equal
    return dataclasses.replace(base, model=model, seed=seed)


def main(part: str = "credit", preset: str = "cpu", seeds: tuple[int, ...] = (0,), out: str = "runs/rq2",
         steps: int | None = None, device: str = "auto", jobs: int = 2, reuse: tuple[str, ...] = (),
         conditions: tuple[str, ...] = ()) -> dict:
    """RQ2: credit at initialization, aligned-path sweep, backward-only routing, gradient pooling.

    Args:
        part: credit (no training), aligned, backward or pool.
        preset: paper (GPU), cpu (minutes per run), smoke (seconds).
        seeds: initialization and training seeds.
        out: the study's output folder.
        steps: training steps instead of the preset's (a shorter study; runs are named by it).
        device: auto | cpu | cuda, for the frozen diagnostics.
        jobs: runs trained and diagnosed (part credit: initializations audited) at a time, as local
            one-thread processes (CPU); 1 does all in this process.
        reuse: other study folders (e.g. an RQ1 study's --out) whose finished runs are copied in where
            their config equals a planned run's, instead of training that run again. Finished runs of
            this study's other parts are always reused.
        conditions: only these rows of the part, each named by its run folders' prefix (e.g.
            untied-special-token-stream-native-credit) or as in the table ("Shared block weights: Credit
            blocked"); default: all. With --steps, a check of one row at another length.
    """
    from predroute.studies.rq1 import check_study_args, resolve_device

    check_study_args(preset, seeds)
    conds = select_conditions(part, conditions)
    root = Path(out)
    if part == "credit":
        results = credit_part(conds, preset, seeds, root, jobs)
    else:
        for folder in reuse:
            if not (Path(folder) / "runs").is_dir():
                raise UserError(f"--reuse {folder}: no runs/ folder there (expected a study's --out folder)")
        results = trained_part(part, conds, preset, seeds, root, steps, resolve_device(device), jobs,
                               [root, *map(Path, reuse)])
    table = TABLES[part](results)
    atomic_text(root / f"results_{part}.json", json.dumps(json_safe(results), indent=1) + "\n")
    atomic_text(root / f"table_{part}.md", table)
    if part != "credit":
        plot_trained_part(results, root / f"summary_{part}.png")
    print(f"RQ2 {part} written to {root}\n\n{table}")
    return results


# ----------------------------------------------------------------------------- credit at initialization


def init_audit(cfg, seed: int, clips) -> dict:
    """Credit diagnostics of the untrained model of `cfg` (Appendix C.1), one seed."""
    from predroute.diagnostics.credit_cli import audit_model
    from predroute.models.forecast import build_model

    model = build_model(cfg.model, seed=seed).eval()
    a = audit_model(model, clips[0], clips[1], grid=4, batch=8, seed=seed)
    return {"share": a["share"].nanmean().item(), "rank": a["rank"].nanmean().item(),
            "shuffled": a["shuffled"].nanmean().item(), "routing": a["routing"], "regions": a["regions"]}


def init_audits(tasks: dict[tuple[str, int], object], clips, jobs: int = 1) -> dict:
    """init_audit of every (condition name, seed) -> config task, `jobs` at a time as one-thread local
    processes (1: all in this process), with progress over the audited models (`run_tasks`)."""
    from predroute.studies.workers import run_tasks

    return run_tasks(init_audit, {task: (cfg, task[1], clips) for task, cfg in tasks.items()}, jobs,
                     label="credit at initialization", name=lambda task: f"{task[0]}, seed {task[1]}")


def credit_part(conds: list[Condition], preset: str, seeds, root: Path, jobs: int = 1) -> dict:
    """Table C.1 (controlled, initialization) and the Figure C.1(a) credit maps."""
    from predroute.diagnostics import credit

    tasks = {(cond.name, s): run_config(preset, cond, s) for cond in conds for s in seeds}
    cfg = next(iter(tasks.values()))  # every condition of a preset shares the image size and horizon
    clips = credit_clips(preset, cfg)
    audits = init_audits(tasks, clips, jobs)
    rows, maps, mats, shares = {}, {}, {}, {}
    for cond in conds:
        per = [audits[(cond.name, s)] for s in seeds]
        rows[cond.name] = {k: seed_stats([p[k] for p in per]) for k in ("share", "rank", "shuffled")}
        routing = sum(p["routing"].nan_to_num() for p in per) / len(per)  # averaged over initializations
        maps[cond.name] = credit.credit_map(routing, source=5)
        mats[cond.name] = sum(p["regions"].nan_to_num() for p in per) / len(per)
        shares[cond.name] = rows[cond.name]["share"]["mean"]
    root.mkdir(parents=True, exist_ok=True)
    credit.plot_credit_maps(maps, 5, 4, root / "credit_maps.png", shares)
    credit.plot_region_matrices(mats, root / "region_routing.png", shares)
    return {"study": dict(part="credit", preset=preset, seeds=list(seeds), clips=CREDIT_CLIPS[preset]),
            "rows": rows, "provenance": _provenance({f"{name}_seed{s}": c for (name, s), c in tasks.items()})}


# ----------------------------------------------------------------------------- trained parts


RECORD_VERSION = 3  # bump when `diagnose` records more or other fields: cached records are recomputed


def trained_part(part: str, conds: list[Condition], preset: str, seeds, root: Path, steps, device: str,
                 jobs: int = 1, reuse_from: list[Path] = ()) -> dict:
    """Train and diagnose every condition and seed (reusing finished runs and cached records)."""
    from predroute.studies.rq1 import SCALES

    scale = SCALES[preset]
    planned = [(cond, seed, run_dir_of(root, part, cond, seed, steps), run_config(preset, cond, seed, steps))
               for cond in conds for seed in seeds]
    cache_of = lambda run_dir: root / "diagnostics" / part / f"{run_dir.name}.json"
    from predroute.diagnostics.decoder import get_decoder_preset

    key = {"scale": dataclasses.asdict(scale), "version": RECORD_VERSION,
           "decoder": dataclasses.asdict(get_decoder_preset(scale.decoder))}  # a recalibrated preset keeps its name
    key = json.loads(json.dumps(json_safe(key)))  # as it reads back from the cached record
    copy_equal_runs([(run_dir, cfg) for _, _, run_dir, cfg in planned], reuse_from)
    records = {}  # run_dir -> cached record, or None while it has none
    for cond, _, run_dir, cfg in planned:
        records[run_dir] = _read_json(cache_of(run_dir), key)
        if records[run_dir] is None and part_independent(part, cond, cfg):
            records[run_dir] = copy_equal_record(root, run_dir, cache_of(run_dir), key)
    todo = [item for item in planned if records[item[2]] is None]
    if todo and jobs > 1 and device == "cpu":
        from predroute.studies.rq1 import fill_data_caches
        from predroute.studies.workers import run_tasks

        fill_data_caches([cfg for *_, cfg in todo])
        run_tasks(_run_condition, {run_dir: (part, preset, cond, seed, run_dir, cfg, cache_of(run_dir), key, device)
                                   for cond, seed, run_dir, cfg in todo},
                  jobs, label="trained and diagnosed", name=lambda run_dir: run_dir.name, logs=root / "logs" / part)
        records.update({run_dir: _read_json(cache_of(run_dir), key) for _, _, run_dir, _ in todo})
    state: dict = {}
    for cond, seed, run_dir, cfg in planned:  # whatever no worker did (jobs = 1, or a GPU), in this process
        if records[run_dir] is None:
            records[run_dir] = run_condition(part, preset, cond, seed, run_dir, cfg, cache_of(run_dir), key,
                                             device, state)
    rows = {}
    for cond in conds:
        per = [records[run_dir] for c, _, run_dir, _ in planned if c is cond]
        rows[row_label(cond)] = {"name": cond.name, "group": cond.group,
                         **{k: seed_stats([p.get(k) for p in per]) for k in METRICS}}
    return {"study": dict(part=part, preset=preset, seeds=list(seeds), steps=steps), "rows": rows,
            "provenance": _provenance({run_dir.name: cfg for *_, run_dir, cfg in planned}, scale)}


def _provenance(cfgs: dict, scale=None) -> dict:
    """The commit and every run's full TrainConfig (and the diagnostic scale) behind results_<part>.json."""
    from predroute.provenance import provenance

    extra = {} if scale is None else {"scale": scale}
    return provenance(runs={name: dataclasses.asdict(cfg) for name, cfg in cfgs.items()}, **extra)


def run_condition(part: str, preset: str, cond: Condition, seed: int, run_dir: Path, cfg, cache: Path, key: dict,
                  device: str, state: dict) -> dict:
    """Train one run (or resume it, or find it finished), diagnose it and cache its record.

    `state` keeps the study data and the credit clips between calls of one process."""
    from predroute.studies.rq1 import SCALES, load_study_data
    from predroute.train import train

    train(cfg, run_dir)
    if "data" not in state:
        state["data"] = load_study_data(cfg)
        state["clips"] = credit_clips(preset, cfg)
    print(f"diagnosing {run_dir.name}: decoder, probes, effective rank, credit at initialization", flush=True)
    record = diagnose(run_dir, cfg, cond, state["data"], SCALES[preset], device, part)
    record["init_share"] = init_audit(cfg, seed, state["clips"])["share"]
    atomic_text(cache, json.dumps(json_safe({**key, **record})))
    print(f"{run_dir.name}: record written to {cache}", flush=True)
    return record


def _run_condition(*task) -> dict:
    """run_condition as a worker task, with a fresh per-process state."""
    return run_condition(*task, state={})


def copy_equal_runs(planned: list[tuple[Path, object]], folders: list[Path]) -> None:
    """For each planned (run_dir, cfg) not yet finished, copy in a finished run found under
    <folder>/runs/ (any depth) whose config equals cfg up to runtime fields: its config, final
    weights and metrics, not its checkpoints. The copy is staged beside run_dir and then renamed."""
    import shutil

    from predroute.train.loop import CONFIG, is_finished_run_of

    todo = [(run_dir, cfg) for run_dir, cfg in planned if not is_finished_run_of(run_dir, cfg)]
    if not todo:
        return
    found = [p.parent for f in folders if (f / "runs").is_dir() for p in sorted((f / "runs").rglob(CONFIG))
             if (p.parent / "final").is_dir()]
    for run_dir, cfg in todo:
        source = next((p for p in found if p.resolve() != run_dir.resolve() and is_finished_run_of(p, cfg)), None)
        if source is None or run_dir.exists():
            continue  # a partial run of its own resumes instead
        stage = run_dir.with_name(run_dir.name + ".copying")
        shutil.rmtree(stage, ignore_errors=True)
        shutil.copytree(source, stage, ignore=shutil.ignore_patterns("checkpoints"))
        (stage / "reused_from.txt").write_text(f"{source.resolve()}\n")
        stage.rename(run_dir)
        print(f"reusing {source} as {run_dir} (same config)", flush=True)


PART_SPECIFIC = ("gap_off", "gap_moving_off", "diagonal_attention")  # what `diagnose` adds for some rows


def part_independent(part: str, cond: Condition, cfg) -> bool:
    """Whether `diagnose` records the same fields for this row as it would in any other part."""
    return not cond.path_off and not _has_diagonal_check(part, cfg)


def _has_diagonal_check(part: str, cfg) -> bool:
    return part == "backward" and cfg.model.interface != "vision" and cfg.model.special_index == "anchored"


def copy_equal_record(root: Path, run_dir: Path, cache: Path, key: dict) -> dict | None:
    """Copy the record of the same run from another part of this study: a cached record (same key,
    no part-specific field) of a run whose final weights are byte-identical to run_dir's. The
    diagnostics are deterministic given the weights, so recomputing them would give the same record.
    Returns the record, or None when there is no such twin."""
    from predroute.train.checkpoint import final_weights

    weights = final_weights(run_dir)
    if not weights.is_file():
        return None
    size, mine = weights.stat().st_size, None
    for record_path in sorted((root / "diagnostics").glob("*/*.json")):
        if record_path == cache:
            continue
        other = final_weights(root / "runs" / record_path.parent.name / record_path.stem)
        if not other.is_file() or other.stat().st_size != size:
            continue
        record = _read_json(record_path, key)
        if record is None or any(k in record for k in PART_SPECIFIC):
            continue
        mine = weights.read_bytes() if mine is None else mine
        if other.read_bytes() == mine:
            atomic_text(cache, json.dumps(json_safe({**key, **record})))
            print(f"reusing the diagnostics of {record_path.parent.name}/{record_path.stem} for {run_dir}", flush=True)
            return record
    return None


METRICS = ("init_share", "gap_on", "gap_off", "gap_moving_on", "gap_moving_off", "rank", "position", "action",
           "identity", "displacement", "geometry", "diagonal_attention", "oracle_slope")


def diagnose(run_dir: Path, cfg, cond: Condition, data, scale, device: str, part: str) -> dict:
    """Gap closure (all and moving pixels; path on/off), effective rank and spatial-tail probes of one
    frozen run."""
    from predroute.data.clips import clip_starts
    from predroute.diagnostics.decoder import get_decoder_preset, run_decoder
    from predroute.diagnostics.probes import ProbeConfig, run_probes
    from predroute.diagnostics.rank import encoder_rank
    from predroute.train import load_run

    episodes, val_ids, near = data
    model = load_run(run_dir).to(device)
    dec_cfg = dataclasses.replace(get_decoder_preset(scale.decoder), horizon=cfg.horizon)
    dec = run_decoder(model, episodes, val_ids, near, dec_cfg, device=device)
    every = dec["metrics"]["splits"]["all"]
    # the decoder's own calibration (Table B.2's oracle-change slope): a gap closure is read against it
    rec = {"gap_on": every["gap_closure"], "gap_moving_on": every["gap_closure_moving"],
           "oracle_slope": every["oracle_change_slope"]}
    probes = run_probes(model, episodes, val_ids, near, ProbeConfig(horizon=cfg.horizon, n_clips=scale.probe_clips))
    for name in ("position", "action", "identity", "displacement", "geometry"):
        rec[name] = probes["streams"]["visual"][name]["tail"]
    starts = clip_starts(episodes, cfg.horizon, val_ids)
    rec["rank"] = encoder_rank(model, episodes, starts, "visual", n_clips=scale.rank_clips).rank
    if _has_diagonal_check(part, cfg):
        rec["diagonal_attention"] = diagonal_attention(model, episodes, starts[:64])
    if cond.path_off:
        # the trained model and its decoder unchanged, only the forward path removed (Appendix C.2)
        model.interface_gamma = 0.0
        off = run_decoder(model, episodes, val_ids, near, dec_cfg, decoder=dec["decoder"], device=device)
        every = off["metrics"]["splits"]["all"]
        rec["gap_off"], rec["gap_moving_off"] = every["gap_closure"], every["gap_closure_moving"]
    return rec


def diagonal_attention(model, episodes, starts: np.ndarray) -> float:
    """Fraction of (clip, block, special token i) whose head-averaged attention over the patch keys
    peaks at patch i (Appendix C.3: "each special token attends most strongly to its patch"): the mean
    over blocks of `diagonal_attention_by_block`."""
    from predroute.diagnostics.probes import gather_frames

    return float(np.mean(diagonal_attention_by_block(model, gather_frames(episodes, starts))))


def diagonal_attention_by_block(model, frames, batch: int = 16) -> list[float]:
    """Per block, the fraction of (clip, special token i) whose head-averaged attention over the patch
    keys peaks at patch i. `model.attention_maps(images)` gives one (B, heads, L, L) map per block with
    the N patches first and the M = N special tokens next (`ForecastModel.attention_maps`)."""
    import torch

    n = model.cfg.num_patches
    hits = None
    with torch.no_grad():
        for s in range(0, len(frames), batch):
            maps = model.attention_maps(frames[s:s + batch])
            if maps[0].shape[-1] < 2 * n:
                raise UserError(f"diagonal attention needs M = N = {n} special tokens after the patches; the "
                                f"attention maps have {maps[0].shape[-1]} positions")
            rows = [(p.mean(dim=1)[:, n:2 * n, :n].argmax(dim=-1) == torch.arange(n)).float().mean(dim=1).sum()
                    for p in maps]  # per block: clips whose special queries peak at their own patch
            hits = rows if hits is None else [a + b for a, b in zip(hits, rows, strict=True)]
    return [h.item() / len(frames) for h in hits]


# ----------------------------------------------------------------------------- aggregation and tables


def _pm(cell: dict, scale: float = 1.0, digits: int = 3) -> str:
    return format_cell(cell, scale, digits)


# Table C.1 (controlled, initialization; five initializations in the paper): share, rank
PAPER_C1 = {"Vision-token": ("0.673 ± 0.041", "5.6 ± 0.4"), "Shuffled route": ("0.062 ± 0.002", "5.8 ± 0.4"),
            "Special-token": ("0.062 ± 0.000", "1.8 ± 0.1"), "gamma=0.05": ("0.071 ± 0.004", "--"),
            "gamma=0.2": ("0.149 ± 0.023", "--"), "gamma=1": ("0.484 ± 0.056", "--")}


def table_credit(results: dict) -> str:
    """Table C.1 layout (controlled, initialization) with the paper's values beside ours."""
    n = len(results["study"]["seeds"])
    lines = [f"**Spatial alignment of forecast credit at initialization** (Table C.1 layout; mean ± std over {n} "
             f"initialization(s), {results['study']['clips']} tabletop clips; chance 0.0625). Paper: Table C.1 "
             "(gamma rows: Table C.2 'Init. share').", "",
             "| Interface | Same-region share | Paper | Centered gradient rank | Paper | Shuffled-patch reference |",
             "|---|---:|---:|---:|---:|---:|"]
    for name, row in results["rows"].items():
        paper = PAPER_C1.get(name, ("--", "--"))
        lines.append(f"| {name} | {_pm(row['share'])} | {paper[0]} | {_pm(row['rank'], digits=1)} | {paper[1]} "
                     f"| {_pm(row['shuffled'])} |")
    return "\n".join(lines) + "\n"


def _table(results: dict, title: str, columns: list[tuple[str, str, float, int]]) -> str:
    n = len(results["study"]["seeds"])
    gaps = any(key.startswith("gap") for key, *_ in columns)
    lines = [f"**{title}** (mean ± std over {n} seed(s), preset {results['study']['preset']})."
             + (" Gap closed: decoded-forecast gap closure on all pixels, as in the paper's tables; moving px: "
                "on the moving pixels only (Appendix B.2); oracle slope: the run's decoder's oracle-change slope "
                "(its calibration, Table B.2's measure; 1 = decodes true feature changes at full size)."
                if gaps else ""), "",
             "| Condition | " + " | ".join(c[1] for c in columns) + " |", "|---|" + "---:|" * len(columns)]
    group = None
    for key, row in results["rows"].items():
        if row.get("group") and row["group"] != group:
            group = row["group"]
            lines.append(f"| *{group}* |" + " |" * len(columns))
        lines.append(f"| {row.get('name', key)} | " + " | ".join(_pm(row[k], s, d) for k, _, s, d in columns) + " |")
    return "\n".join(lines) + "\n"


def table_aligned(results: dict) -> str:
    """Tables C.2 and C.3 layouts."""
    c2 = _table(results, "Aligned-path rescue (Table C.2 layout)", [
        ("init_share", "Init. share", 1, 3), ("rank", "Eff. rank", 1, 1), ("position", "Position R² (tail)", 1, 2),
        ("gap_on", "Gap closed, path on (%)", 100, 1), ("gap_off", "Gap closed, path off (%)", 100, 1),
        ("gap_moving_on", "Moving px, path on (%)", 100, 1), ("gap_moving_off", "Moving px, path off (%)", 100, 1),
        ("oracle_slope", "Oracle slope", 1, 3)])
    c3 = _table(results, "Spatial-tail probes (Table C.3 layout)", [
        ("identity", "Identity", 1, 2), ("displacement", "Future disp.", 1, 2), ("action", "Action chunk", 1, 2),
        ("geometry", "Geometry", 1, 2)])
    return c2 + "\n" + c3


def table_backward(results: dict) -> str:
    """Table C.4 layout, plus the diagonal-attention check of Appendix C.3."""
    return _table(results, "Backward-only attention routing (Table C.4 layout)", [
        ("gap_on", "Gap closed (%)", 100, 1), ("rank", "Eff. rank", 1, 1), ("position", "Position R² (tail)", 1, 3),
        ("action", "Action R² (tail)", 1, 3), ("gap_moving_on", "Gap closed, moving px (%)", 100, 1),
        ("diagonal_attention", "Special i -> patch i", 1, 3), ("oracle_slope", "Oracle slope", 1, 3)])


def table_pool(results: dict) -> str:
    """Table C.5 layout."""
    return _table(results, "Spatial coarsening of vision-token credit (Table C.5 layout)", [
        ("gap_on", "Gap closed (%)", 100, 1), ("rank", "Eff. rank", 1, 1), ("position", "Position R² (tail)", 1, 2),
        ("action", "Action R² (tail)", 1, 2), ("gap_moving_on", "Gap closed, moving px (%)", 100, 1),
        ("init_share", "Init. share", 1, 3), ("oracle_slope", "Oracle slope", 1, 3)])


SUMMARY_PANELS = (("gap_moving_on", "gap closed, moving px (%)", 100), ("gap_on", "gap closed, all px (%)", 100),
                  ("rank", "effective rank", 1), ("position", "position R² (spatial tail)", 1),
                  ("action", "action R² (spatial tail)", 1))


def plot_trained_part(results: dict, path: Path) -> None:
    """One panel per measure, one bar per condition (mean over seeds; each seed a dot)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(results["rows"].values())
    labels = [(f"{r['group'].split()[0]}: " if r.get("group") else "") + r["name"] for r in rows]
    fig, axes = plt.subplots(1, len(SUMMARY_PANELS), figsize=(3.0 * len(SUMMARY_PANELS), 0.32 * len(rows) + 1.6),
                             sharey=True)
    y = np.arange(len(rows))
    for ax, (key, title, scale) in zip(axes, SUMMARY_PANELS, strict=True):
        means = [np.nan if r[key]["mean"] is None else r[key]["mean"] * scale for r in rows]
        ax.barh(y, means, color="tab:blue", alpha=0.5)
        for i, r in enumerate(rows):
            seeds = [v * scale for v in r[key]["seeds"] if v is not None]
            ax.plot(seeds, [i] * len(seeds), "k.", ms=4)
        ax.axvline(0, color="0.3", lw=0.6)
        ax.set_title(title, fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0].set_yticks(y, labels)
    axes[0].invert_yaxis()
    study = results["study"]
    fig.suptitle(f"RQ2 {study['part']} ({study['preset']} preset, seeds {', '.join(map(str, study['seeds']))}): "
                 "bars = mean, dots = seeds", fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)


TABLES = {"credit": table_credit, "aligned": table_aligned, "backward": table_backward, "pool": table_pool}


# ----------------------------------------------------------------------------- files


def _read_json(path: Path, key: dict) -> dict | None:
    """The cached record at `path` if it was written under the same cache key, else None."""
    if not path.is_file():
        return None
    record = json.loads(path.read_text())
    return record if {k: record.pop(k, None) for k in key} == key else None
