"""`predroute eval policy`: the closed-loop evaluation of Section 6 / Appendix D.2 (issue 14).

An evaluation is a grid of cells, suite x condition, with `trials` episodes per task in every cell;
trial k of task t has the same episode seed under every condition (`episode_seed`), so conditions
are paired episode by episode. Each cell runs as batched rollouts (`runner.rollout`) and appends its
records as episodes finish (`records`), so a killed evaluation resumes where it stopped. `--jobs N`
spreads the cells over N one-thread worker processes (`studies.workers.run_tasks`); `--launcher slurm`
submits one job per cell through submitit with the training launcher's `SlurmOptions` (the records
are per cell, on the shared --out disk; a job that dies is resumed by rerunning the command).

Outputs in --out: records/*.jsonl, config.json, results.json (git commit, full config, episode
limits, per-cell success, Table 1 columns with intervals), table_1.md, table_d1.md, summary.png and
rollouts/*.gif (the first `videos` tasks' trial 0 in every cell).
"""

from __future__ import annotations

import json
import sys
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Annotated

import tyro

from predroute.errors import UserError
from predroute.eval import records as rec
from predroute.eval.baselines import scripted
from predroute.eval.protocol import DEFAULT_IMAGE_SIZE, episode_seed, load_backend
from predroute.io import atomic_text, json_safe
from predroute.provenance import git_commit

