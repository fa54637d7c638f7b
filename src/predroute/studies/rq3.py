"""The RQ3 study: does the prediction interface shape a VLA policy's robustness? (Section 6, Appendix D;
Table 1, Table D.1, Figure D.2.)

For every seed it trains the six policy variants of Appendix D.1 (`none`, `special16`, `special_full`,
`anchored_full`, `vision`, `vision_shuffled`) with `predroute train policy`'s loop (a finished run is
reused, a killed one resumes from its newest checkpoint), then evaluates each closed loop with
`predroute eval policy`'s evaluator: the same paired episodes (trial k of task t has one seed under
every condition and for every variant), resumed through its per-episode records; a finished
evaluation (results.json of the same config, no episode left) is read, not rerun. Output folder:

    runs/<variant>_seed<s>/     training runs (predroute.train)
    eval/<variant>_seed<s>/     evaluations (records/, results.json, per-run tables)
    logs/<variant>_seed<s>.log  each run's training and evaluation output
    table_1.md                  Table 1: LIBERO mean, Position and PRO mean as mean ± std over seeds,
                                the other columns seed means, retention; the paper's values beside
    table_d1.md                 Table D.1: per suite x condition, seed means
    results.json                git commit, the full configs, per-run results, the Figure D.2 offsets
    summary.png                 success per condition and variant (bars: seed means, dots: seeds)
    anchored_index.png          Figure D.2: special-token-to-patch offsets, native against anchored
    table_d3.md, table_d4.md    with --diagnostics (`rq3_audit`): credit through the VLA per layer (Table
    table_d5.md                 D.3), layer probes (Table D.4), native against anchored indices (Table D.5),
    association.png             displacement R^2 vs position-shift success
    diagnostics/                the probe frame bank and each run's cached diagnostics
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from dataclasses import asdict
from pathlib import Path
from typing import Literal

import numpy as np

from predroute.errors import UserError
from predroute.io import atomic_json, atomic_text, save_figure
from predroute.policies.config import INTERFACES as VARIANTS

LABELS = {"none": "Baseline (no forecast)", "special16": "Special-token (M=16)",
          "special_full": "Special-token (M=N)", "anchored_full": "Special-token (M=N, anchored)",
          "vision": "Vision-token", "vision_shuffled": "Vision-token, shuffled future"}
# Table 1 of the paper (pi0.5, three seeds; M = N = 256 there): LIBERO, Lang., Position, Object, Task, Env.,
# PRO mean, Ret.
PAPER_T1 = {
    "none": ("92.3 ± 1.3", "86.0", "48.8 ± 5.9", "72.3", "40.8", "49.5", "59.5 ± 1.8", "0.635"),
    "special16": ("92.0 ± 1.7", "84.0", "45.9 ± 3.2", "79.1", "43.2", "51.7", "60.8 ± 1.5", "0.653"),
    "special_full": ("90.7 ± 0.8", "85.7", "45.3 ± 3.3", "76.6", "41.4", "52.2", "60.2 ± 1.8", "0.658"),
    "anchored_full": ("92.6 ± 0.5", "85.8", "54.5 ± 2.4", "80.3", "44.3", "52.4", "63.5 ± 1.1", "0.678"),
    "vision": ("94.7 ± 1.9", "88.3", "60.9 ± 1.0", "77.6", "46.0", "58.8", "66.3 ± 0.6", "0.696"),
    "vision_shuffled": ("92.2 ± 1.6", "85.0", "42.8 ± 6.3", "76.6", "38.8", "52.7", "59.2 ± 1.6", "0.635"),
}


def run_name(variant: str, seed: int) -> str:
    return f"{variant}_seed{seed}"


def run_config(preset: str, variant: str, seed: int, data: str | None = None, grasp: str = "strict"):
    """PolicyTrainConfig of one variant and seed: the policy preset with this interface (Appendix D.1),
    on tabletop demonstrations of the `grasp` rule (or on `data`)."""
    from predroute.train.presets import get_policy_preset

    base = get_policy_preset(preset)
    return dataclasses.replace(base, model=dataclasses.replace(base.model, interface=variant), seed=seed,
                               data=None if data is None else str(data), grasp=grasp)


def study_backend(backend: str | None, grasp: str) -> str:
    """The evaluation backend: the tabletop of the study's grasp rule when none is named; a named one
    must use that rule (checked before anything trains, not at the first evaluation)."""
    from predroute.eval.protocol import load_backend
    from predroute.eval.tabletop import backend_name

    if backend is None:
        return backend_name(grasp)
    rule = getattr(load_backend(backend), "grasp", None)
    if rule is not None and rule != grasp:
        raise UserError(f"--backend {backend}: its grasp rule is {rule!r} but the policies train on --grasp {grasp} "
                        f"demonstrations; use --backend {backend_name(grasp)} or --grasp {rule}")
    return backend


Variant = Literal["none", "special16", "special_full", "anchored_full", "vision", "vision_shuffled"]


def main(preset: Literal["paper", "cpu", "smoke"] = "cpu", seeds: tuple[int, ...] = (0, 1, 2),
         variants: tuple[Variant, ...] = VARIANTS,
         data: str | None = None, out: str = "runs/rq3", jobs: int = 2, trials: int = 10,
         suites: tuple[str, ...] | None = None, conditions: tuple[str, ...] | None = None,
         grasp: Literal["strict", "centring"] = "strict", backend: str | None = None, eval_seed: int = 0,
         videos: int = 0, device: str = "cpu",
         precision: Literal["fp32", "bf16"] = "fp32", diagnostics: bool = True, status: bool = False) -> dict:
    """RQ3: train the six policy variants per seed, evaluate them closed loop, write Table 1, Table D.1
    and Figure D.2; with --diagnostics also Table D.3 (credit), Table D.4 (layer probes) and the association.

    Args:
        preset: policy preset: paper (GPU), cpu (about an hour per run on one core), smoke (seconds).
        seeds: training seeds; each trains every variant.
        variants: policy interfaces (default: all six of Appendix D.1).
        data: LIBERO-layout HDF5 file or folder; default: the generated tabletop demonstrations.
        out: the study's output folder (runs, evaluations, logs, tables, figures); rerun to resume.
        jobs: runs trained (then evaluated) at a time, as one-thread local processes; 1: all here.
        trials: episodes per task in every evaluation cell (the paper: 10).
        suites: evaluated suites (default: the backend's four).
        conditions: evaluated conditions (default: none and the five LIBERO-PRO families).
        grasp: the tabletop world's grasp rule of the generated demonstrations, the probe bank and the
            evaluation: strict (the scenes' default) or centring (fingers centre an off-centre body, as
            LIBERO's simulated gripper does; `docs/results/policy_precision`).
        backend: environment backend of the evaluation (default: the tabletop of `grasp`; libero when
            installed).
        eval_seed: evaluation seed: the same paired episodes for every variant and training seed.
        videos: rollout GIFs per evaluation cell.
        device: where the evaluated policies run (cpu, cuda).
        precision: policy inference of the evaluations: fp32, or bf16 autocast (faster on CPUs with
            bf16 matrix units, far slower without them; part of each evaluation's identity, so switching
            re-evaluates).
        diagnostics: credit through the VLA, layer probes and the association for every run
            (`studies.rq3_audit`; cached per run); --no-diagnostics leaves them out.
        status: only print where every planned run stands (training step, evaluation episodes, cached
            diagnostics) and return; nothing trains, evaluates or is written.
    """
    from predroute.provenance import git_commit
    from predroute.studies import rq3_audit

    check_args(preset, seeds, variants, jobs)
    backend = study_backend(backend, grasp)
    start = time.perf_counter()
    root = Path(out)
    planned = {(v, s): (root / "runs" / run_name(v, s), run_config(preset, v, s, data, grasp))
               for s in seeds for v in variants}
    if status:
        rows = study_status(planned, root, preset, trials, suites, conditions, backend, eval_seed, videos, device,
                            precision)
        print(status_table(root, rows))
        return {"status": rows}
    check_run_configs(planned)
    trained = train_runs(planned, root, jobs)
    evals, evaluated = evaluate_runs(planned, root, jobs, trials, suites, conditions, backend, eval_seed, videos, device,
                                     precision)
    audit, audited = rq3_audit.audit_runs(planned, root, preset, jobs) if diagnostics else (None, [])
    first_cfg = next(iter(planned.values()))[1]
    offsets = index_offsets(first_cfg.model, training_instructions(first_cfg))
    results = {
        "study": dict(preset=preset, seeds=list(seeds), variants=list(variants), data=data, trials=trials,
                      grasp=grasp, backend=backend, eval_seed=eval_seed, precision=precision, jobs=jobs, commit=git_commit(),
                      wall_s=None, trained_now=trained, evaluated_now=evaluated, audited_now=audited),
        "train_config": {run_name(*k): asdict(cfg) for k, (_, cfg) in planned.items()},
        "eval_config": {run_name(*k): asdict(e["cfg"]) for k, e in evals.items()},
        "runs": {run_name(*k): {"variant": k[0], "seed": k[1], "run": str(planned[k][0]), "eval": str(e["root"]),
                                **{f: e["results"].get(f) for f in ("episodes", "success", "table_1", "timing")}}
                 for k, e in evals.items()},
        "table_1": table_1_columns(evals, variants, seeds),
        "offsets": offsets,
    }
    if audit is None:
        drop_stale_audit(root)
    else:
        results["diagnostics"] = rq3_audit.write_audit(root, audit, variants, seeds, LABELS,
                                                       rq3_audit.position_success(evals), first_cfg.model.depth)
    results["study"]["wall_s"] = time.perf_counter() - start
    write_outputs(root, results, evals, variants, seeds)
    print(f"RQ3 study written to {root}\n\n" + (root / "table_1.md").read_text())
    return results


AUDIT_OUTPUTS = ("table_d3.md", "table_d4.md", "table_d5.md", "association.png")


def drop_stale_audit(root: Path) -> None:
    """Under --no-diagnostics, remove the audit outputs of an earlier run of this study folder: they
    would sit beside a results.json without diagnostics. The per-run diagnostics cache stays, so a run
    with diagnostics rewrites them without recomputing."""
    stale = [name for name in AUDIT_OUTPUTS if (root / name).exists()]
    for name in stale:
        (root / name).unlink()
    if stale:
        print(f"--no-diagnostics: removed the earlier {', '.join(stale)} from {root} (rerun with diagnostics "
              "to write them again from the cached per-run diagnostics)")


def check_args(preset: str, seeds, variants, jobs: int) -> None:
    from predroute.studies.rq1 import check_study_args

    check_study_args(preset, seeds)
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown or not variants:
        raise UserError(f"--variants {' '.join(variants)}: expected some of {', '.join(VARIANTS)}")
    if len(set(variants)) != len(variants):
        raise UserError(f"--variants {' '.join(variants)}: a variant is repeated")
    if jobs < 1:
        raise UserError(f"--jobs {jobs}: expected a positive integer")


# ----------------------------------------------------------------------------- training and evaluation


def check_run_configs(planned: dict) -> None:
    """Every planned run folder that exists was started with the config planned for it (another
    --grasp, --data or preset in the same --out is refused here, before any run trains)."""
    from predroute.train.loop import check_config

    for run_dir, cfg in planned.values():
        check_config(run_dir, cfg)  # a folder with no config.json yet has nothing to differ from


def _logged(log: str, fn, *args):
    """fn(*args) with this process's output appended to `log` (each run's OUT/logs/<run>.log)."""
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a", buffering=1) as f, contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
        return fn(*args)


def _train_run(cfg, run_dir: str, log: str) -> str:
    from predroute.train.loop import train

    return str(_logged(log, train, cfg, run_dir))


def train_runs(planned: dict, root: Path, jobs: int) -> list[str]:
    """Train every planned (variant, seed) -> (run_dir, cfg) that has no finished run of its config
    (the loop resumes a killed one from its newest checkpoint); returns the names trained now."""
    from predroute.policies.data import policy_data_paths
    from predroute.studies.workers import run_tasks
    from predroute.train.loop import is_finished_run_of

    todo = {k: v for k, v in planned.items() if not is_finished_run_of(*v)}
    print(f"RQ3: {len(planned) - len(todo)}/{len(planned)} runs already trained; training {len(todo)}, "
          f"{jobs} at a time; logs: {root / 'logs'}/<run>.log", flush=True)
    if todo:
        for path in {str(p) for _, cfg in todo.values() for p in policy_data_paths(cfg)}:  # cached before workers
            print(f"data: {path}", flush=True)
        run_tasks(_train_run, {k: (cfg, str(d), str(root / "logs" / f"{run_name(*k)}.log"))
                               for k, (d, cfg) in todo.items()}, jobs, label="runs trained", name=lambda k: run_name(*k))
    return [run_name(*k) for k in todo]


def _evaluate_run(cfg, eval_root: str, log: str) -> dict:
    from predroute.eval.evaluate import evaluate

    return _logged(log, evaluate, cfg, Path(eval_root), 1)


def finished_evaluation(cfg, eval_root: Path) -> dict | None:
    """The results.json of a finished evaluation of `cfg` in eval_root (same config, no episode left), else None."""
    import json

    from predroute.eval.evaluate import plan
    from predroute.io import json_safe

    path = eval_root / "results.json"
    if not path.is_file():
        return None
    results = json.loads(path.read_text())
    if results.get("config") != json_safe(asdict(cfg)) or plan(cfg, eval_root):
        return None
    return results


def eval_config(run_dir: Path, trials: int, suites, conditions, backend: str, eval_seed: int, videos: int,
                device: str, precision: str):
    """The EvalConfig of one run's evaluation in this study (`evaluate_runs` and `study_status` alike)."""
    from predroute.eval.evaluate import make_config

    return make_config(str(run_dir), None, suites, conditions, trials, eval_seed, None, backend, 0, videos, device,
                       precision)


def evaluate_runs(planned: dict, root: Path, jobs: int, trials: int, suites, conditions, backend: str,
                  eval_seed: int, videos: int, device: str, precision: str = "fp32") -> tuple[dict, list[str]]:
    """({(variant, seed): {"cfg", "root", "results"}}, names evaluated now): every run's evaluation,
    read where finished, else run (or resumed through its records) `jobs` at a time."""
    from predroute.studies.workers import run_tasks

    evals, todo = {}, {}
    for key, (run_dir, _) in planned.items():
        cfg = eval_config(run_dir, trials, suites, conditions, backend, eval_seed, videos, device, precision)
        eval_root = root / "eval" / run_name(*key)
        evals[key] = {"cfg": cfg, "root": eval_root, "results": finished_evaluation(cfg, eval_root)}
        if evals[key]["results"] is None:
            todo[key] = (cfg, str(eval_root), str(root / "logs" / f"{run_name(*key)}.log"))
    print(f"RQ3: {len(planned) - len(todo)}/{len(planned)} evaluations already done; evaluating {len(todo)}, "
          f"{jobs} at a time", flush=True)
    if todo:
        done = run_tasks(_evaluate_run, todo, jobs, label="evaluations done", name=lambda k: run_name(*k))
        for key, results in done.items():
            evals[key]["results"] = results
    return evals, [run_name(*k) for k in todo]


def study_status(planned: dict, root: Path, preset: str, trials: int, suites, conditions, backend: str,
                 eval_seed: int, videos: int, device: str, precision: str) -> dict:
    """{run name: {"training", "step", "steps", "episodes", "episodes_done", "evaluated", "diagnosed"}}: where
    each planned run stands, read from its folders (the newest checkpoint, the evaluation records, the
    diagnostics cache) without training or writing anything."""
    from predroute.eval.evaluate import plan
    from predroute.studies import rq3_audit
    from predroute.train.checkpoint import checkpoint_step, list_checkpoints
    from predroute.train.loop import config_differences, is_finished_run_of

    scale = rq3_audit.SCALES[preset]
    audit_key = rq3_audit.audit_key(scale, next(iter(planned.values()))[1].grasp)
    rows = {}
    for key, (run_dir, cfg) in planned.items():
        name = run_name(*key)
        checkpoints = list_checkpoints(run_dir)
        step = cfg.steps if is_finished_run_of(run_dir, cfg) else checkpoint_step(checkpoints[-1]) if checkpoints else 0
        differ = config_differences(run_dir, cfg)
        training = ("another config: " + ", ".join(differ) if differ else "finished" if step == cfg.steps
                    else f"checkpoint {step}/{cfg.steps}" if step else "not started")
        row = {"training": training, "step": step, "steps": cfg.steps, "episodes": None, "episodes_done": 0,
               "evaluated": False, "diagnosed": False}
        if training == "finished":
            ecfg = eval_config(run_dir, trials, suites, conditions, backend, eval_seed, videos, device, precision)
            eval_root = root / "eval" / name
            left = sum(len(v) for v in plan(ecfg, eval_root).values())
            row["episodes"] = _episodes(ecfg)
            row["episodes_done"] = row["episodes"] - left
            row["evaluated"] = finished_evaluation(ecfg, eval_root) is not None
            row["diagnosed"] = rq3_audit.read_cached(root / "diagnostics" / f"{name}.json", audit_key) is not None
        rows[name] = row
    return rows


def _episodes(ecfg) -> int:
    from predroute.eval.protocol import load_backend

    backend = load_backend(ecfg.backend)
    return sum(backend.n_tasks(suite) for suite in ecfg.suites) * len(ecfg.conditions) * ecfg.trials


def status_table(root: Path, rows: dict) -> str:
    """`study_status` as a Markdown table, with a count of what is left."""
    lines = [f"RQ3 study in {root}:", "", "| run | training | evaluation | diagnostics |", "|---|---|---|---|"]
    for name, r in rows.items():
        evaluation = ("--" if r["episodes"] is None else "finished" if r["evaluated"]
                      else f"{r['episodes_done']}/{r['episodes']} episodes")
        lines.append(f"| {name} | {r['training']} | {evaluation} | {'cached' if r['diagnosed'] else '--'} |")
    n, trained = len(rows), sum(r["training"] == "finished" for r in rows.values())
    evaluated, diagnosed = (sum(r[field] for r in rows.values()) for field in ("evaluated", "diagnosed"))
    lines += ["", f"{trained}/{n} trained, {evaluated}/{n} evaluated, {diagnosed}/{n} diagnosed"]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- tables and figures


def table_1_columns(evals: dict, variants, seeds) -> dict:
    """{variant: {column: seed_cell}} of Table 1 over the training seeds (`tables.seed_columns` of each
    seed's `aggregate_suites` columns)."""
    from predroute.eval import tables

    return {v: tables.seed_columns([evals[v, s]["results"]["table_1"] for s in seeds]) for v in variants}


def write_outputs(root: Path, results: dict, evals: dict, variants, seeds) -> None:
    from predroute.eval import tables

    cfg = next(iter(evals.values()))["cfg"]
    note = (f"Success (%) over {len(seeds)} training seed(s) ({', '.join(map(str, seeds))}), "
            f"{results['study']['preset']} preset: LIBERO mean, Position and PRO mean are mean ± sample std over "
            f"seeds, the other columns seed means; retention a fraction. {cfg.trials} trial(s) per task, evaluation "
            f"seed {cfg.seed}, backend {cfg.backend}; episode limits (steps): "
            + ", ".join(f"{s} {n}" for s, n in cfg.limits.items()) + ". Each run's 95% episode-bootstrap intervals "
            "are in eval/<run>/table_1.md.")
    rows = {LABELS[v]: results["table_1"][v] for v in variants}
    paper = ["", "**Paper** (Table 1, pi0.5 on LIBERO / LIBERO-PRO, three seeds, M = N = 256):", "",
             "| Variant | LIBERO mean | Lang. | Position | Object | Task | Env. | PRO mean | Ret. |",
             "|---|" + "---:|" * 8] + [f"| {LABELS[v]} | " + " | ".join(PAPER_T1[v]) + " |" for v in variants]
    atomic_text(root / "table_1.md", tables.seed_rows_1(f"RQ3, {len(seeds)} seeds", rows, note) + "\n".join(paper) + "\n")
    blocks = {LABELS[v]: [evals[v, s]["results"]["success"] for s in seeds] for v in variants}
    atomic_text(root / "table_d1.md", tables.seed_blocks_d1(f"RQ3, {len(seeds)} seeds", blocks, cfg.conditions, note))
    atomic_json(root / "results.json", results, indent=1)
    plot_summary(results, evals, variants, seeds, cfg.conditions, root / "summary.png")
    plot_anchored_index(results["offsets"], root / "anchored_index.png")


def condition_means(success: dict, conditions) -> list[float]:
    """Per condition, the mean over suites of one evaluation's per-cell success % (Table 1's columns)."""
    return [float(np.mean([cells[c] for cells in success.values()])) for c in conditions]


def plot_summary(results: dict, evals: dict, variants, seeds, conditions, path: Path) -> None:
    """summary.png: success per condition (groups) and variant (bars: seed means), one dot per seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from predroute.eval.tables import D1_LABELS

    width = 0.8 / len(variants)
    fig, ax = plt.subplots(figsize=(max(8.0, 1.6 + 1.3 * len(conditions)), 3.8))
    for i, v in enumerate(variants):
        per_seed = np.array([condition_means(evals[v, s]["results"]["success"], conditions) for s in seeds])  # (S, C)
        x = np.arange(len(conditions)) + (i - (len(variants) - 1) / 2) * width
        bars = ax.bar(x, per_seed.mean(0), width, alpha=0.55, label=LABELS[v])
        for row in per_seed:
            ax.plot(x, row, ".", color=bars.patches[0].get_facecolor(), ms=5, alpha=1.0, mec="k", mew=0.4)
    ax.set_xticks(np.arange(len(conditions)), [D1_LABELS.get(c, c) for c in conditions])
    ax.set_ylim(0, 118)
    ax.set_yticks(range(0, 101, 20))
    ax.set_ylabel("success (%), mean over suites")
    study = results["study"]
    ax.set_title(f"RQ3 ({study['preset']} preset, {len(seeds)} seed(s), {study['trials']} trial(s) per task): "
                 "bars = seed means, dots = seeds", fontsize=9)
    ax.legend(fontsize=7, ncol=3, loc="upper center", frameon=False)
    fig.tight_layout()
    save_figure(fig, path)


# ----------------------------------------------------------------------------- Figure D.2


def training_instructions(cfg) -> list[str]:
    """The distinct instructions of the demonstrations a policy config trains on, in file order."""
    from predroute.data.hdf5 import describe
    from predroute.policies.data import policy_data_paths

    return list(dict.fromkeys(info.instruction for path in policy_data_paths(cfg) for info in describe(path)))


def index_offsets(model_cfg, instructions: list[str]) -> dict:
    """Figure D.2's data (Appendix D.1): per instruction, its valid language tokens and the RoPE offset
    between special token k and main-camera patch k under native (special_full) and anchored
    (anchored_full) indexing, read from the policy's own index construction (`VLAPolicy.embed_prefix`
    then `VLAPolicy.positions`, which call `interfaces.special_positions`) on the run's tokenizer.

    Returns {"instructions", "n_lang": (B,), "native": (B,) and "anchored": (B,) offsets (the same for
    every k, else a UserError), "n_visual"}."""
    import torch

    from predroute.policies.model import build_policy
    from predroute.policies.tokenizer import WordTokenizer

    tokenizer = WordTokenizer.fit(instructions, model_cfg.max_lang, model_cfg.vocab_size)  # as `setup_policy`
    tokens = torch.from_numpy(tokenizer.encode(instructions))
    b, s = len(instructions), model_cfg.image_size
    image = torch.zeros(b, 3, s, s)
    out = {"instructions": instructions, "n_lang": (tokens != 0).sum(1).tolist()}
    for scheme, variant in (("native", "special_full"), ("anchored", "anchored_full")):
        model = build_policy(dataclasses.replace(model_cfg, interface=variant), seed=0).eval()
        with torch.no_grad():
            _, valid, _, n_visual = model.embed_prefix(image, tokens, torch.zeros(b, model_cfg.state_dim),
                                                       image if model_cfg.wrist else None)
            prefix, special, _ = model.positions(valid, n_visual)
        offsets = special - prefix[:, :model_cfg.num_patches]  # (B, N): special token k minus main patch k
        if not torch.equal(offsets, offsets[:, :1].expand_as(offsets)):
            raise UserError(f"{variant}: special token k's offset to patch k differs across k")
        out[scheme], out["n_visual"] = offsets[:, 0].tolist(), int(n_visual)
    return out


def plot_anchored_index(offsets: dict, path: Path) -> None:
    """Figure D.2: (a) the special-token-to-patch offset against instruction length, native and anchored;
    (b) the offsets the training instructions induce (instructions per offset)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_lang, native, anchored = (np.array(offsets[k]) for k in ("n_lang", "native", "anchored"))
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.2))
    for values, label, style in ((native, "native (cumulative)", "o-"), (anchored, "anchored (D + k)", "s-")):
        order = np.argsort(n_lang, kind="stable")
        a.plot(n_lang[order], values[order], style, ms=4, label=label)
    a.xaxis.get_major_locator().set_params(integer=True)
    a.set_xlabel("valid language tokens of the instruction")
    a.set_ylabel("RoPE index: special k - patch k")
    a.set_title("offset against instruction length", fontsize=9)
    a.legend(fontsize=8, frameon=False)
    lo, hi = min(native.min(), anchored.min()), max(native.max(), anchored.max())
    bins = np.arange(lo, hi + 2) - 0.5
    b.hist(native, bins, alpha=0.6, label="native")
    b.hist(anchored, bins, alpha=0.6, label="anchored")
    b.set_xlabel("offset special k - patch k")
    b.set_ylabel("training instructions")
    b.set_title(f"offsets induced by the {len(native)} training instructions (D = {offsets['n_visual']})", fontsize=9)
    b.legend(fontsize=8, frameon=False)
    fig.tight_layout()
    save_figure(fig, path)
