"""Bad inputs, interrupts and locked folders through the real command line (issue 18).

Every case runs `python -m predroute.cli ...` in a subprocess, as a user would, and must end with exit
status 2 (130 for an interrupt), exactly one `predroute: ...` line on stderr, no traceback, and every
file that was there before byte-identical afterwards (and nothing new, unless the case says so). The
table's subprocesses are all started at once by one fixture (each case has its own folder), so the
table costs about one interpreter start-up rather than one per case.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
TIMEOUT_S = 300  # per command: they take seconds, but a shared machine may give them little of its CPU
PARALLEL = 4  # table cases at once (several import torch: more only thrashes a small machine)


def cli_env(cache: Path) -> dict:
    path = os.pathsep.join(p for p in (str(SRC), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1", "PREDROUTE_CACHE": str(cache)}


def start(args: list[str], cwd: Path, cache: Path, **popen) -> subprocess.Popen:
    popen = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True, **popen}
    return subprocess.Popen([sys.executable, "-m", "predroute.cli", *args], cwd=cwd, env=cli_env(cache), **popen)


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under `folder` (relative path -> bytes)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def live_snapshot(folder: Path) -> dict[str, bytes]:
    """`snapshot` of a folder a running trainer writes to: a file that is gone by the time it is read (a
    checkpoint's temporary folder renamed into place, an old checkpoint pruned) is left out."""
    out = {}
    for where, _, names in os.walk(folder):  # os.walk skips a folder that vanishes while it is listed
        for name in names:
            p = Path(where) / name
            try:
                out[str(p.relative_to(folder))] = p.read_bytes()
            except FileNotFoundError:
                continue
    return dict(sorted(out.items()))


def assert_one_line(stderr: str, prefix: str = "predroute: error:") -> str:
    """stderr holds no traceback and exactly one `predroute:` line, which starts with `prefix`."""
    assert "Traceback" not in stderr and "Exception ignored" not in stderr, stderr
    ours = [line for line in stderr.splitlines() if line.startswith("predroute:")]
    assert len(ours) == 1 and ours[0].startswith(prefix), stderr
    return ours[0]


# ------------------------------------------------------------------------------------------ set-ups
def tiny_episodes(n: int = 3, T: int = 30, size: int = 32, seed: int = 0):
    from predroute.data.schema import Episode

    rng = np.random.default_rng(seed)
    return [Episode(agentview=rng.integers(0, 256, (T, size, size, 3), dtype=np.uint8),
                    actions=np.zeros((T, 7), np.float32), instruction=f"task {i}", task_id=i, suite="object")
            for i in range(n)]


def write_data(path: Path) -> Path:
    from predroute.data.hdf5 import write_episodes

    return write_episodes(path, tiny_episodes())


def some_file(d: Path) -> None:
    (d / "afile").write_bytes(b"not a folder\n")


def some_hdf5(d: Path) -> None:
    write_data(d / "data.hdf5")


def blocks_csv(d: Path) -> Path:
    path = d / "blocks.csv"
    path.write_text("block,condition,instruction,layout_id\nb0,id,pick up the cup,L0\nb1,blur,pick up the cup,L1\n")
    return path


def sheets_written(d: Path) -> None:
    from predroute.stats.protocol import write_sheets

    write_sheets(["base", "vision"], blocks_csv(d), trials=2, seed=0, out=d / "eval")


def latin1_trials(d: Path) -> None:
    sheets_written(d)
    (d / "trials.csv").write_bytes("block,slot,trial,success,notes\nb0,K,1,1,caf\xe9\n".encode("latin-1"))


def latin1_blocks(d: Path) -> None:
    (d / "blocks.csv").write_bytes("block,condition,instruction,layout_id\nb0,id,caf\xe9,L0\n".encode("latin-1"))


def nan_run(d: Path) -> None:
    """A finished run whose weights are NaN (what `--gamma nan` used to train)."""
    import torch
    from safetensors.torch import save_model

    from predroute.models.forecast import build_model
    from predroute.train.presets import get_preset, save_config

    cfg = get_preset("smoke")
    save_config(cfg, d / "run" / "config.json")
    model = build_model(cfg.model, seed=0)
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(float("nan"))
    (d / "run" / "final").mkdir()
    save_model(model, str(d / "run" / "final" / "model.safetensors"))


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    args: tuple[str, ...]  # after `predroute`; "{d}" is the case's own folder
    message: str  # a regex the one error line must match
    setup: Callable[[Path], None] | None = None
    creates: tuple[str, ...] = ()  # files the command may add (relative to the folder); all others are refused
    status: int = 2
    pipe_closed: bool = False  # stdout is a pipe whose reader has gone (`| head -n 1`)


SMOKE = ("train", "forecast", "--preset", "smoke")
GEN = ("data", "generate", "--episodes", "2", "--size", "16")
CASES = [
    Case("unknown command", ("bogus",), r"unknown command 'bogus'; expected one of: data generate"),
    Case("unknown subcommand", ("data", "bogus"), r"unknown command 'data bogus'; expected one of: data generate, data inspect"),
    Case("not a number", (*SMOKE, "--steps", "abc"), r"Error parsing --steps: no type matching INT .* --help\)$"),
    Case("unknown flag", (*SMOKE, "--bogus", "1"), r"Unrecognized options: --bogus, 1"),
    Case("missing required flags", ("protocol", "sheets", "--policies", "a", "b"),
         r"missing required option\(s\) --blocks, --out \(see predroute protocol sheets --help\)"),
    Case("gamma nan", (*SMOKE, "--gamma", "nan", "--out", "{d}/r"), r"--gamma nan: expected a finite number"),
    Case("lr inf", (*SMOKE, "--lr", "inf", "--out", "{d}/r"), r"--lr inf: expected a finite number"),
    Case("lr negative", (*SMOKE, "--lr", "-1", "--out", "{d}/r"), r"--lr -1.0: expected a value > 0"),
    Case("policy duplicate seeds", ("train", "policy", "--preset", "smoke", "--seeds", "1", "1"),
         r"--seeds 1 1: seed\(s\) 1 given more than once"),
    Case("duplicate seeds", (*SMOKE, "--seeds", "0", "0", "--jobs", "2", "--out", "{d}/r"),
         r"--seeds 0 0: seed\(s\) 0 given more than once"),
    Case("missing data", (*SMOKE, "--data", "bad/missing.hdf5", "--out", "D"), r"--data bad/missing.hdf5: no such file"),
    Case("out is a file", (*SMOKE, "--out", "{d}/afile"), r"afile is a file; expected a run folder", some_file),
    Case("out under a file", (*SMOKE, "--out", "{d}/afile/run"), r"afile is a file", some_file),
    Case("generate into a folder", (*GEN, "--out", "{d}"), r"is a folder; expected the path of the .hdf5 file"),
    Case("generate over a file", (*GEN, "--out", "{d}/afile"), r"afile: exists; choose another path, or add --force",
         some_file),
    Case("generate read-only", (*GEN, "--out", "/sys/predroute-test.hdf5"), r"/sys/predroute-test.hdf5: cannot write here"),
    Case("generate bad perturbation", (*GEN, "--perturb", "position:nan", "--out", "{d}/x.hdf5"),
         r"--perturb: magnitude of 'position' must be a finite number"),
    Case("inspect missing", ("data", "inspect", "{d}/none.hdf5"), r"none.hdf5"),
    Case("inspect | head", ("data", "inspect", "{d}/data.hdf5", "--out", "{d}/sheet.png"), "", some_hdf5,
         creates=("sheet.png",), status=141, pipe_closed=True),
    Case("sheets over a key", ("protocol", "sheets", "--policies", "base", "vision", "--blocks", "{d}/blocks.csv",
                               "--trials", "2", "--out", "{d}/eval"), r"already holds a blind key", sheets_written),
    Case("sheets --force, other key", ("protocol", "sheets", "--policies", "base", "vision", "--blocks",
                                       "{d}/blocks.csv", "--trials", "2", "--seed", "1", "--out", "{d}/eval",
                                       "--force"), r"belongs to other policies, blocks, trials, seed", sheets_written),
    Case("blocks not UTF-8", ("protocol", "sheets", "--policies", "a", "b", "--blocks", "{d}/blocks.csv", "--out",
                              "{d}/eval"), r"blocks.csv: not UTF-8 text \(byte \d+", latin1_blocks),
    Case("trials not UTF-8", ("protocol", "score", "{d}/trials.csv", "--key", "{d}/eval/key/key.json"),
         r"trials.csv: not UTF-8 text \(byte \d+", latin1_trials),
    Case("audit a NaN run", ("audit", "credit", "{d}/run"), r"non-finite weights .* the run diverged", nan_run),
    Case("audit read-only out", ("audit", "credit", "--init", "--preset", "smoke", "--out", "/sys/predroute-test"),
         r"/sys/predroute-test/credit.json: cannot write here"),
]


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory) -> dict[str, tuple]:
    """Run every case, PARALLEL at a time; (returncode, stderr, files before, files after, folder) each."""
    root = tmp_path_factory.mktemp("bad_inputs")
    pending, running, out = list(enumerate(CASES)), {}, {}
    while pending or running:
        while pending and len(running) < PARALLEL:
            i, case = pending.pop(0)
            d = root / f"case{i:02d}"
            d.mkdir()
            if case.setup is not None:
                case.setup(d)
            before = snapshot(d)
            proc = start([a.replace("{d}", str(d)) for a in case.args], d, root / "cache")
            if case.pipe_closed:
                proc.stdout.close()  # the reader went away before the first line was written
            running[case.name] = (proc, d, before, time.monotonic())
        time.sleep(0.02)
        for name, (proc, d, before, t0) in list(running.items()):
            if proc.poll() is None and time.monotonic() - t0 < TIMEOUT_S:
                continue
            if proc.poll() is None:
                proc.kill()
            _, stderr = proc.communicate()  # a closed stdout is left alone; the outputs fit the pipes
            out[name] = (proc.returncode, stderr if proc.returncode != -9 else "timed out", before, snapshot(d), d)
            del running[name]
    return out


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input_gives_one_line_and_changes_nothing(case: Case, outcomes):
    status, stderr, before, after, d = outcomes[case.name]
    assert status == case.status, stderr
    if case.pipe_closed:  # a closed pipe is not an error: quiet, as `cat` is
        assert stderr.strip() == "", stderr
    else:
        line = assert_one_line(stderr)
        assert re.search(case.message.replace("{d}", str(d)), line), line
    assert {k: v for k, v in after.items() if k in before} == before  # byte-identical
    assert set(after) - set(before) <= set(case.creates)


