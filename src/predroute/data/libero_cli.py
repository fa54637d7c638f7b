"""`predroute data collect-libero` and `predroute data annotate-libero` (issue 16, items 2 and 3).

Collection writes one file per task named like the official ones (`<task>_demo.hdf5`, in LIBERO's
layout and `opengl` orientation, with the `gt/` group and the simulator `states`). Only successful
episodes are kept. Each kept episode is first written on its own, atomically, under
`OUT/.parts/<task>/`, and every attempt is logged there (`attempts.json`), so a killed run loses at
most the episodes in progress and a rerun with the same flags resumes. Once a task has its quota its
pending parts are appended to its file (kept from earlier runs, so a rerun with more --episodes
adds to it) and deleted. Requires the `predroute[libero]` extra.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Annotated

import h5py
import numpy as np
import tyro

from predroute.data.hdf5 import COMPRESSIONS, write_episodes
from predroute.errors import UserError
from predroute.io import atomic_path, atomic_text

PARTS = ".parts"
_MAX_ATTEMPTS_FACTOR = 3  # a task gives up after 3 x its quota + 10 attempts (a broken expert must not spin)


def attempt_seed(seed: int, task_id: int, attempt: int) -> int:
    """The expert seed of attempt `attempt` at task `task_id` of a run seeded `seed`."""
    return int(np.random.SeedSequence([int(seed), int(task_id), int(attempt)]).generate_state(1, np.uint32)[0])


def quotas(episodes: int, n_tasks: int) -> list[int]:
    """Episodes per task: `episodes` spread over the tasks, the first ones taking the remainder."""
    return [episodes // n_tasks + (t < episodes % n_tasks) for t in range(n_tasks)]


# ------------------------------------------------------------------------------------ task state
class TaskLog:
    """The attempts and kept parts of one task under OUT/.parts/<task>/ (what resume reads)."""

    def __init__(self, out: Path, task_name: str):
        self.dir = out / PARTS / task_name
        self.file = self.dir / "attempts.json"
        self.attempts: list[dict] = json.loads(self.file.read_text()) if self.file.exists() else []

    def parts(self) -> list[Path]:
        """Kept episodes not yet in the task's file, in attempt order."""
        return sorted(self.dir.glob("attempt_*.hdf5"), key=lambda p: int(p.stem.split("_")[1]))

    def kept(self, final: Path) -> int:
        return len(self.parts()) + (_num_demos(final) if final.exists() else 0)

    def next_attempt(self) -> int:
        logged = [a["attempt"] for a in self.attempts]
        written = [int(p.stem.split("_")[1]) for p in self.parts()]
        return max(logged + written, default=-1) + 1

    def record(self, entry: dict) -> None:
        self.attempts.append(entry)
        atomic_text(self.file, json.dumps(self.attempts, indent=0))


def _collect_task(out: Path, suite: str, task_id: int, quota: int, seed: int, size: int, wrist: bool,
                  max_steps: int, compression: str, progress=None) -> dict:
    """Run the expert on one task until `quota` successes are kept; assemble the task's file."""
    from predroute.data import libero

    name = libero.task_names(suite)[task_id]
    final = out / f"{name}_demo.hdf5"
    log = TaskLog(out, name)
    scene = None
    try:
        while log.kept(final) < quota and log.next_attempt() < _MAX_ATTEMPTS_FACTOR * quota + 10:
            scene = scene or libero.LiberoScene(suite, task_id, size, wrist)
            _attempt(scene, log, seed, max_steps, compression, progress)
    finally:
        if scene is not None:
            scene.close()
    if log.parts():
        _assemble(log.parts(), final, suite, name)
    kept = _num_demos(final) if final.exists() else 0
    return {"task_id": task_id, "task": name, "kept": kept, "attempts": len(log.attempts),
            "successes": sum(a["success"] for a in log.attempts),
            "steps": sum(a["steps"] for a in log.attempts), "seconds": sum(a["seconds"] for a in log.attempts)}


