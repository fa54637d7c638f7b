"""The studies' worker pool: independent tasks in spawned local processes, one torch thread each.

`run_tasks(fn, tasks, jobs, label)` calls `fn(*args)` for every `key -> args` of `tasks` and returns
`key -> result`. With `jobs` > 1 and more than one task the calls run in `jobs` spawned processes
(spawn, not fork: a child forked from a process whose OpenMP pool has started can hang), each set to
one torch thread before it starts, so that N workers use N cores; every task runs even if another
fails, and the failures are raised together at the end as one UserError naming each task. Otherwise
the calls run here, in order, under the caller's thread setting, and an exception propagates at once.

Progress: a bar over the tasks on a terminal; off one (a log file), one line per finished task:
`LABEL: NAME (k/N, T s, about M min left)`, the time left at the rate of the tasks so far. `logs`
sends each worker task's own output to `logs/NAME.log` instead of this process's.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Hashable
from pathlib import Path
from typing import Any

from predroute.errors import UserError
from predroute.io import time_left


def run_tasks(fn: Callable[..., Any], tasks: dict[Hashable, tuple], jobs: int = 1, label: str = "tasks",
              name: Callable[[Hashable], str] = str, logs: Path | None = None) -> dict:
    """{key: fn(*args)} for every key -> args of `tasks` (module docstring). `fn` and the args must pickle."""
    from tqdm.auto import tqdm

    results: dict = {}
    bar = tqdm(total=len(tasks), desc=label, unit="task", disable=None)
    start = time.perf_counter()

    def done(key, result) -> None:
        results[key] = result
        bar.set_postfix_str(name(key))
        bar.update(1)
        if bar.disable:  # off a terminal: one plain line per finished task instead of the bar
            n, seconds = len(results), time.perf_counter() - start
            left = f", {time_left(seconds / n * (len(tasks) - n))}" if n < len(tasks) else ""
            print(f"{label}: {name(key)} ({n}/{len(tasks)}, {seconds:.0f} s{left})", flush=True)

    try:
        if jobs > 1 and len(tasks) > 1:
            _in_processes(fn, tasks, jobs, name, logs, done, label)
        else:
            for key, args in tasks.items():
                done(key, fn(*args))
    finally:
        bar.close()
    return results


def _in_processes(fn, tasks: dict, jobs: int, name, logs: Path | None, done, label: str) -> None:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    if logs is not None:
        logs.mkdir(parents=True, exist_ok=True)
        print(f"{label}: {len(tasks)} tasks, {jobs} at a time; logs: {logs}/<name>.log", flush=True)
    failed, first = [], None
    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
        log_of = lambda key: None if logs is None else logs / f"{name(key)}.log"
        futures = {pool.submit(_one_thread, fn, args, log_of(key)): key for key, args in tasks.items()}
        for future in as_completed(futures):
            key = futures[future]
            try:
                result = future.result()
            except Exception as err:  # the others go on; this task is reported at the end
                first = first or err
                where = f"; see {log_of(key)}" if logs is not None else ""
                failed.append(f"{name(key)} ({type(err).__name__}: {err}{where})")
                continue
            done(key, result)
    if failed:
        raise UserError(f"{label}: {len(failed)} of {len(tasks)} failed: " + "; ".join(failed)) from first


def _one_thread(fn, args: tuple, log: Path | None):
    """One task in a worker process: one torch thread, its output to `log` when given."""
    import torch

    torch.set_num_threads(1)
    if log is None:
        return fn(*args)
    with open(log, "a", buffering=1) as f, contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
        return fn(*args)