# Further values refused by the same checks, run in this process through `predroute.cli.main` (the same
# code path without a fresh interpreter, so that the table above stays small): (argv, error regex).
IN_PROCESS = [
    ((*SMOKE, "--batch-size", "0"), r"--batch-size 0: expected a value >= 1"),
    ((*SMOKE, "--warmup", "-3"), r"--warmup -3: expected a value >= 0"),
    ((*SMOKE, "--horizon", "0"), r"--horizon 0: expected a value >= 1"),
    ((*SMOKE, "--steps", "0"), r"--steps 0: expected a value >= 1"),
    ((*SMOKE, "--num-threads", "-1"), r"--num-threads -1: expected a value >= 0"),
    ((*SMOKE, "--checkpoint-every", "0"), r"--checkpoint-every 0: expected a value >= 1"),
    ((*SMOKE, "--interface", "aligned", "--gamma", "-0.5"), r"--gamma -0.5: expected a value >= 0"),
    (("train", "forecast", "--preset", "huge"), r"unknown preset 'huge'"),
    ((*SMOKE, "--nproc", "0"), r"--nproc 0 / --jobs 1: expected positive"),
    (("train", "policy", "--preset", "smoke", "--lr", "nan"), r"--lr nan: expected a finite number"),
    (("train", "policy", "--preset", "smoke", "--forecast-weight", "inf"), r"--forecast-weight inf: expected a finite number"),
    (("data", "generate", "--episodes", "0", "--out", "x.hdf5"), r"--episodes 0"),
    (("protocol", "sheets", "--policies", "a", "b", "--blocks", "blocks.csv", "--trials", "0", "--out", "e"),
     r"--trials: expected a value >= 1"),
    (("protocol", "score", "t.csv", "--key", "k.json", "--n-boot", "0"), r"--n-boot: expected a value >= 1"),
    (("audit", "credit", "--init", "--preset", "smoke", "--clips", "0"), r"--clips: expected a value >= 1"),
    (("audit", "credit", "--init", "--preset", "smoke", "--grid", "-2"), r"--grid: expected a value >= 1"),
]