IDENTITY = ("policy", "backend", "seed", "replan", "image_size", "wrist", "limits", "precision")  # must match to resume
IDENTITY_DEFAULTS = {"precision": "fp32"}  # what a config.json written before the field existed meant


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation (module docstring)."""

    policy: str  # "expert", "random", or a trained policy's run directory
    backend: str  # environment backend (`protocol.BACKENDS`)
    suites: tuple[str, ...]  # suites evaluated
    conditions: tuple[str, ...]  # canonical condition names, "none" first if present
    trials: int  # episodes per task and condition
    seed: int  # evaluation seed: fixes every episode seed
    replan: int | None  # actions executed per chunk; None: the policy's own
    image_size: int  # camera side the environment renders
    wrist: bool  # whether the wrist camera is rendered
    batch: int  # episodes stepped together (0: a whole cell)
    videos: int  # rollout GIFs per cell
    limits: dict  # suite -> episode limit (steps)
    device: str = "cpu"  # where a trained policy runs (cpu | cuda)
    precision: str = "fp32"  # a trained policy's inference precision (fp32 | bf16 autocast | int8)


def evaluate_policy(run: Annotated[str | None, tyro.conf.Positional] = None, policy: str | None = None,
                    suites: tuple[str, ...] | None = None,
                    conditions: tuple[str, ...] | None = None,
                    trials: int = 10, seed: int = 0, out: str = "runs/eval", jobs: int = 1,
                    replan: int | None = None, backend: str = "tabletop", batch: int = 0,
                    videos: int = 2, device: str = "cpu", precision: str = "fp32", launcher: str = "local",
                    slurm_partition: str | None = None, slurm_timeout_min: int = 240, slurm_gpus: int = 0) -> dict:
    """Closed-loop evaluation of a policy under perturbations: Table 1 and Table D.1 (Section 6).

    Args:
        run: a trained policy's run directory, or a multi-seed training folder (its seed_<s> runs are each
            evaluated into OUT/seed_<s> and Table 1 is written over seeds); or give --policy.
        policy: expert (the scripted expert, the ceiling), expert:METRES (the expert planning from body
            positions off by Gaussian errors of that size per axis; expert:blind: from each body's task mean),
            or random (uniform actions, the floor).
        suites: suites to evaluate (comma or space separated); default: the backend's (tabletop: object spatial
            goal long).
        conditions: none and perturbation specs the backend parses (language, position:0.5, blur:2, ...);
            default: the backend's (tabletop: none and the five LIBERO-PRO families).
        trials: episodes per task in every cell (the paper: 10).
        seed: evaluation seed; trial k of task t gets the same episode under every condition.
        out: output folder; an evaluation there is resumed (finished episodes are never rerun).
        jobs: cells run at a time, in one-thread worker processes (1: all in this process).
        replan: actions of each chunk executed before the policy is asked again (default: the policy's).
        backend: environment backend (tabletop; LIBERO when installed).
        batch: episodes stepped together (0: all of a cell's).
        videos: rollout GIFs per cell (trial 0 of the first tasks).
        device: where a trained policy runs (cpu, cuda); the environment always runs on the CPU.
        precision: a trained policy's inference precision: fp32, or bf16 (bfloat16 autocast, about a third
            faster on CPUs with bf16 matrix units, far slower without them (a warning says so); close to
            fp32 but not bit for bit, so it is recorded and an evaluation folder holds one precision), or
            int8 (the transformers' projections in 8-bit integers, CPU only: the lever on CPUs with int8
            dot-product units (VNNI) but no bf16 ones; also recorded, also not bit for bit).
        launcher: local (--jobs worker processes here) or slurm (one submitit job per cell; --out must be
            on a disk the nodes share; this command waits for the jobs and writes the tables).
        slurm_partition: Slurm partition.
        slurm_timeout_min: Slurm wall-clock limit per cell job, minutes (rerun the command to resume).
        slurm_gpus: GPUs per Slurm job (0 for the scripted policies).
    """
    from predroute.train.launch import SlurmOptions

    if launcher not in ("local", "slurm"):
        raise UserError(f"--launcher: expected local or slurm, got {launcher!r}")
    slurm = None if launcher == "local" else SlurmOptions(partition=slurm_partition, timeout_min=slurm_timeout_min,
                                                          gpus_per_node=slurm_gpus, cpus_per_task=1)
    seeds = seed_runs(run) if run is not None else None
    if seeds:  # a multi-seed training folder: every seed into OUT/seed_<s>, then the tables over seeds
        per_seed = [evaluate(make_config(str(d), None, suites, conditions, trials, seed, replan, backend, batch,
                                         videos, device, precision), Path(out) / d.name, jobs, slurm=slurm)
                    for d in seeds]
        return write_seed_outputs(Path(run).name, per_seed, Path(out))
    cfg = make_config(run, policy, suites, conditions, trials, seed, replan, backend, batch, videos, device, precision)
    return evaluate(cfg, Path(out), jobs, slurm=slurm)


def seed_runs(run: str) -> list[Path] | None:
    """The seed_<s> run directories of a multi-seed training folder (`train policy --seeds`), or None
    when `run` is itself a run directory."""
    root = Path(run)
    if (root / "config.json").exists():
        return None
    dirs = [d for d in root.glob("seed_*") if (d / "config.json").exists() and d.name[5:].isdigit()]
    return sorted(dirs, key=lambda d: int(d.name[5:])) or None


def write_seed_outputs(name: str, per_seed: list[dict], root: Path) -> dict:
    """table_1.md (mean ± std over training seeds, Table 1's layout), table_d1.md (seed means) and
    results.json over the seeds' evaluations in root/seed_<s>."""
    from predroute.eval import tables

    cfg = per_seed[0]["config"]
    columns = tables.seed_columns([r["table_1"] for r in per_seed])
    note = (f"Success (%) over {len(per_seed)} training seeds ({', '.join(r['policy'] for r in per_seed)}): "
            "LIBERO, Position and PRO mean are mean ± sample std over seeds, the other columns seed means; each "
            f"seed's 95% bootstrap intervals are in its folder. {cfg['trials']} trials per task, evaluation seed "
            f"{cfg['seed']}; episode limits (steps): " + ", ".join(f"{s} {n}" for s, n in cfg["limits"].items()) + ".")
    atomic_text(root / "table_1.md", tables.seed_table_1(name, columns, len(per_seed), note))
    atomic_text(root / "table_d1.md", tables.seed_table_d1(name, [r["success"] for r in per_seed],
                                                           cfg["conditions"], note))
    results = json_safe({"policy": name, "commit": git_commit(), "seeds": [r["policy"] for r in per_seed],
                         "table_1": columns, "per_seed": {r["policy"]: r["table_1"] for r in per_seed},
                         "success": {r["policy"]: r["success"] for r in per_seed}, "config": cfg})
    atomic_text(root / "results.json", json.dumps(results, indent=1, allow_nan=False) + "\n")
    print(f"eval {name} over {len(per_seed)} seeds written to {root}\n\n" + (root / "table_1.md").read_text())
    return results


def _split(values: tuple[str, ...]) -> list[str]:
    return [v.strip() for text in values for v in text.split(",") if v.strip()]


def make_config(run, policy, suites, conditions, trials, seed, replan, backend, batch, videos,
                device: str = "cpu", precision: str = "fp32", needs: tuple[int, bool] | None = None) -> EvalConfig:
    """Check the command's arguments (one-line UserErrors) and resolve them into an EvalConfig.

    `needs`: the policy's (image_size, wrist) when the caller knows them from the run's config (a study
    reading an evaluation whose run kept no weights); else they are read from the loaded policy."""
    from predroute.eval.baselines import policy_needs
    from predroute.policies.config import PRECISIONS, bf16_unsupported, int8_unsupported

    if (run is None) == (policy is None):
        raise UserError("RUN / --policy: give either a trained policy's run directory or --policy expert|random")
    if policy is not None and not scripted(policy):
        raise UserError(f"--policy: expected expert, expert:METRES, expert:blind or random, got {policy!r} "
                        "(a trained policy is the RUN argument)")
    for flag, value, low in (("--trials", trials, 1), ("--batch", batch, 0), ("--videos", videos, 0)):
        if int(value) < low:
            raise UserError(f"{flag}: expected an integer >= {low}, got {value}")
    if replan is not None and replan < 1:
        raise UserError(f"--replan: expected a positive number of actions per chunk, got {replan}")
    if precision not in PRECISIONS:
        raise UserError(f"--precision: expected one of {', '.join(PRECISIONS)}, got {precision!r}")
    if policy is not None and precision != "fp32":
        raise UserError(f"--precision {precision}: only a trained policy (RUN) has an inference precision; "
                        f"--policy {policy} is scripted")
    if precision == "int8" and (why := int8_unsupported(device)):
        raise UserError(why)
    if precision == "bf16" and (why := bf16_unsupported(device)):
        warnings.warn(f"--precision bf16: {why}", stacklevel=2)
    env_backend = load_backend(backend)
    suites, conditions = suites or env_backend.suites, conditions or env_backend.default_conditions
    suites_, conds = _split(suites), [env_backend.condition(c) for c in _split(conditions)]
    if not suites_ or not conds:
        raise UserError("--suites / --conditions: expected at least one of each")
    for s in suites_:
        env_backend.n_tasks(s)  # UserError for an unknown suite
    conds = sorted(dict.fromkeys(conds), key=lambda c: c != "none")
    spec = run if run is not None else policy
    check_grasp(run, env_backend)
    size, wrist = needs if needs is not None else policy_needs(spec, device, replan, precision)
    return EvalConfig(spec, backend, tuple(dict.fromkeys(suites_)), tuple(conds), int(trials), int(seed), replan,
                      int(size or DEFAULT_IMAGE_SIZE), bool(wrist), int(batch), int(videos),
                      {s: env_backend.max_steps(s) for s in dict.fromkeys(suites_)}, device, precision)


def trained_grasp(run: str | Path) -> str | None:
    """The tabletop grasp rule a policy run (or one of its checkpoints) trained under: its config's
    `grasp`, "strict" for runs from before the field; None without a readable config.json (the loader
    then reports it)."""
    from predroute.policies.runner import run_and_weights

    path = run_and_weights(run)[0] / "config.json"
    try:
        return json.loads(path.read_text()).get("grasp", "strict")
    except (OSError, ValueError, AttributeError):
        return None


def check_grasp(run: str | None, backend) -> None:
    """A policy trained on tabletop demonstrations of one grasp rule is evaluated under the same rule."""
    from predroute.eval.tabletop import backend_name

    grasp = getattr(backend, "grasp", None)
    trained = None if run is None or grasp is None else trained_grasp(run)
    if trained is not None and trained != grasp:
        raise UserError(f"--backend {backend.name}: {run} was trained on demonstrations with the {trained!r} "
                        f"grasp rule; evaluate it with --backend {backend_name(trained)}")


def wanted(cfg: EvalConfig) -> dict[tuple[str, str], list[tuple[int, int]]]:
    """{(suite, condition): [(task, trial), ...]}: every episode the evaluation runs, trial-major."""
    backend = load_backend(cfg.backend)
    return {(suite, cond): [(t, k) for k in range(cfg.trials) for t in range(backend.n_tasks(suite))]
            for suite in cfg.suites for cond in cfg.conditions}


def plan(cfg: EvalConfig, root: Path) -> dict[tuple[str, str], list[tuple[int, int]]]:
    """{(suite, condition): [(task, trial), ...] still to run} (finished records are skipped)."""
    todo = {}
    for (suite, cond), want in wanted(cfg).items():
        done = {(int(r["task"]), int(r["trial"])) for r in rec.read_records(rec.cell_path(root, suite, cond))}
        left = [e for e in want if e not in done]
        if left:
            todo[(suite, cond)] = left
    return todo


def longest_first(todo: dict[tuple[str, str], list], limits: dict[str, int]) -> dict[tuple[str, str], list]:
    """The cells to run, the most environment steps first (episodes left x the suite's episode limit, which
    most episodes of a weak policy reach): with --jobs N the pool then ends on short cells, instead of one
    long-suite cell running alone while the other workers idle (longest-processing-time-first scheduling;
    measured in `docs/results/eval_speed/`). Ties keep the configured order; outcomes do not depend on it."""
    return dict(sorted(todo.items(), key=lambda item: -len(item[1]) * limits[item[0][0]]))


def check_resume(cfg: EvalConfig, root: Path) -> None:
    """An --out folder holds one policy's evaluation under one seed and protocol: refuse to mix."""
    path = root / "config.json"
    if path.exists():
        old = json.loads(path.read_text())
        new = json_safe(asdict(cfg))
        diff = [k for k in IDENTITY if old.get(k, IDENTITY_DEFAULTS.get(k)) != new.get(k)]
        if diff:
            raise UserError(f"{path}: this folder holds an evaluation with other {', '.join(diff)} "
                            f"({', '.join(f'{k}={old.get(k)!r}' for k in diff)}); use another --out")
    atomic_text(path, json.dumps(json_safe(asdict(cfg)), indent=1) + "\n")


def run_cell(cfg: EvalConfig, suite: str, condition: str, todo: list[tuple[int, int]], root: str,
             make_policy: Callable | None = None) -> dict:
    """Run one cell's remaining episodes in batches, appending each record as its episode finishes.
    `make_policy(backend, env) -> Policy` replaces `cfg.policy`'s (benchmarks, tests); it must pickle."""
    from predroute.eval.baselines import open_policy
    from predroute.eval.runner import Timer, rollout
    from predroute.eval.video import write_gif

    backend = load_backend(cfg.backend)
    root = Path(root)
    timer = Timer()
    film = {(t, 0) for t in range(cfg.videos)}
    size = cfg.batch or len(todo)
    with rec.RecordWriter(rec.cell_path(root, suite, condition)) as writer:
        for start in range(0, len(todo), size):
            part = todo[start:start + size]
            env = backend.make(suite, condition, cfg.image_size, cfg.wrist)
            make = make_policy or partial(open_policy, cfg.policy, device=cfg.device, replan=cfg.replan,
                                             precision=cfg.precision)
            policy = make(backend, env)
            tasks, trials = [t for t, _ in part], [k for _, k in part]
            seeds = [episode_seed(cfg.seed, suite, t, k) for t, k in part]
            shots = [i for i, e in enumerate(part) if e in film]
            records, reels = rollout(env, policy, tasks, trials, seeds, cfg.replan, writer.write, shots, timer)
            by_index = {(r["task"], r["trial"]): r for r in records}
            for i, frames in reels.items():
                r = by_index[part[i]]
                outcome = f"success at step {r['first_success']}" if r["success"] else f"failure ({r['steps']} steps)"
                name = f"{suite}__{condition.replace(':', '=')}__task{r['task']}_trial{r['trial']}.gif"
                write_gif(root / "rollouts" / name, frames, r["instruction"], outcome)
    return {"episodes": len(todo), "env_s": timer.env, "policy_s": timer.policy, "steps": timer.steps}


class Progress:
    """A bar over episodes (done, success so far, time left) fed by the records files as they grow, so
    it counts the worker processes' episodes too; off a terminal, a plain line every `every` seconds."""

    def __init__(self, root: Path, cells: list[tuple[str, str]], total: int, every: float = 30.0):
        from tqdm.auto import tqdm

        self.paths = [rec.cell_path(root, s, c) for s, c in cells]
        self.offsets = {p: 0 for p in self.paths}
        self.done = self.wins = 0
        self._scan()
        self.base = self.done
        self.bar = tqdm(total=total, initial=self.done, desc="eval", unit="episode", disable=None, file=sys.stderr)
        self.total, self.every, self.start = total, every, time.perf_counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _scan(self) -> None:
        for p in self.paths:
            if not p.exists():
                continue
            with open(p, "rb") as f:
                f.seek(self.offsets[p])
                chunk = f.read()
            whole = chunk[:chunk.rfind(b"\n") + 1]
            self.offsets[p] += len(whole)
            lines = [line for line in whole.split(b"\n") if line.strip()]
            self.done += len(lines)
            self.wins += sum(b'"success": true' in line for line in lines)

    def _line(self) -> str:
        elapsed = time.perf_counter() - self.start
        new = self.done - self.base
        remaining = self.total - self.done
        left = ("0 s left" if remaining <= 0 else f"~{remaining * elapsed / new:.0f} s left" if new
                else "time left unknown")
        return (f"eval: {self.done}/{self.total} episodes, success {100 * self.wins / max(self.done, 1):.1f}%, "
                f"{elapsed:.0f} s elapsed, {left}")

    def _loop(self) -> None:
        last = time.perf_counter()
        while not self._stop.wait(0.5):
            self.update()
            if self.bar.disable and time.perf_counter() - last >= self.every:
                print(self._line(), flush=True)
                last = time.perf_counter()

    def update(self) -> None:
        before = self.done
        self._scan()
        self.bar.set_postfix_str(f"success {100 * self.wins / max(self.done, 1):.1f}%", refresh=False)
        self.bar.update(self.done - before)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.update()
        self.bar.close()
        if self.bar.disable:
            print(self._line(), flush=True)


def evaluate(cfg: EvalConfig, root: Path, jobs: int = 1, make_policy: Callable | None = None,
             slurm=None) -> dict:
    """Run (or resume) the evaluation of `cfg` into `root` and write its tables and figures
    (`make_policy`: see `run_cell`; `slurm`: a `train.launch.SlurmOptions` to run the cells as Slurm jobs)."""
    from predroute.studies.workers import run_tasks

    check_resume(cfg, root)
    todo = plan(cfg, root)
    episodes = wanted(cfg)
    cells, total = list(episodes), sum(map(len, episodes.values()))
    print(f"eval {cfg.policy}: {len(cells)} cells, {total} episodes ({total - sum(map(len, todo.values()))} "
          f"already done), episode limits {cfg.limits}", flush=True)
    start = time.perf_counter()
    progress = Progress(root, cells, total)
    try:
        order = longest_first(todo, cfg.limits)
        tasks = {cell: (cfg, *cell, left, str(root), make_policy) for cell, left in order.items()}
        timing = run_tasks(run_cell, tasks, jobs, label="eval cells", name=lambda cell: f"{cell[0]}/{cell[1]}") \
            if slurm is None else run_slurm(tasks, root, slurm)
    finally:
        progress.close()
    return write_outputs(cfg, root, timing, time.perf_counter() - start, jobs)


def run_slurm(tasks: dict, root: Path, options) -> dict:
    """run_cell of every cell as one submitit job array (the training launcher's SlurmOptions); waits."""
    import submitit

    executor = submitit.AutoExecutor(folder=str(Path(root).resolve() / "slurm" / "%j"), cluster=options.cluster)
    params = dict(name="predroute-eval", timeout_min=options.timeout_min, nodes=1, tasks_per_node=1,
                  gpus_per_node=options.gpus_per_node, cpus_per_task=options.cpus_per_task,
                  slurm_partition=options.partition, slurm_account=options.account, mem_gb=options.mem_gb)
    executor.update_parameters(**{k: v for k, v in params.items() if v is not None})
    keys = list(tasks)
    jobs = executor.map_array(run_cell, *zip(*(tasks[k] for k in keys), strict=True))
    print(f"eval: {len(jobs)} Slurm jobs ({jobs[0].job_id if jobs else '-'} ...); logs in {root}/slurm", flush=True)
    return {k: job.result() for k, job in zip(keys, jobs, strict=True)}


def timing_over_invocations(root: Path, this: dict) -> dict:
    """The timing of every invocation that ran episodes into `root` (a resumed evaluation has several),
    appended to `root/timing.jsonl`, and their totals: results.json's times cover the whole evaluation,
    not only its last (perhaps empty) resume. An invocation killed before its end is not timed (its
    finished episodes are in the records; `episodes_run` then falls short of `episodes`)."""
    log = root / "timing.jsonl"
    runs = [json.loads(line) for line in log.read_text().splitlines() if line.strip()] if log.is_file() else []
    if this["cells_run"]:
        runs.append(this)
        atomic_text(log, "".join(json.dumps(json_safe(r)) + "\n" for r in runs))
    total = {k: sum(r.get(k, 0) for r in runs) for k in ("wall_s", "episodes_run", "env_s", "policy_s", "env_steps")}
    return {**total, "invocations": len(runs), "this_invocation": this}


def write_outputs(cfg: EvalConfig, root: Path, timing: dict, wall: float, jobs: int) -> dict:
    """results.json, table_1.md, table_d1.md and summary.png from every record of the configured cells."""
    from predroute.eval import tables

    wanted = {(s, c) for s in cfg.suites for c in cfg.conditions}
    # in a fixed order, so that intervals do not depend on the order episodes finished in
    records = sorted((r for r in rec.read_all(root) if (r["suite"], r["condition"]) in wanted), key=rec.episode_key)
    name = cfg.policy if scripted(cfg.policy) else Path(cfg.policy).name
    families = tuple(c for c in load_backend(cfg.backend).default_conditions if c != "none")
    columns = tables.table1_columns(records, seed=cfg.seed, families=families)
    cells = tables.cell_intervals(records, seed=cfg.seed)
    note = (f"Success (%) with 95% episode-bootstrap intervals ({tables.N_BOOT} resamples; Table 1 resamples "
            f"paired (task, trial) units within each suite); {cfg.trials} trials per task, evaluation seed {cfg.seed}, "
            f"backend {cfg.backend}, replan {cfg.replan or 'policy default'}"
            + ("" if cfg.precision == "fp32" else f", policy inference in {cfg.precision} autocast")
            + "; episode limits (steps): "
            + ", ".join(f"{s} {n}" for s, n in cfg.limits.items()) + ". Retention is a fraction.")
    atomic_text(root / "table_1.md", tables.table_1(name, columns, note, families))
    atomic_text(root / "table_d1.md", tables.table_d1(name, cells, cfg.conditions, note))
    tables.plot_summary(name, cells, cfg.conditions, root / "summary.png")
    results = {
        "policy": name, "commit": git_commit(), "config": asdict(cfg), "episodes": len(records),
        "success": tables.cell_success(records),
        "cells": {s: {c: iv._asdict() for c, iv in conds.items()} for s, conds in cells.items()},
        "table_1": None if columns is None else {k: iv._asdict() for k, iv in columns.items()},
        "n_boot": tables.N_BOOT,
        "timing": timing_over_invocations(root, {
            "wall_s": wall, "jobs": jobs, "cells_run": len(timing),
            "episodes_run": sum(t.get("episodes", 0) for t in timing.values()),
            "env_s": sum(t["env_s"] for t in timing.values()),
            "policy_s": sum(t["policy_s"] for t in timing.values()),
            "env_steps": sum(t["steps"] for t in timing.values())}),
    }
    results = json_safe(results)
    atomic_text(root / "results.json", json.dumps(results, indent=1, allow_nan=False) + "\n")
    print(f"eval {name} written to {root}\n\n" + (root / "table_1.md").read_text())
    return results
