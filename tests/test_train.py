"""The training loop (issue 3 items 5-8): schedule, presets, config round trip, checkpoints and exact
resume after SIGKILL, caching of the generated data, the CLI and the launchers."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from predroute.errors import UserError
from predroute.train import checkpoint as ckpt
from predroute.train.data import data_path, tabletop_cache_path
from predroute.train.dist import DistEnv, shard
from predroute.train.launch import SlurmOptions, launch_local, launch_slurm, prepare_runs
from predroute.train.loop import load_run, train
from predroute.train.presets import PRESETS, get_preset, load_config, save_config
from predroute.train.schedule import build_scheduler, lr_factor, param_groups


@pytest.fixture(scope="module")
def shared_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


@pytest.fixture
def cache(shared_cache, monkeypatch):
    """A data cache private to this file (the smoke episodes are generated once for all its tests)
    and shared with the subprocesses a test starts (they inherit os.environ)."""
    monkeypatch.setenv("PREDROUTE_CACHE", str(shared_cache))
    return shared_cache


def smoke(**changes):
    return dataclasses.replace(get_preset("smoke"), **changes)


def final_weights(run: Path) -> dict[str, torch.Tensor]:
    return load_file(str(run / "final" / "model.safetensors"))


def metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_lr_schedule_warmup_then_cosine_to_zero():
    cfg = get_preset("paper")  # 200 warm-up steps of 4,000 (Table B.1)
    lrs = np.array([cfg.lr * lr_factor(k, cfg.warmup, cfg.steps) for k in range(cfg.steps + 1)])
    assert lrs[0] == pytest.approx(cfg.lr / cfg.warmup)  # the first step already moves
    assert lrs[cfg.warmup - 1] == pytest.approx(cfg.lr)  # warm-up ends at the peak
    assert lrs[cfg.warmup] == pytest.approx(cfg.lr)  # and the cosine starts there
    assert np.all(np.diff(lrs[: cfg.warmup]) > 0) and np.all(np.diff(lrs[cfg.warmup :]) < 0)
    assert lrs[cfg.warmup + (cfg.steps - cfg.warmup) // 2] == pytest.approx(cfg.lr / 2)
    assert 0 < lrs[cfg.steps - 1] < 1e-8  # the last step: cos(pi (S - 1 - W) / (S - W)) ~ -1
    assert lrs[cfg.steps] == pytest.approx(0.0, abs=1e-15)  # zero one past the end
    assert lr_factor(10, warmup=0, steps=20) == pytest.approx(0.5)  # no warm-up: pure cosine
    # the LambdaLR the loop builds follows lr_factor step by step
    small = dataclasses.replace(cfg, steps=20, warmup=5)
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=small.lr)
    sched = build_scheduler(opt, small)
    seen = []
    for _ in range(small.steps):
        seen.append(sched.get_last_lr()[0])  # the lr optimizer step k runs with
        opt.step()
        sched.step()
    assert seen == pytest.approx([small.lr * lr_factor(k, 5, 20) for k in range(20)])
    assert seen[4] == pytest.approx(small.lr) and sched.get_last_lr()[0] == pytest.approx(0.0, abs=1e-15)


def test_weight_decay_on_matrices_only():
    from predroute.models.forecast import build_model

    model = build_model(get_preset("smoke").model)
    decay, keep = param_groups(model, 0.05)
    assert decay["weight_decay"] == 0.05 and keep["weight_decay"] == 0.0
    names = {id(p): n for n, p in model.named_parameters()}
    decayed = {names[id(p)] for p in decay["params"]}
    kept = {names[id(p)] for p in keep["params"]}
    for name, module in model.named_modules():
        if isinstance(module, torch.nn.Linear) and module.weight.requires_grad:
            assert f"{name}.weight" in decayed
        if isinstance(module, torch.nn.LayerNorm) and module.weight is not None and module.weight.requires_grad:
            assert {f"{name}.weight", f"{name}.bias"} <= kept
    assert not any(p.ndim < 2 for p in decay["params"])  # no bias or norm parameter is decayed
    frozen = {n for n, p in model.named_parameters() if not p.requires_grad}
    assert frozen and not frozen & (decayed | kept)  # the EMA target is not optimised at all
    assert decayed | kept == {n for n, p in model.named_parameters() if p.requires_grad}


def test_optimizer_is_fused_on_the_cpu_and_its_checkpoint_keeps_how_it_steps():
    from predroute.models.forecast import build_model
    from predroute.train.schedule import build_optimizer

    cfg = get_preset("smoke")
    model = build_model(cfg.model, seed=0)
    fused = build_optimizer(model, cfg)
    assert all(g["fused"] for g in fused.param_groups)
    loop = torch.optim.AdamW(param_groups(model, cfg.weight_decay), lr=cfg.lr, betas=tuple(cfg.betas))
    frames = [torch.randint(0, 256, (2, cfg.data_size, cfg.data_size, 3), dtype=torch.uint8,
                            generator=torch.Generator().manual_seed(k)) for k in (1, 2)]
    params = [p for g in fused.param_groups for p in g["params"]]  # the loop's groups hold them in this order
    start = [p.detach().clone() for p in params]
    moves = []
    for opt in (fused, loop):  # one step each from the same weights and gradients
        for p, s in zip(params, start, strict=True):
            p.data.copy_(s)
        model.zero_grad()
        model(*frames)[0].backward()
        opt.step()
        moves.append([p.detach() - s for p, s in zip(params, start, strict=True)])
    for a, b in zip(*moves, strict=True):  # the same update up to rounding: a move p - s is quantized to the
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)  # ulp of p (1.2e-7 at |p| ~ 1); a step is of the order of lr (1e-3 peak)
    # a checkpoint written by an unfused optimizer (before fused became the default) resumes unfused
    resumed = build_optimizer(model, cfg)
    resumed.load_state_dict(loop.state_dict())
    assert not any(g["fused"] for g in resumed.param_groups)


def test_presets_and_bad_name(capsys):
    assert set(PRESETS) >= {"paper", "cpu", "smoke"}
    paper, cpu = get_preset("paper"), get_preset("cpu")
    assert (paper.batch_size, paper.steps, paper.data_episodes, paper.data_size) == (128, 4000, 500, 128)
    assert (paper.model.depth, paper.model.width, paper.model.heads) == (12, 192, 3)
    assert (paper.lr, paper.weight_decay, paper.warmup) == (1e-3, 0.05, 200)
    grid = lambda c: c.model.image_size // c.model.patch_size
    assert grid(paper) == grid(cpu) == 8 and cpu.batch_size == 64
    with pytest.raises(UserError, match="unknown preset 'nope'"):
        get_preset("nope")
    from predroute.cli import main

    assert main(["train", "forecast", "--preset", "nope"]) == 2
    assert "unknown preset 'nope'" in capsys.readouterr().err


def test_config_json_round_trip(tmp_path):
    cfg = dataclasses.replace(
        get_preset("cpu"), seed=3, data="/some/file.hdf5", betas=(0.8, 0.95), steps=17,
        model=dataclasses.replace(get_preset("cpu").model, interface="aligned", gamma=0.25, positions="rope"),
    )
    save_config(cfg, tmp_path / "config.json")
    back = load_config(tmp_path / "config.json")
    assert back == cfg and isinstance(back.betas, tuple)
    assert not list(tmp_path.glob(".*"))  # the temporary file was renamed away
    with pytest.raises(UserError, match="config.json"):
        load_config(tmp_path / "missing" / "config.json")


def test_shards_partition_the_global_batch():
    batch = np.arange(12)[:, None] * np.ones((1, 5), int)
    shards = [shard(batch, DistEnv(rank=r, world_size=3, local_rank=r, device=torch.device("cpu")))
              for r in range(3)]
    assert [len(s) for s in shards] == [4, 4, 4]
    np.testing.assert_array_equal(np.concatenate(shards), batch)


def test_generated_data_is_cached_by_key(tmp_path, monkeypatch):
    cache = tmp_path / "fresh-cache"
    monkeypatch.setenv("PREDROUTE_CACHE", str(cache))
    cfg = smoke()
    path = data_path(cfg)
    assert path == tabletop_cache_path("object", cfg.data_episodes, cfg.data_size, cfg.data_seed)
    assert path.is_file() and str(path).startswith(str(cache))
    from predroute.data.hdf5 import read_episodes

    episodes = read_episodes(path)
    assert len(episodes) == cfg.data_episodes and episodes[0].agentview.shape[1:] == (32, 32, 3)
    import predroute.train.data as tdata

    monkeypatch.setattr(tdata, "generate_tabletop", lambda *a: pytest.fail("regenerated a cached file"))
    assert data_path(cfg) == path
    assert tabletop_cache_path("object", 3, 32, 1) != path  # another data seed is another file
    with pytest.raises(UserError, match="--data"):
        data_path(smoke(data=str(cache / "nope.hdf5")))


def _start_slow_child(run: Path, log) -> subprocess.Popen:
    """Train `run` in a subprocess whose optimizer steps are slowed, so that a kill lands mid-run."""
    code = (
        "import sys, time, torch\n"
        "step = torch.optim.AdamW.step\n"
        "def slow(self, *a, **k):\n"
        "    time.sleep(0.15)\n"
        "    return step(self, *a, **k)\n"
        "torch.optim.AdamW.step = slow\n"
        "from predroute.train.launch import main\n"
        f"sys.exit(main([{str(run)!r}]))\n"
    )
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.Popen([sys.executable, "-c", code], env=env, stderr=log)


def test_sigkill_and_resume_is_bitwise_exact(tmp_path, cache, capsys):
    cfg = smoke(steps=10, checkpoint_every=3, keep_checkpoints=2)
    ref = train(cfg, tmp_path / "ref")
    run = tmp_path / "run"
    prepare_runs([cfg], [run])
    with open(tmp_path / "child.log", "wb") as log:
        child = _start_slow_child(run, log)
        deadline = time.time() + 600  # generous: under a heavy load the child's first checkpoint is slow
        while not ckpt.list_checkpoints(run) and time.time() < deadline and child.poll() is None:
            time.sleep(0.01)
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert child.returncode == -signal.SIGKILL, (tmp_path / "child.log").read_text()[-2000:]
    assert not (run / "final").exists(), "the kill must land mid-training"
    killed_at = int(ckpt.list_checkpoints(run)[-1].name.split("_")[1])
    assert 3 <= killed_at < cfg.steps
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"step": 99, "lo')  # as if the kill had cut a log line short
    capsys.readouterr()
    train(cfg, run)  # resumes from the newest checkpoint
    out = capsys.readouterr().out  # not a terminal: plain progress lines, not a bar
    assert f"train run: resuming at step {killed_at} of 10" in out and "train run: step 10/10, loss " in out
    a, b = final_weights(ref), final_weights(run)
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    assert [m["step"] for m in metrics(run)] == list(range(1, cfg.steps + 1))  # no duplicated lines
    assert [m["loss"] for m in metrics(run)] == [m["loss"] for m in metrics(ref)]
    assert not list(run.rglob(".*tmp-*"))
    assert [p.name for p in ckpt.list_checkpoints(run)] == ["step_0000006", "step_0000009"]  # keep 2


def test_finished_run_and_other_config(tmp_path, cache):
    cfg = smoke(steps=3)
    run = train(cfg, tmp_path / "run")
    model = load_run(run)
    assert not model.training
    saved = final_weights(run)
    state = model.state_dict()
    assert all(torch.equal(state[k], v) for k, v in saved.items())
    assert load_config(run / "config.json") == cfg
    log = metrics(run)
    assert [m["step"] for m in log] == [1, 2, 3]
    assert [m["lr"] for m in log] == pytest.approx([cfg.lr * lr_factor(k, cfg.warmup, 3) for k in range(3)])
    assert all(np.isfinite(m["loss"]) and m["time"] >= 0 for m in log)
    mtime = (run / "final" / "model.safetensors").stat().st_mtime_ns
    assert train(dataclasses.replace(cfg, log_every=5), run) == run  # finished: bookkeeping may differ
    assert (run / "final" / "model.safetensors").stat().st_mtime_ns == mtime
    with pytest.raises(UserError, match="fields lr differ"):
        train(dataclasses.replace(cfg, lr=2e-3), run)
    other = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, interface="special"))
    with pytest.raises(UserError, match="model.interface"):
        train(other, run)
    prepare_runs([cfg], [tmp_path / "unfinished"])
    with pytest.raises(UserError, match="final weights"):
        load_run(tmp_path / "unfinished")


def test_cli_forecast_overrides_the_preset(tmp_path, cache, capsys):
    from predroute.cli import main

    out = tmp_path / "cli"
    argv = ["train", "forecast", "--preset", "smoke", "--interface", "aligned", "--gamma", "0.5", "--steps", "2",
            "--batch-size", "4", "--seed", "5", "--horizon", "3", "--out", str(out)]
    assert main(argv) == 0
    cfg = load_config(out / "config.json")
    assert (cfg.model.interface, cfg.model.gamma, cfg.steps, cfg.batch_size, cfg.seed) == ("aligned", 0.5, 2, 4, 5)
    assert cfg.horizon == cfg.model.horizon == 3
    assert (out / "final" / "model.safetensors").is_file()
    assert str(out) in capsys.readouterr().out


def test_launchers_train_one_run_per_seed(tmp_path, cache):
    cfgs = [smoke(steps=2, seed=s) for s in (0, 1)]
    runs = prepare_runs(cfgs, [tmp_path / f"seed_{s}" for s in (0, 1)])
    launch_local(runs[:1])  # a local subprocess
    log = (runs[0] / "train.log").read_text()  # its output is a file: progress lines say where it is
    assert "train seed_0: starting at step 0 of 2" in log and "train seed_0: step 2/2, loss " in log, log
    (job,) = launch_slurm(runs[1:], options=SlurmOptions(cluster="debug", folder=str(tmp_path / "slurm")))
    assert Path(job.result()) == runs[1].resolve()  # submitit's debug cluster runs the job in-process
    a, b = final_weights(runs[0]), final_weights(runs[1])
    assert any(not torch.equal(a[k], b[k]) for k in a)  # the seeds differ
    assert load_config(runs[1] / "config.json").seed == 1


def test_resume_restores_the_shuffled_route_draws(tmp_path, cache):
    """The shuffled readout route draws its permutations from the model's own generator: a resume
    must restore it too (here in-process: a run dir holding only the step-2 checkpoint)."""
    model = dataclasses.replace(get_preset("smoke").model, readout_route="shuffle")
    cfg = smoke(model=model, steps=4, checkpoint_every=2)
    ref = train(cfg, tmp_path / "ref")
    run = tmp_path / "run"
    prepare_runs([cfg], [run])
    (run / "checkpoints").mkdir()
    shutil.copytree(ref / "checkpoints" / "step_0000002", run / "checkpoints" / "step_0000002")
    train(cfg, run)
    a, b = final_weights(ref), final_weights(run)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_tabletop_cache_is_keyed_by_the_scene_version(monkeypatch):
    """A cache written by older scenes (issue 17) is another file, never reused."""
    import predroute.data.tabletop.version as version

    now = tabletop_cache_path("object", 3, 32, 1)
    monkeypatch.setattr(version, "SCENE_VERSION", version.SCENE_VERSION - 1)
    assert tabletop_cache_path("object", 3, 32, 1) != now


def test_read_metrics_skips_blank_and_cut_lines(tmp_path):
    from predroute.eval.curve import step_minutes
    from predroute.train.loop import METRICS, read_metrics

    assert read_metrics(tmp_path) == [] and step_minutes(tmp_path) == {}  # no file, no records
    (tmp_path / METRICS).write_text('{"step": 10, "loss": 1.5, "time": 60.0}\n\n'
                                    '{"loss": 2.0}\n[1, 2]\n{"step": 20, "loss": 1.25, "time": 150.0}\n'
                                    '{"step": 30, "lo')
    assert [(r["step"], r["loss"]) for r in read_metrics(tmp_path)] == [(10, 1.5), (20, 1.25)]
    assert step_minutes(tmp_path) == {10: 1.0, 20: 2.5}