@pytest.mark.parametrize(("argv", "message"), IN_PROCESS, ids=[" ".join(a[2:]) for a, _ in IN_PROCESS])
def test_numbers_out_of_range_are_one_line_in_process(argv, message, tmp_path, monkeypatch, capsys):
    from predroute.cli import main

    monkeypatch.chdir(tmp_path)
    blocks_csv(tmp_path)
    assert main(list(argv)) == 2
    assert re.search(message, assert_one_line(capsys.readouterr().err))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blocks.csv"]


# ------------------------------------------------------------------------------------------ interrupts
def wait_for(stream, marker: str, timeout_s: float = TIMEOUT_S) -> list[str]:
    """Lines read from `stream` up to and including the first that contains `marker`."""
    lines, t0 = [], time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        line = stream.readline()
        if not line:
            break
        lines.append(line)
        if marker in line:
            return lines
    raise AssertionError(f"no {marker!r} within {timeout_s} s: {''.join(lines)}")


def temporaries(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob(".*") if ".tmp" in p.name)


@pytest.mark.parametrize("delay_s", [0.3, 1.0])
def test_ctrl_c_stops_generate_leaving_the_old_file_and_no_temporary(tmp_path, delay_s):
    target = tmp_path / "episodes.hdf5"
    target.write_bytes(b"the user's earlier file\n")
    proc = start(["data", "generate", "--episodes", "400", "--size", "32", "--out", str(target), "--force"],
                 tmp_path, tmp_path / "cache")
    wait_for(proc.stderr, "generate object: 400 episodes")
    time.sleep(delay_s)  # inside the episode loop, writing HDF5 groups
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode == 130, stderr
    assert_one_line(stderr, "predroute: interrupted")
    assert "wrote" not in stdout
    assert target.read_bytes() == b"the user's earlier file\n"
    assert temporaries(tmp_path) == []


