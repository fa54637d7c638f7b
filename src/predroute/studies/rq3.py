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

`--finished-only` writes the tables over the finished runs only, each variant over its finished seeds (once every
planned run is finished, the same tables as the plain command).
`--export DIR` copies the weightless part (every finished run's config, metrics, log, evaluation and
diagnostics; the tables and figures) into DIR. Copied back into an --out, those runs are read, not
retrained: a study of many runs can then outlive the machine it ran on, one committed export at a time.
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
         precision: Literal["fp32", "bf16", "int8"] = "fp32", diagnostics: bool = True, status: bool = False,
         export: str | None = None, finished_only: bool = False) -> dict:
    """RQ3: train the six policy variants per seed, evaluate them closed loop, write Table 1, Table D.1
    and Figure D.2; with --diagnostics also Table D.3 (credit), Table D.4 (layer probes) and the association.

    Args:
        preset: policy preset: paper (GPU), cpu (about an hour per run on one core), smoke (seconds).
        seeds: training seeds; each trains every variant.
        variants: policy interfaces (default: all six of Appendix D.1).
        data: LIBERO-layout HDF5 file or folder; default: the generated tabletop demonstrations.
        out: the study's output folder (runs, evaluations, logs, tables, figures); rerun to resume.
        jobs: runs whose pipelines (train, evaluate, diagnose) go at a time, as one-thread local
            processes; 1: all here.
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
        precision: policy inference of the evaluations: fp32, bf16 autocast (faster on CPUs with
            bf16 matrix units, far slower without them) or int8 (CPU; faster with VNNI); part of each
            evaluation's identity, so switching re-evaluates.
        diagnostics: credit through the VLA, layer probes and the association for every run
            (`studies.rq3_audit`; cached per run); --no-diagnostics leaves them out.
        status: only print where every planned run stands (training step, evaluation episodes, cached
            diagnostics) and return; nothing trains, evaluates or is written.
        export: only copy the study's weightless record into this folder and return: every finished run's
            config, metrics, log, evaluation (records, results) and diagnostics, and the study's tables
            and figures; no checkpoints, weights or probe bank. Copied back into an --out, its runs are
            read, not retrained (the way a study outlives a machine whose disk does not persist).
        finished_only: train and evaluate nothing; write the tables and figures over the planned runs that
            are finished (trained or kept, evaluated, and diagnosed unless --no-diagnostics), each variant
            over the seeds it has finished (the notes say which): a study's tables midway through its runs.
            With every planned run finished, the tables are the plain command's, byte for byte.
    """
    from predroute.provenance import git_commit
    from predroute.studies import rq3_audit
    from predroute.train.loop import config_differences

    check_args(preset, seeds, variants, jobs)
    if sum(map(bool, (status, export, finished_only))) > 1:
        raise UserError("--status / --export / --finished-only: give one of them")
    backend = study_backend(backend, grasp)
    start = time.perf_counter()
    root = Path(out)
    planned = {(v, s): (root / "runs" / run_name(v, s), run_config(preset, v, s, data, grasp))
               for s in seeds for v in variants}
    if not (status or export):
        check_run_configs(planned)
    ecfgs = {k: eval_config(run_dir, cfg, trials, suites, conditions, backend, eval_seed, videos, device, precision)
             for k, (run_dir, cfg) in planned.items() if not config_differences(run_dir, cfg)}  # all, once checked
    diagnostics_key = rq3_audit.audit_key(rq3_audit.SCALES[preset], grasp)  # status shows caches either way
    audit_key = diagnostics_key if diagnostics else None
    if status:
        rows = study_status(planned, root, ecfgs, diagnostics_key, diagnostics)
        print(status_table(root, rows))
        return {"status": rows}
    if export:
        names = export_study(root, ecfgs, audit_key, Path(export))
        print(f"RQ3: exported {len(names)}/{len(planned)} finished runs ({', '.join(names) or 'none'}) and the "
              f"study's tables to {export}, without weights or checkpoints")
        return {"exported": names}
    if finished_only:
        finished = finished_runs(planned, root, ecfgs, audit_key)
        if len(finished) < len(planned):  # midway: each variant over the seeds it has finished
            planned = finished
            variants = [v for v in variants if any(key[0] == v for key in planned)]
            seeds = {v: [s for s in seeds if (v, s) in planned] for v in variants}
        # else every planned run is finished: the tables are the whole study's, as the plain command writes them
        trained, evaluated, audited = [], [], []
    else:
        trained, evaluated, audited = run_pipelines(planned, root, ecfgs, rq3_audit.SCALES[preset], audit_key, jobs)
    evals = {k: {"cfg": ecfgs[k], "root": root / "eval" / run_name(*k),
                 "results": finished_evaluation(ecfgs[k], root / "eval" / run_name(*k))} for k in planned}
    audit = None if audit_key is None else {
        k: rq3_audit.read_cached(root / "diagnostics" / f"{run_name(*k)}.json", audit_key) for k in planned}
    first_cfg = next(iter(planned.values()))[1]
    offsets = index_offsets(first_cfg.model, training_instructions(first_cfg))
    results = {
        "study": dict(preset=preset, seeds=seeds if isinstance(seeds, dict) else list(seeds),
                      variants=list(variants), data=data, trials=trials,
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


def _pipeline(cfg, run_dir: str, ecfg, eval_root: str, log: str, train: bool, evaluate: bool,
              audit: tuple | None) -> None:
    """One run's remaining work in one worker: train (resuming from its newest checkpoint), then evaluate
    (resuming through its records), then diagnose (`rq3_audit.audit_run(*audit)`), each where asked."""
    from predroute.studies.rq3_audit import audit_run
    from predroute.train.loop import train as train_loop

    if train:
        _logged(log, train_loop, cfg, run_dir)
    if evaluate:
        _evaluate_run(ecfg, eval_root, log)
    if audit is not None:
        _logged(log, audit_run, *audit)


def run_pipelines(planned: dict, root: Path, ecfgs: dict, scale, audit_key: dict | None,
                  jobs: int) -> tuple[list[str], list[str], list[str]]:
    """(names trained, evaluated, diagnosed now): each planned (variant, seed) -> (run_dir, cfg) gets its
    remaining work as one task, `jobs` runs at a time: training unless a finished run of its config is
    there (or its results are kept without weights, `kept_runs`), evaluation unless finished (`ecfgs[key]`),
    and diagnostics unless cached (`audit_key` None: none). A run is evaluated and diagnosed as soon as it
    is trained, so no core waits on another run's training and each finished run can be exported at once."""
    from predroute.policies.data import policy_data_paths
    from predroute.studies import rq3_audit
    from predroute.studies.workers import run_tasks

    need, kept = study_needs(planned, root, ecfgs, audit_key)
    n = len(planned)
    left = [n - sum(flags[i] for flags in need.values()) for i in range(3)]
    todo = [k for k, flags in need.items() if any(flags)]
    print(f"RQ3: {left[0]}/{n} runs trained" + (f" ({len(kept)} kept without weights)" if kept else "")
          + f", {left[1]}/{n} evaluated" + (f", {left[2]}/{n} diagnosed" if audit_key is not None else "")
          + f"; {len(todo)} run(s) to go, {jobs} at a time; logs: {root / 'logs'}/<run>.log", flush=True)
    if not todo:
        return [], [], []
    for path in sorted({str(p) for k in todo if need[k][0] for p in policy_data_paths(planned[k][1])}):
        print(f"data: {path}", flush=True)  # generated and cached before the workers start
    bank = None
    if any(need[k][2] for k in todo):  # one probe bank for every run, built before the workers start
        bank = rq3_audit.ensure_bank(root, next(iter(planned.values()))[1], scale)
    tasks = {}
    for key in todo:
        (run_dir, cfg), name = planned[key], run_name(*key)
        train, evaluate, audit = need[key]
        tasks[key] = (cfg, str(run_dir), ecfgs[key], str(root / "eval" / name), str(root / "logs" / f"{name}.log"),
                      train, evaluate, (str(run_dir), key[0], str(bank), scale,
                                        str(root / "diagnostics" / f"{name}.json"), audit_key) if audit else None)
    run_tasks(_pipeline, tasks, jobs, label="runs done", name=lambda k: run_name(*k))
    return [[run_name(*k) for k in todo if need[k][i]] for i in range(3)]


def study_needs(planned: dict, root: Path, ecfgs: dict, audit_key: dict | None) -> tuple[dict, set]:
    """({(variant, seed): (train, evaluate, diagnose)}, kept): what each planned run still needs, from
    its products (`study_products`; diagnostics only with an `audit_key`), and the runs kept without
    weights (`kept_runs`), which need no training."""
    from predroute.train.loop import is_finished_run_of

    products = study_products(planned, root, ecfgs, audit_key)
    kept = kept_runs(planned, products)
    need = {key: (key not in kept and not is_finished_run_of(run_dir, cfg), not products[key][0], not products[key][1])
            for key, (run_dir, cfg) in planned.items()}
    return need, kept


def finished_runs(planned: dict, root: Path, ecfgs: dict, audit_key: dict | None) -> dict:
    """The planned runs that need nothing more (`study_needs`: trained or kept without weights, evaluation
    finished, diagnostics cached unless `audit_key` is None), for --finished-only; a UserError if none is."""
    need, _ = study_needs(planned, root, ecfgs, audit_key)
    done = {key: planned[key] for key, flags in need.items() if not any(flags)}
    if not done:
        raise UserError(f"{root}: --finished-only found no finished run among the {len(planned)} planned "
                        "(trained, evaluated and diagnosed); `--status` shows where each stands")
    return done


def kept_runs(planned: dict, products: dict) -> set:
    """The planned runs whose results outlive their weights: a run folder of the planned config without
    final weights (an `--export`ed study copied back) whose products (`study_products`: evaluation
    finished, diagnostics cached or not wanted) are all there. They are read, not retrained; a run
    missing any of it trains again (deterministically, so to the same weights)."""
    from predroute.train.checkpoint import final_weights
    from predroute.train.loop import CONFIG, config_differences

    return {key for key, (run_dir, cfg) in planned.items()
            if all(products[key]) and not final_weights(run_dir).is_file() and (run_dir / CONFIG).is_file()
            and not config_differences(run_dir, cfg)}


def study_products(planned: dict, root: Path, ecfgs: dict, audit_key: dict | None) -> dict:
    """{(variant, seed): (evaluated, diagnosed)} for every planned run (`run_products`), read once per call
    and passed on to `kept_runs`."""
    return {key: run_products(root, run_name(*key), ecfgs[key], audit_key) for key in planned}


def run_products(root: Path, name: str, ecfg, audit_key: dict | None) -> tuple[bool, bool]:
    """(evaluated, diagnosed): whether run `name`'s evaluation of `ecfg` is finished in the study folder
    `root`, and whether its diagnostics of `audit_key` are cached there (True when diagnostics are off,
    `audit_key` None: nothing is wanted). `study_products` and `export_study` ask this."""
    from predroute.studies.rq3_audit import read_cached

    evaluated = finished_evaluation(ecfg, root / "eval" / name) is not None
    diagnosed = audit_key is None or read_cached(root / "diagnostics" / f"{name}.json", audit_key) is not None
    return evaluated, diagnosed


def _evaluate_run(cfg, eval_root: str, log: str) -> dict:
    from predroute.eval.evaluate import evaluate

    return _logged(log, evaluate, cfg, Path(eval_root), 1)


def finished_evaluation(cfg, eval_root: Path) -> dict | None:
    """The results.json of a finished evaluation of `cfg` in eval_root (same config, no episode left), else
    None. The policy is compared by its run folder's name, so a study folder that moved (copied back
    from an `--export`) reads its evaluations."""
    import json

    from predroute.eval.evaluate import plan
    from predroute.io import json_safe

    path = eval_root / "results.json"
    if not path.is_file():
        return None
    results = json.loads(path.read_text())
    stored, wanted = dict(results.get("config") or {}), json_safe(asdict(cfg))
    same_run = Path(str(stored.pop("policy", ""))).name == Path(wanted.pop("policy")).name
    if not same_run or stored != wanted or plan(cfg, eval_root):
        return None
    return results


def eval_config(run_dir: Path, cfg, trials: int, suites, conditions, backend: str, eval_seed: int, videos: int,
                device: str, precision: str):
    """The EvalConfig of one run's evaluation in this study (`run_pipelines`, `kept_runs` and `study_status`
    alike), from the run's training config `cfg`: its cameras are known without loading its weights."""
    from predroute.eval.evaluate import make_config

    return make_config(str(run_dir), None, suites, conditions, trials, eval_seed, None, backend, 0, videos, device,
                       precision, needs=(cfg.model.image_size, cfg.model.wrist))


KEPT = "finished (weights not kept)"  # study_status's training state of a kept run (`kept_runs`)


def study_status(planned: dict, root: Path, ecfgs: dict, audit_key: dict, diagnostics: bool = True) -> dict:
    """{run name: {"training", "step", "steps", "episodes", "episodes_done", "evaluated", "diagnosed"}}: where
    each planned run stands, read from its folders (the newest checkpoint, the evaluation records, the
    diagnostics cache) without training or writing anything."""
    from predroute.eval.evaluate import plan, wanted
    from predroute.train.checkpoint import checkpoint_step, list_checkpoints
    from predroute.train.loop import config_differences, is_finished_run_of

    products = study_products(planned, root, ecfgs, audit_key)
    kept = kept_runs(planned, {k: (e, d or not diagnostics) for k, (e, d) in products.items()})
    rows = {}
    for key, (run_dir, cfg) in planned.items():
        name = run_name(*key)
        checkpoints = list_checkpoints(run_dir)
        finished = is_finished_run_of(run_dir, cfg) or key in kept
        step = cfg.steps if finished else checkpoint_step(checkpoints[-1]) if checkpoints else 0
        differ = config_differences(run_dir, cfg)
        training = ("another config: " + ", ".join(differ) if differ else KEPT if key in kept
                    else "finished" if step == cfg.steps else f"checkpoint {step}/{cfg.steps}" if step else "not started")
        row = {"training": training, "step": step, "steps": cfg.steps, "episodes": None, "episodes_done": 0,
               "evaluated": False, "diagnosed": False}
        if finished:
            ecfg, eval_root = ecfgs[key], root / "eval" / name
            row["evaluated"], row["diagnosed"] = products[key]
            left = 0 if row["evaluated"] else sum(len(v) for v in plan(ecfg, eval_root).values())
            row["episodes"] = sum(len(v) for v in wanted(ecfg).values())
            row["episodes_done"] = row["episodes"] - left
        rows[name] = row
    return rows


STUDY_OUTPUTS = ("table_1.md", "table_d1.md", "results.json", "summary.png", "anchored_index.png")
EXPORT_MARK = "export.json"  # written into every export folder; an existing folder without it is not replaced


def export_study(root: Path, ecfgs: dict, audit_key: dict | None, dest: Path) -> list[str]:
    """Copy the study's weightless record into `dest` (replaced whole, through a temporary sibling).

    For every planned run (`ecfgs`: {(variant, seed): its EvalConfig}) whose evaluation is finished (and,
    when `audit_key` is given, whose diagnostics are cached; `run_products`): its run folder without
    checkpoints, final weights or its training lock, its evaluation folder, its diagnostics and its log.
    Then the study's tables, figures and results.json, as last written. Returns the exported run names."""
    import json
    import shutil

    from predroute.provenance import git_commit
    from predroute.train.checkpoint import CHECKPOINTS, FINAL
    from predroute.train.runlock import LOCK

    dest, root = Path(dest), Path(root)
    if dest.resolve() == root.resolve() or root.resolve() in dest.resolve().parents:
        raise UserError(f"--export {dest}: expected a folder outside the study folder {root}")
    if dest.exists() and (not dest.is_dir() or (any(dest.iterdir()) and not (dest / EXPORT_MARK).is_file())):
        raise UserError(f"--export {dest}: exists and is not an earlier export (no {EXPORT_MARK}); "
                        "choose a new or empty folder")
    names = [run_name(*key) for key in ecfgs  # the planned runs of the planned config
             if all(run_products(root, run_name(*key), ecfgs[key], audit_key))]
    tmp = dest.with_name(f".{dest.name}.export-tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name in names:
        top = root / "runs" / name  # its checkpoints/ and final/ (the weights) stay behind
        shutil.copytree(top, tmp / "runs" / name, ignore=lambda d, files, top=top: [
            f for f in files if Path(d) == top and f in (CHECKPOINTS, FINAL, LOCK)])
        shutil.copytree(root / "eval" / name, tmp / "eval" / name)
        for path in (root / "diagnostics" / f"{name}.json", root / "logs" / f"{name}.log"):
            if path.is_file():
                (tmp / path.parent.name).mkdir(exist_ok=True)
                shutil.copy2(path, tmp / path.parent.name / path.name)
    for name in (*STUDY_OUTPUTS, *AUDIT_OUTPUTS):
        if (root / name).is_file():
            shutil.copy2(root / name, tmp / name)
    (tmp / EXPORT_MARK).write_text(json.dumps({"commit": git_commit(), "from": str(root), "runs": names}, indent=1) + "\n")
    old = dest.with_name(f".{dest.name}.export-old")
    shutil.rmtree(old, ignore_errors=True)
    if dest.exists():
        dest.rename(old)
    tmp.rename(dest)
    shutil.rmtree(old, ignore_errors=True)
    return names


def status_table(root: Path, rows: dict) -> str:
    """`study_status` as a Markdown table, with a count of what is left."""
    lines = [f"RQ3 study in {root}:", "", "| run | training | evaluation | diagnostics |", "|---|---|---|---|"]
    for name, r in rows.items():
        evaluation = ("--" if r["episodes"] is None else "finished" if r["evaluated"]
                      else f"{r['episodes_done']}/{r['episodes']} episodes")
        lines.append(f"| {name} | {r['training']} | {evaluation} | {'cached' if r['diagnosed'] else '--'} |")
    n, trained = len(rows), sum(r["training"] in ("finished", KEPT) for r in rows.values())
    evaluated, diagnosed = (sum(r[field] for r in rows.values()) for field in ("evaluated", "diagnosed"))
    lines += ["", f"{trained}/{n} trained, {evaluated}/{n} evaluated, {diagnosed}/{n} diagnosed"]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- tables and figures


def table_1_columns(evals: dict, variants, seeds) -> dict:
    """{variant: {column: seed_cell}} of Table 1 over the training seeds (`tables.seed_columns` of each
    seed's `aggregate_suites` columns); `seeds` one sequence, or {variant: seeds} (`rq3_audit.seeds_of`)."""
    from predroute.eval import tables
    from predroute.studies.rq3_audit import seeds_of

    return {v: tables.seed_columns([evals[v, s]["results"]["table_1"] for s in seeds_of(seeds, v)]) for v in variants}


def write_outputs(root: Path, results: dict, evals: dict, variants, seeds) -> None:
    from predroute.eval import tables
    from predroute.studies.rq3_audit import seeds_of, seeds_phrase

    cfg = next(iter(evals.values()))["cfg"]
    if isinstance(seeds, dict):  # --finished-only: each variant over the seeds it has finished
        title = "RQ3, finished runs"
        over = f"over {seeds_phrase(seeds, variants)}"
    else:
        title = f"RQ3, {len(seeds)} seed" + "s" * (len(seeds) != 1)
        over = f"over {len(seeds)} training seed(s) ({', '.join(map(str, seeds))})"
    note = (f"Success (%) {over}, "
            f"{results['study']['preset']} preset: LIBERO mean, Position and PRO mean are mean ± sample std over "
            f"seeds, the other columns seed means; retention a fraction. {cfg.trials} trial(s) per task, evaluation "
            f"seed {cfg.seed}, backend {cfg.backend}; episode limits (steps): "
            + ", ".join(f"{s} {n}" for s, n in cfg.limits.items()) + ". Each run's 95% episode-bootstrap intervals "
            "are in eval/<run>/table_1.md.")
    rows = {LABELS[v]: results["table_1"][v] for v in variants}
    paper = ["", "**Paper** (Table 1, pi0.5 on LIBERO / LIBERO-PRO, three seeds, M = N = 256):", "",
             "| Variant | LIBERO mean | Lang. | Position | Object | Task | Env. | PRO mean | Ret. |",
             "|---|" + "---:|" * 8] + [f"| {LABELS[v]} | " + " | ".join(PAPER_T1[v]) + " |" for v in variants]
    atomic_text(root / "table_1.md", tables.seed_rows_1(title, rows, note) + "\n".join(paper) + "\n")
    blocks = {LABELS[v]: [evals[v, s]["results"]["success"] for s in seeds_of(seeds, v)] for v in variants}
    atomic_text(root / "table_d1.md", tables.seed_blocks_d1(title, blocks, cfg.conditions, note))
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
    from predroute.studies.rq3_audit import seeds_of

    width = 0.8 / len(variants)
    fig, ax = plt.subplots(figsize=(max(8.0, 1.6 + 1.3 * len(conditions)), 3.8))
    for i, v in enumerate(variants):
        per_seed = np.array([condition_means(evals[v, s]["results"]["success"], conditions)
                             for s in seeds_of(seeds, v)])  # (S, C)
        x = np.arange(len(conditions)) + (i - (len(variants) - 1) / 2) * width
        bars = ax.bar(x, per_seed.mean(0), width, alpha=0.55, label=LABELS[v])
        for row in per_seed:
            ax.plot(x, row, ".", color=bars.patches[0].get_facecolor(), ms=5, alpha=1.0, mec="k", mew=0.4)
    ax.set_xticks(np.arange(len(conditions)), [D1_LABELS.get(c, c) for c in conditions])
    ax.set_ylim(0, 118)
    ax.set_yticks(range(0, 101, 20))
    ax.set_ylabel("success (%), mean over suites")
    study = results["study"]
    n_seeds = f"{len(seeds)} seed(s)" if not isinstance(seeds, dict) else "finished runs"
    ax.set_title(f"RQ3 ({study['preset']} preset, {n_seeds}, {study['trials']} trial(s) per task): "
                 "bars = seed means, dots = seeds", fontsize=9)
    ax.legend(fontsize=7, ncol=3, loc="upper center", frameon=False)
    fig.tight_layout()
    save_figure(fig, path)


# ----------------------------------------------------------------------------- Figure D.2


def training_instructions(cfg) -> list[str]:
    """The distinct instructions of the demonstrations a policy config trains on, in file order. For the
    generated tabletop demonstrations (no `cfg.data`) they are their tasks' instructions, in the files'
    order (suite, then task), read from the task definitions: a study whose runs are all finished or
    kept (`kept_runs`) writes its tables without generating the demonstrations."""
    from predroute.data.hdf5 import describe
    from predroute.policies.data import policy_data_paths

    if cfg.data is None:
        from predroute.data.tabletop import SUITES

        return list(dict.fromkeys(task.instruction for suite in cfg.data_suites for task in SUITES[suite]))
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