def _attempt(scene, log: TaskLog, seed: int, max_steps: int, compression: str, progress) -> None:
    from predroute.data import libero

    k = log.next_attempt()
    s = attempt_seed(seed, scene.task_id, k)
    start = time.perf_counter()
    ep, sims = libero.rollout(scene, k, s, max_steps)
    ok = bool(ep.gt.success[-1])
    if ok:
        ep.sim_states = sims
        ep.meta["attempt"] = k
        part = write_episodes(log.dir / f"attempt_{k}.hdf5", [ep], image_convention="opengl",
                              compression=compression, env_name=scene.env.problem_name, env_args=_env_args(scene))
        with h5py.File(part, "r+") as f:
            f["data"]["demo_0"].attrs["attempt"] = k
    log.record({"attempt": k, "init_index": ep.meta["init_index"], "seed": s, "success": ok, "steps": len(ep),
                "seconds": round(time.perf_counter() - start, 2)})
    if progress is not None:
        progress(ok)


def _env_args(scene) -> dict:
    return {"type": 1, "env_name": scene.env.problem_name, "problem_name": scene.env.problem_name,
            "bddl_file": f"{scene.suite}/{scene.task_name}.bddl",
            "env_kwargs": {"camera_names": ["agentview"] + (["robot0_eye_in_hand"] if scene.wrist else []),
                           "camera_heights": scene.size, "camera_widths": scene.size, "controller": "OSC_POSE",
                           "control_freq": 20}}


def _num_demos(path: Path) -> int:
    with h5py.File(path, "r") as f:
        return len([k for k in f["data"] if k.startswith("demo_")])


def _demo_groups(path: Path) -> list[str]:
    with h5py.File(path, "r") as f:
        return sorted((k for k in f["data"] if k.startswith("demo_")), key=lambda k: int(k[5:]))


def _assemble(parts: list[Path], final: Path, suite: str, name: str) -> None:
    """The task's file (if any) then each pending part's demo_0, as demo_0..demo_{n-1} of LIBERO's
    per-task layout, written atomically; the parts are deleted once the file is in place. A part
    whose attempt the file already holds (a run killed between the rename and the deletion) is skipped."""
    sources = [(final, k) for k in _demo_groups(final)] if final.exists() else []
    with atomic_path(final, suffix=".hdf5") as tmp, h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        seen, total = set(), 0
        for path, key in sources + [(p, "demo_0") for p in parts]:
            with h5py.File(path, "r") as src:
                demo = src["data"][key]
                attempt = int(demo.attrs.get("attempt", -1))
                if attempt in seen:
                    continue
                if not data.attrs:
                    data.attrs.update(dict(src["data"].attrs))
                src.copy(demo, data, name=f"demo_{len(seen)}")
                data[f"demo_{len(seen)}"].attrs["attempt"] = attempt
                seen.add(attempt)
                total += int(demo.attrs["num_samples"])
        data.attrs.update({"num_demos": len(seen), "total": total, "bddl_file_name": f"{suite}/{name}.bddl",
                           "suite": suite})
    for part in parts:
        part.unlink(missing_ok=True)