def test_a_killed_generate_leaves_a_temporary_that_the_next_run_removes(tmp_path):
    target = tmp_path / "episodes.hdf5"
    proc = start(["data", "generate", "--episodes", "400", "--size", "32", "--out", str(target)], tmp_path,
                 tmp_path / "cache")
    wait_for(proc.stderr, "generate object: 400 episodes")
    time.sleep(0.5)
    proc.kill()
    proc.communicate(timeout=TIMEOUT_S)
    left = temporaries(tmp_path)
    assert len(left) == 1 and left[0].name.startswith(".episodes.hdf5.") and not target.exists()
    again = start([*GEN, "--out", str(target)], tmp_path, tmp_path / "cache")
    stdout, stderr = again.communicate(timeout=TIMEOUT_S)
    assert again.returncode == 0, stderr
    assert f"predroute: removed {left[0]}, left by an interrupted run (process {proc.pid})" in stderr
    assert temporaries(tmp_path) == [] and target.is_file()


def test_ctrl_c_stops_training_and_a_second_trainer_is_refused(tmp_path):
    data = write_data(tmp_path / "data.hdf5")
    run = tmp_path / "run"
    args = [*SMOKE, "--steps", "100000", "--checkpoint-every", "2", "--data", str(data), "--out", str(run)]
    first = start(args, tmp_path, tmp_path / "cache")
    wait_for(first.stdout, "train run: starting at step 0 of 100000")
    second = start(args, tmp_path, tmp_path / "cache")
    _, stderr2 = second.communicate(timeout=TIMEOUT_S)
    assert second.returncode == 2
    line = assert_one_line(stderr2)
    assert f"already being trained by process {first.pid} on " in line
    while not list((run / "checkpoints").glob("step_*")):  # let it write a checkpoint first
        time.sleep(0.05)
    before = live_snapshot(run)  # the trainer is still writing checkpoints
    first.send_signal(signal.SIGINT)
    _, stderr = first.communicate(timeout=TIMEOUT_S)
    assert first.returncode == 130, stderr
    assert_one_line(stderr, "predroute: interrupted")
    assert temporaries(run) == []
    assert json.loads((run / "config.json").read_text(), parse_constant=lambda c: pytest.fail(c))["steps"] == 100000
    from predroute.train.checkpoint import list_checkpoints

    assert list_checkpoints(run) and all(str(p.relative_to(run)) + "/model.safetensors" in snapshot(run)
                                         for p in list_checkpoints(run))
    for name, data_ in before.items():  # checkpoints published before the signal are untouched
        if name.startswith("checkpoints/") and (run / name).exists():
            assert (run / name).read_bytes() == data_


