"""Launching several runs (seeds) at once: local processes by default, or Slurm through submitit.

Each run is one run directory; its config is handed to the worker as RUN_DIR/config.pending.json
(`loop.PENDING`), written here before anything starts, and the worker (`python -m
predroute.train.launch RUN_DIR`) reads it back and calls `train`, which writes `config.json` only
once the run can start (issue 18: a run that fails on bad data does not claim the folder). A job that
is restarted (by hand, or by Slurm after a pre-emption) resumes from its newest checkpoint.
- local: one subprocess per run, at most `jobs` at a time, each logging to RUN_DIR/train.log; with
  `nproc > 1` each run is `torchrun --standalone --nproc_per_node NPROC` (DDP on this machine).
- slurm: one submitit job array, one task per run, `nproc` tasks (GPUs) per job; the tasks join
  one DDP group through submitit's TorchDistributedEnvironment, and a timed-out or pre-empted job
  is requeued (`checkpoint`) and resumes.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from predroute.errors import UserError
from predroute.train.presets import TrainConfig, load_config, save_config

LOG = "train.log"


@dataclass(frozen=True)
class SlurmOptions:
    """What each Slurm job asks for (submitit's AutoExecutor parameters)."""

    partition: str | None = None  # Slurm partition; None = the cluster's default
    account: str | None = None  # Slurm account to charge; None = the user's default
    timeout_min: int = 240  # wall-clock limit of one job (a timed-out job is requeued and resumes)
    gpus_per_node: int = 1  # GPUs per job (set nproc to the same number for one rank per GPU)
    cpus_per_task: int = 8  # CPU cores per rank
    mem_gb: int | None = None  # memory per job; None = the cluster's default
    folder: str | None = None  # submitit's logs; None = <parent of the first run dir>/slurm
    cluster: str | None = None  # submitit cluster: None = auto (Slurm when present), "local", "debug"


def prepare_runs(cfgs: Sequence[TrainConfig], run_dirs: Sequence[Path]) -> list[Path]:
    """Check each run against the config.json already there (a started run) and hand its config to
    the worker (`loop.PENDING`) before launching; two runs in one folder are refused."""
    from predroute.train.loop import PENDING, check_config

    if len(cfgs) != len(run_dirs):
        raise UserError(f"{len(cfgs)} configs for {len(run_dirs)} run directories; expected one each")
    resolved = [Path(r).resolve() for r in run_dirs]
    twice = sorted({str(r) for r in resolved if resolved.count(r) > 1})
    if twice:
        raise UserError(f"{', '.join(twice)}: more than one run would train in this folder; give each run its own")
    for cfg, run in zip(cfgs, run_dirs, strict=True):
        check_config(Path(run), cfg)
    for cfg, run in zip(cfgs, run_dirs, strict=True):
        save_config(cfg, Path(run) / PENDING)
    return [Path(r) for r in run_dirs]


def worker_command(run_dir: Path, nproc: int = 1) -> list[str]:
    """The command that trains one prepared run directory (under torchrun when nproc > 1)."""
    if nproc == 1:
        return [sys.executable, "-m", "predroute.train.launch", str(run_dir)]
    return [
        sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
        "-m", "predroute.train.launch", str(run_dir),
    ]


def launch_local(run_dirs: Sequence[Path], nproc: int = 1, jobs: int = 1) -> list[Path]:
    """Train prepared runs as local subprocesses, at most `jobs` at a time; raises if one fails."""
    pending, running, failed = list(run_dirs), [], []
    try:
        while pending or running:
            while pending and len(running) < max(1, jobs):
                run = pending.pop(0)
                log = open(Path(run) / LOG, "ab")  # closed below, once the process has ended
                running.append((run, log, subprocess.Popen(worker_command(run, nproc), stdout=log, stderr=log)))
            time.sleep(0.2)
            for item in [r for r in running if r[2].poll() is not None]:
                running.remove(item)
                item[1].close()
                if item[2].returncode != 0:
                    failed.append(f"{item[0]} (exit {item[2].returncode}, see {Path(item[0]) / LOG})")
    except KeyboardInterrupt:  # a Ctrl-C at the terminal reached the workers too; a signal to us alone did not
        _interrupt_all([proc for _, _, proc in running])
        raise
    if failed:
        raise UserError("training failed for " + "; ".join(failed))
    return list(run_dirs)


def _interrupt_all(procs: list[subprocess.Popen], wait_s: float = 30.0) -> None:
    """SIGINT each worker still running and wait for it to stop (killing one that does not)."""
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    for proc in procs:
        try:
            proc.wait(timeout=wait_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class SlurmTrain:
    """The function each Slurm task runs: join the job's DDP group, train, requeue on pre-emption."""

    def __call__(self, run_dir: str) -> str:
        import submitit

        if submitit.JobEnvironment().num_tasks > 1:
            submitit.helpers.TorchDistributedEnvironment().export(set_cuda_visible_devices=False)
        from predroute.train.loop import run_config_path, train

        return str(train(load_config(run_config_path(run_dir)), run_dir))

    def checkpoint(self, run_dir: str):
        import submitit

        return submitit.helpers.DelayedSubmission(SlurmTrain(), run_dir)  # resumes from its checkpoint


def launch_slurm(run_dirs: Sequence[Path], nproc: int = 1, options: SlurmOptions = SlurmOptions()) -> list:
    """Submit prepared runs as one submitit job array; returns the submitit jobs (not awaited)."""
    import submitit

    folder = options.folder or str(Path(run_dirs[0]).resolve().parent / "slurm" / "%j")
    executor = submitit.AutoExecutor(folder=folder, cluster=options.cluster)
    params = dict(
        name="predroute-train", timeout_min=options.timeout_min, nodes=1, tasks_per_node=nproc,
        gpus_per_node=options.gpus_per_node, cpus_per_task=options.cpus_per_task,
        slurm_partition=options.partition, slurm_account=options.account, mem_gb=options.mem_gb,
    )
    executor.update_parameters(**{k: v for k, v in params.items() if v is not None})
    return executor.map_array(SlurmTrain(), [str(Path(r).resolve()) for r in run_dirs])


def main(argv: list[str] | None = None) -> int:
    """Worker entry point: `python -m predroute.train.launch RUN_DIR` trains RUN_DIR/config.json."""
    from predroute import interrupts
    from predroute.train.loop import run_config_path, train

    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m predroute.train.launch RUN_DIR", file=sys.stderr)
        return 2
    try:
        with interrupts.installed():
            train(load_config(run_config_path(args[0])), args[0])
    except UserError as err:
        print(f"predroute: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("predroute: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