# --------------------------------------------------------------------------------------- collect
def collect_libero(out: Path, suite: str = "libero_object", episodes: int = 500, workers: int = 1, seed: int = 0,
                   size: int = 128, wrist: bool = False, max_steps: int = 300, compression: str = "lzf") -> int:
    """Collect scripted-expert demonstrations on real LIBERO scenes, one LIBERO-layout file per task.

    Args:
        out: folder for the per-task files <task>_demo.hdf5 (and .parts/ while collecting).
        suite: a LIBERO or LIBERO-PRO suite, e.g. libero_object.
        episodes: kept (successful) episodes in all, spread over the suite's tasks.
        workers: processes, one task each at a time (1: here, with a bar over episodes).
        seed: run seed; attempt k of task t uses initial state k mod 50 and an expert seed from (seed, t, k).
        size: camera height and width in pixels (LIBERO's files: 128).
        wrist: also render and store the eye-in-hand camera (about half the speed).
        max_steps: step cap of one attempt; an attempt that has not succeeded by then is dropped.
        compression: lzf (fast) | gzip (smaller) | none.
    """
    from predroute.data import libero

    names = libero.task_names(suite)
    if episodes < 1 or workers < 1 or size < 16 or max_steps < 1 or compression not in COMPRESSIONS:
        raise UserError(f"--episodes {episodes} --workers {workers} --size {size} --max-steps {max_steps} "
                        f"--compression {compression}: expected positive counts, size >= 16, one of {COMPRESSIONS}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    want = quotas(episodes, len(names))
    jobs = {t: (out, suite, t, q, seed, size, wrist, max_steps, compression) for t, q in enumerate(want) if q}
    start = time.perf_counter()
    if workers == 1:
        results = _collect_here(jobs, out, names, episodes)
    else:
        from predroute.studies.workers import run_tasks

        results = run_tasks(_collect_task, jobs, jobs=workers, label=f"collect {suite}", logs=out / PARTS / "logs",
                            name=lambda t: names[t])
    return _report(results, out, suite, time.perf_counter() - start)


def _collect_here(jobs: dict, out: Path, names: list[str], episodes: int) -> dict:
    from tqdm import tqdm

    logs = [TaskLog(out, names[t]) for t in jobs]
    finals = [out / f"{names[t]}_demo.hdf5" for t in jobs]
    tally = {"kept": sum(min(lg.kept(f), jobs[t][3]) for lg, f, t in zip(logs, finals, jobs, strict=True)),
             "attempts": sum(len(lg.attempts) for lg in logs),
             "ok": sum(a["success"] for lg in logs for a in lg.attempts)}
    bar = tqdm(total=episodes, initial=tally["kept"], desc="collect-libero", unit="episode", file=sys.stderr,
               disable=None)

    def progress(ok: bool) -> None:
        tally["attempts"] += 1
        tally["ok"] += ok
        tally["kept"] += ok
        bar.update(int(ok))
        status = f"attempts {tally['attempts']}, expert success {tally['ok'] / tally['attempts']:.0%}"
        bar.set_postfix_str(status)
        if bar.disable:  # off a terminal (a log file): one line per attempt
            print(f"collect-libero: kept {tally['kept']}/{episodes}, {status}", flush=True)

    try:
        return {t: _collect_task(*args, progress=progress) for t, args in jobs.items()}
    finally:
        bar.close()


def _report(results: dict, out: Path, suite: str, seconds: float) -> int:
    rows = [results[t] for t in sorted(results)]
    lines = [f"{'task':>4s} {'kept':>5s} {'attempts':>8s} {'success':>8s}  task name"]
    for r in rows:
        rate = r["successes"] / r["attempts"] if r["attempts"] else float("nan")
        lines.append(f"{r['task_id']:>4d} {r['kept']:>5d} {r['attempts']:>8d} {rate:>8.0%}  {r['task']}")
    kept, att, ok = (sum(r[k] for r in rows) for k in ("kept", "attempts", "successes"))
    sim_s = sum(r["seconds"] for r in rows)
    lines.append(f"all  {kept:>5d} {att:>8d} {ok / max(att, 1):>8.0%}  expert success over all attempts logged")
    lines.append(f"this run: {seconds / 60:.1f} min wall; all attempts logged: {sim_s / 60:.1f} min of rollouts, "
                 f"{kept / max(sim_s / 60, 1e-9):.2f} kept episodes per rollout-minute")
    text = "\n".join(lines)
    print(text)
    summary = {"suite": suite, "tasks": rows, "kept": kept, "attempts": att, "successes": ok,
               "rollout_seconds": sim_s}
    atomic_text(out / "collect_summary.json", json.dumps(summary, indent=1))
    return 0


# -------------------------------------------------------------------------------------- annotate
DRIFT_TOLERANCE = 0.03  # mean |stored - replayed| over a frame, intensities in [0, 1] (about 8 of 255)


def file_task(path: Path, suite: str | None) -> tuple[str, int]:
    """(suite, benchmark task id) of a LIBERO-layout file: the suite from --suite, the file's `suite`
    or `bddl_file_name` attribute or its folder's name; the task from its name (item 5 of issue 16)."""
    from predroute.data import libero

    with h5py.File(path, "r") as f:
        attrs = f["data"].attrs
        raw = attrs.get("suite", "") or ""
        bddl = attrs.get("bddl_file_name", "") or ""
    raw, bddl = (v.decode() if isinstance(v, bytes) else str(v) for v in (raw, bddl))
    candidates = [suite, raw, Path(bddl).parent.name if bddl else "", path.parent.name]
    chosen = next((c for c in candidates if c and c.startswith("libero_")), None)
    if chosen is None:
        raise UserError(f"{path}: cannot tell its LIBERO suite (no 'suite' or 'bddl_file_name' attribute, folder "
                        f"{path.parent.name!r}); pass --suite, e.g. --suite libero_object")
    name = Path(bddl).stem if bddl else path.name
    return chosen, libero.task_id_of(chosen, name)


def replay_demo(scene, states: np.ndarray, stored: np.ndarray) -> tuple[list[dict], np.ndarray]:
    """Replay (T, S) simulator states: per-frame ground truth and (T,) drift, the mean absolute
    difference of each replayed agentview frame from the stored one (both upright, in [0, 1])."""
    gts, drift = [], np.empty(len(states), np.float64)
    for t, state in enumerate(states):
        obs = scene.set_state(state)
        gts.append(scene.ground_truth())
        diff = np.abs(obs["agentview"].astype(np.int16) - stored[t].astype(np.int16))
        drift[t] = diff.mean() / 255.0
    return gts, drift


def _annotate_file(path: Path, suite: str | None, tolerance: float) -> list[str]:
    from predroute.data import libero
    from predroute.data.hdf5 import add_ground_truth, describe

    suite, task_id = file_task(path, suite)
    infos = describe(path)
    scene = libero.LiberoScene(suite, task_id, size=infos[0].image_shape[0])
    lines, gts = [], {}
    try:
        with h5py.File(path, "r") as f:
            for info in infos:
                demo = f["data"][info.demo]
                if "states" not in demo:
                    raise UserError(f"{path}: missing key 'data/{info.demo}/states'; expected (T, S) simulator states")
                width = len(scene.sim_state())
                if demo["states"].ndim != 2 or demo["states"].shape[1] != width:
                    raise UserError(f"{path}: key 'data/{info.demo}/states' has shape {demo['states'].shape}; "
                                    f"expected (T, {width}), the flattened state of {suite} task {task_id}")
                stored = demo["obs"]["agentview_rgb"][()]
                stored = stored[:, ::-1] if info.convention == "opengl" else stored
                frames, drift = replay_demo(scene, demo["states"][()], stored)
                worst = int(np.argmax(drift))
                if drift[worst] > tolerance:
                    raise UserError(f"{path}: {info.demo} replay drifts from the stored frames (mean abs difference "
                                    f"{drift[worst]:.4f} at frame {worst} > tolerance {tolerance}); no gt written")
                gts[info.demo] = libero.gt_from_frames(frames, scene)
                lines.append(f"{path.name} {info.demo}: {info.length} frames, drift max {drift.max():.4f} "
                             f"mean {drift.mean():.4f}")
    finally:
        scene.close()
    add_ground_truth(path, gts)
    return lines


def annotate_libero(path: Annotated[Path, tyro.conf.Positional], suite: str | None = None,
                    tolerance: float = DRIFT_TOLERANCE) -> int:
    """Add the gt/ group to LIBERO-layout files by replaying their simulator states (official files too).

    Each demo's `states` are restored frame by frame in the simulator; the ground truth of the
    collector (visual-centre pixels, identities, target, end effector, success) is computed from
    them. A demo whose replayed frames differ from the stored ones by more than `tolerance` (mean
    absolute difference of a frame, intensities in [0, 1]) stops the command, naming the demo, and
    leaves its file unchanged. Files are rewritten atomically, in place.

    Args:
        path: one .hdf5 file or a folder of per-task files (official: <task>_demo.hdf5).
        suite: the LIBERO suite, when neither the file's attributes nor its folder name say it.
        tolerance: the largest mean absolute frame difference accepted, in [0, 1].
    """
    from predroute.data.hdf5 import hdf5_files

    for file in hdf5_files(path):
        for line in _annotate_file(file, suite, tolerance):
            print(line, flush=True)
    return 0