# ------------------------------------------------------------------------------------------ run folders
def train_cli(args: list[str], cwd: Path) -> tuple[int, str, str]:
    proc = start(args, cwd, cwd / "cache")
    stdout, stderr = proc.communicate(timeout=TIMEOUT_S)
    return proc.returncode, stdout, stderr


def test_a_failed_start_does_not_claim_the_folder_and_paths_compare_resolved(tmp_path):
    write_data(tmp_path / "data.hdf5")
    status, _, stderr = train_cli([*SMOKE, "--data", "bad/missing.hdf5", "--out", "D"], tmp_path)
    assert status == 2 and not (tmp_path / "D").exists(), stderr
    status, _, stderr = train_cli([*SMOKE, "--data", "data.hdf5", "--out", "D"], tmp_path)  # the corrected command
    assert status == 0, stderr
    status, stdout, stderr = train_cli([*SMOKE, "--data", str(tmp_path / "data.hdf5"), "--out", "D"], tmp_path)
    assert status == 0 and "differ" not in stderr, stderr  # the same file, named absolutely: the same run


def test_non_finite_loss_stops_naming_the_step_with_finite_checkpoints(tmp_path):
    from safetensors.torch import load_file

    write_data(tmp_path / "data.hdf5")
    status, _, stderr = train_cli([*SMOKE, "--lr", "1e30", "--steps", "50", "--checkpoint-every", "1", "--data",
                                   "data.hdf5", "--out", "R"], tmp_path)
    assert status == 2
    assert re.match(r"predroute: error: step \d+: non-finite (loss|gradient)", assert_one_line(stderr))
    json.loads((tmp_path / "R" / "config.json").read_text(), parse_constant=lambda c: pytest.fail(c))
    for ckpt in (tmp_path / "R" / "checkpoints").glob("step_*"):
        assert all(v.isfinite().all() for v in load_file(str(ckpt / "model.safetensors")).values())
    assert not (tmp_path / "R" / "final").exists()


def test_resume_falls_back_to_the_previous_checkpoint_when_the_newest_is_truncated(tmp_path):
    from safetensors.torch import load_file

    from predroute.train import get_preset, train

    data = write_data(tmp_path / "data.hdf5")
    run = tmp_path / "R"  # 6 steps, checkpoints at 2 and 4: trained here, as the command would
    train(dataclasses.replace(get_preset("smoke"), data=str(data.resolve())), run)
    args = [*SMOKE, "--data", "data.hdf5", "--out", "R"]
    whole = load_file(str(run / "final" / "model.safetensors"))
    newest = run / "checkpoints" / "step_0000004" / "model.safetensors"
    newest.write_bytes(newest.read_bytes()[:100])  # cut short
    for p in (run / "final").iterdir():
        p.unlink()
    (run / "final").rmdir()
    status, _, stderr = train_cli(args, tmp_path)
    assert status == 0, stderr
    assert "predroute: checkpoint R/checkpoints/step_0000004 is unreadable" in stderr and "Traceback" not in stderr
    resumed = load_file(str(run / "final" / "model.safetensors"))
    assert resumed.keys() == whole.keys() and all((resumed[k] == whole[k]).all() for k in whole)  # bitwise


def test_help_shows_choices_not_none_and_says_why_audit_defaults_to_paper(tmp_path):
    status, stdout, _ = train_cli(["train", "forecast", "--help"], tmp_path)
    assert status == 0 and "{vision,special,aligned}" in stdout
    assert "None" not in stdout
    status, stdout, _ = train_cli(["audit", "credit", "--help"], tmp_path)
    assert status == 0 and "unlike `train`'s cpu" in " ".join(stdout.replace("│", " ").split())
