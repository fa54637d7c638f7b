"""One training loop for every preset and both model families (Appendix B.1, Table B.1; Appendix D.1).

`train(cfg, out_dir)` trains a forecasting model (`TrainConfig`: future-feature prediction alone, each
step a global batch of clips (o_t, o_{t+h}) and one AdamW step on L_fut, Section 3.1) or a VLA policy
(`PolicyTrainConfig`: flow matching plus lambda L_fut, Section 6). Either way a step draws the model's
keyword inputs from its sampler, takes one AdamW step on `forward(**batch)`'s loss and then one EMA
step of the target encoder (`update_target`). The run directory holds

    config.json            the resolved TrainConfig (checked again on resume)
    metrics.jsonl          one line per `log_every` steps: step, loss, lr, time, scalar loss parts
    checkpoints/step_N/    model.safetensors + state.pt (optimizer, scheduler, sampler, RNG states)
    final/model.safetensors

Calling `train` again on a run directory with checkpoints resumes from the newest one; on the CPU
the resumed run ends bitwise equal to an uninterrupted one. Under `torchrun` (WORLD_SIZE > 1) the
same loop trains data-parallel (see `predroute.train.dist`); rank 0 writes every file.
"""

from __future__ import annotations

import json
import random
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_model
from tqdm.auto import tqdm

from predroute import interrupts
from predroute.errors import UserError
from predroute.io import strict_json, time_left
from predroute.train import checkpoint as ckpt
from predroute.train.data import data_path, load_episodes, prepare_frames
from predroute.train.dist import (
    DistEnv,
    barrier,
    broadcast,
    init_distributed,
    local_batch_size,
    mean,
    shard,
    shutdown,
)
from predroute.train.presets import TrainConfig, config_to_dict, load_config, save_config
from predroute.train.runlock import check_finite, hold_run
from predroute.train.schedule import build_optimizer, build_scheduler

CONFIG = "config.json"
PENDING = "config.pending.json"  # what `launch.prepare_runs` hands a worker before its run has started
METRICS = "metrics.jsonl"
PLAIN_EVERY_S = 30.0  # off a terminal: at most one progress line per this many seconds
# fields that change bookkeeping only, so a run may resume with other values of them
RUNTIME_FIELDS = ("device", "num_threads", "log_every", "checkpoint_every", "keep_checkpoints")


def train(cfg: TrainConfig, out_dir: str | Path) -> Path:
    """Train `cfg` into the run directory `out_dir` (created, or resumed from its newest checkpoint).

    Returns the run directory. A run directory whose `final/` exists is returned as it is.
    """
    if cfg.num_threads > 0:
        torch.set_num_threads(cfg.num_threads)
    env = init_distributed(cfg.device)
    try:
        return _train(cfg, Path(out_dir), env)
    finally:
        shutdown(env)


def _train(cfg: TrainConfig, run: Path, env: DistEnv) -> Path:
    local_batch_size(cfg.batch_size, env)  # fail early when the global batch does not split evenly
    check_config(run, cfg)
    if ckpt.final_weights(run).is_file():
        return run
    recipe = _recipe(cfg)
    with hold_run(run, env):  # one trainer per folder; a folder a failed start made is removed again
        check_config(run, cfg)  # again under the lock: another process may have started it meanwhile
        if env.is_main:
            ckpt.clean_partial(run)
            data = recipe.data(cfg)  # rank 0 generates the cached data first; the others then read it
        barrier(env)
        seed_everything(cfg.seed)
        model, sampler = recipe.setup(cfg, data if env.is_main else recipe.data(cfg), run, env)
        model = model.to(env.device)
        optimizer = build_optimizer(model, cfg)
        scheduler = build_scheduler(optimizer, cfg)
        if env.is_main:
            write_config_once(run, cfg)  # only now: the data are read and the model is built (issue 18)
        start, elapsed = _resume(run, env, model, optimizer, scheduler, sampler)
        if env.is_main:
            _truncate_metrics(run, start)
        _run_steps(cfg, run, env, model, optimizer, scheduler, sampler, start, elapsed)
        if env.is_main:
            ckpt.save_final(run, model)
        barrier(env)
    return run


def write_config_once(run: Path, cfg: TrainConfig) -> None:
    """Write RUN/config.json when it is not there yet (it is what a resume is checked against); the
    launcher's hand-over file (`PENDING`) is removed once the config is in place."""
    if not (run / CONFIG).is_file():
        save_config(cfg, run / CONFIG)
    (run / PENDING).unlink(missing_ok=True)


def run_config_path(run: str | Path) -> Path:
    """The config a worker trains: RUN/config.json of a started run, else the launcher's hand-over."""
    run = Path(run)
    return run / CONFIG if (run / CONFIG).is_file() or not (run / PENDING).is_file() else run / PENDING


class _Forecast:
    """What the loop needs of a forecasting run (Appendix B.1): its data, model and clip sampler."""

    @staticmethod
    def data(cfg: TrainConfig) -> Path:
        return data_path(cfg)

    @staticmethod
    def setup(cfg: TrainConfig, path: Path, run: Path, env: DistEnv):
        from predroute.data.clips import ClipSampler, episode_split
        from predroute.models.forecast import build_model

        episodes = load_episodes(path, cfg.data_size)
        train_ids, _ = episode_split(len(episodes))
        model = build_model(cfg.model, seed=cfg.seed)
        model.route_shard = (env.rank, env.world_size)  # shuffled routes: this rank's block of global draws
        model.prepare(prepare_frames(episodes, train_ids, cfg.prepare_frames, cfg.seed))
        return model, ClipSampler(episodes, cfg.horizon, train_ids, seed=cfg.seed)


class _Policy:
    """What the loop needs of a policy run (Appendix D.1): demonstrations of every task, the VLA, its
    sampler; the tokenizer and norm stats are written into the run directory beside config.json."""

    @staticmethod
    def data(cfg) -> list[Path]:
        from predroute.policies.data import policy_data_paths

        return policy_data_paths(cfg)

    @staticmethod
    def setup(cfg, paths: list[Path], run: Path, env: DistEnv):
        from predroute.policies.data import setup_policy

        return setup_policy(cfg, paths, run, env.is_main)


def _recipe(cfg: TrainConfig):
    """The model family a config trains: one loop, two recipes (a model's `forward(**batch)`,
    its sampler's `batch(rows)` and its `update_target()` are all the loop calls)."""
    return _Policy if getattr(cfg, "kind", "forecast") == "policy" else _Forecast


def seed_everything(seed: int) -> None:
    """Seed the python, numpy and torch global generators for every draw the step may make.

    The model's initialisation has its own seed (`build_model(cfg, seed)`); the clip sampler and
    the shuffled routes own generators too; these global ones cover anything else (e.g. dropout).
    """
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def config_differences(run: Path, cfg: TrainConfig) -> list[str]:
    """The fields (dotted, runtime fields left out) in which the run directory's saved config differs
    from `cfg`; [] when it has none saved yet."""
    if not (run / CONFIG).is_file():
        return []
    saved = _flat(config_to_dict(load_config(run / CONFIG)))
    wanted = _flat(config_to_dict(cfg))
    return sorted(k for k in set(saved) | set(wanted)
                  if k not in RUNTIME_FIELDS and not _same_value(k, saved.get(k), wanted.get(k)))


def _same_value(field: str, a, b) -> bool:
    """Field values equal; paths (data, a frozen teacher's) compared resolved, so one file named
    relatively and absolutely is the same run (a relative path resolved against this working folder)."""
    if a == b or not (isinstance(a, str) and isinstance(b, str)):
        return a == b
    if field in ("data", "init_vision"):
        return Path(a).expanduser().resolve() == Path(b).expanduser().resolve()
    if field == "model.target":
        (ka, _, pa), (kb, _, pb) = a.partition(":"), b.partition(":")
        return ka == kb and bool(pa) and Path(pa).expanduser().resolve() == Path(pb).expanduser().resolve()
    return False


def is_finished_run_of(run: Path, cfg: TrainConfig) -> bool:
    """Whether `run` holds the final weights of a run trained with `cfg` (up to runtime fields)."""
    return ckpt.final_weights(run).is_file() and (run / CONFIG).is_file() and not config_differences(run, cfg)


def check_config(run: Path, cfg: TrainConfig) -> None:
    """A run directory trains one config: refuse to resume it with another."""
    differ = config_differences(run, cfg)
    if differ:
        raise UserError(
            f"{run / CONFIG}: this run directory was started with another config (fields {', '.join(differ)} "
            "differ); resume it with the same settings or choose a new --out"
        )


def _flat(config: dict) -> dict:
    """{"model": {"interface": ...}} -> {"model.interface": ...}, so messages name the exact field."""
    out = {}
    for key, value in config.items():
        if isinstance(value, dict):
            out.update({f"{key}.{k}": v for k, v in value.items()})
        else:
            out[key] = value
    return out


def _resume(run, env, model, optimizer, scheduler, sampler) -> tuple[int, float]:
    """Load the newest readable checkpoint, if any, into everything; returns (completed steps, seconds
    so far). An unreadable newest one falls back to the one before (`checkpoint.load_latest`)."""
    found = broadcast([str(p) for p in ckpt.list_checkpoints(run)], env)  # every rank tries the same ones
    loaded = ckpt.load_latest([Path(p) for p in found], model)
    if loaded is None:
        return 0, 0.0
    state = loaded[1]
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    sampler.load_state_dict(state["sampler"])
    ckpt.set_rng_state(state["rng"])
    if state.get("route_generator") is not None:
        model.route_generator.set_state(state["route_generator"])
    return int(state["step"]), float(state["elapsed"])


def read_metrics(run: str | Path) -> list[dict]:
    """The records of RUN/metrics.jsonl in order; blank lines and a line a kill cut short (not JSON, or
    without a step) are left out. No file gives no records."""
    path = Path(run) / METRICS
    records = []
    for line in path.read_text().splitlines() if path.is_file() else []:
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and isinstance(record.get("step"), int):
            records.append(record)
    return records


def _truncate_metrics(run: Path, step: int) -> None:
    """Drop RUN/metrics.jsonl's lines past the resume point (written by the killed run after its last
    checkpoint), and a last line the kill may have cut short."""
    if not (run / METRICS).is_file():
        return
    keep = [strict_json(r) for r in read_metrics(run) if r["step"] <= step]
    ckpt.atomic_write_text(run / METRICS, "".join(line + "\n" for line in keep))


def _wrap(model: torch.nn.Module, env: DistEnv) -> torch.nn.Module:
    """DDP over the ranks; static_graph lets parameters that an interface leaves unused stay unused."""
    if env.world_size == 1:
        return model
    ids = [env.device.index] if env.device.type == "cuda" else None
    return torch.nn.parallel.DistributedDataParallel(model, device_ids=ids, static_graph=True)


def draw_batch(sampler, batch_size: int, env: DistEnv) -> dict[str, torch.Tensor]:
    """This rank's share of the next global batch: the model's keyword inputs as tensors on the device
    (forecast: uint8 (B / world, H, W, 3) frames obs_t and obs_th at t and t + h).

    Every rank draws the same `batch_size` clip rows (same sampler, same seed, same call count) and
    reads the inputs of its own contiguous block of rows only (`predroute.train.dist`).
    """
    clips = shard(sampler.sample_clips(batch_size), env)  # (B / world, 2) [episode, t]
    return {k: torch.from_numpy(x).to(env.device) for k, x in sampler.batch(clips).items()}


def train_step(net, model, optimizer, scheduler, batch: dict, step: int = 0):
    """One optimizer step on a batch of the model's keyword inputs; returns (loss, loss_dict).

    Order as in I-JEPA: the loss forward/backward through `net` (the model, or its DDP wrapper, which
    averages the gradients over ranks), the AdamW and scheduler steps, then the EMA target step on
    the updated online weights (`model.update_target`). A non-finite loss or gradient stops the run
    before the optimizer step, naming `step` (`runlock.check_finite`).
    """
    loss, loss_dict = net(**batch)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    check_finite(step, loss, model)
    optimizer.step()
    scheduler.step()
    model.update_target()
    return loss, loss_dict


def _run_steps(cfg, run, env, model, optimizer, scheduler, sampler, start: int, elapsed: float) -> None:
    net = _wrap(model, env)
    model.train()
    bar = tqdm(total=cfg.steps, initial=start, desc=f"train {run.name}", disable=None if env.is_main else True)
    # off a terminal (a log file, a worker, Slurm) the bar is off: plain lines instead, one per log record
    # at most every PLAIN_EVERY_S seconds, so a log shows where a run is
    lines = env.is_main and bar.disable
    if lines:
        print(f"train {run.name}: {'resuming at' if start else 'starting at'} step {start} of {cfg.steps}",
              flush=True)
    began = last_line = time.perf_counter()
    t0 = began - elapsed  # the run's clock, across resumes
    for step in range(start, cfg.steps):
        lr = scheduler.get_last_lr()[0]
        batch = draw_batch(sampler, cfg.batch_size, env)
        interrupts.check()  # a Ctrl-C that a finalizer swallowed stops the run here
        loss, loss_dict = train_step(net, model, optimizer, scheduler, batch, step=step + 1)
        done = step + 1
        if done % cfg.log_every == 0 or done == cfg.steps:
            record = _record(done, loss, loss_dict, lr, time.perf_counter() - t0, env)
            bar.set_postfix(loss=f"{record['loss']:.4g}", lr=f"{lr:.2e}")
            if lines and (time.perf_counter() - last_line >= PLAIN_EVERY_S or done == cfg.steps):
                last_line = time.perf_counter()
                print(_progress_line(run.name, done - start, done, cfg.steps, record, last_line - began), flush=True)
            if env.is_main:
                with open(run / METRICS, "a") as f:
                    f.write(strict_json(record) + "\n")
        if done % cfg.checkpoint_every == 0 and done < cfg.steps and env.is_main:
            state = _state(done, model, optimizer, scheduler, sampler, time.perf_counter() - t0)
            ckpt.save_checkpoint(run, done, model, state, cfg.keep_checkpoints)
        bar.update(1)
    bar.close()


def _progress_line(name: str, steps: int, done: int, total: int, record: dict, seconds: float) -> str:
    """'train NAME: step 700/1000, loss 0.0552, 0.75 s/step, about 4 min left', the rate from the
    `steps` this process took in `seconds`."""
    rate = seconds / max(1, steps)
    return f"train {name}: step {done}/{total}, loss {record['loss']:.4g}, {rate:.2f} s/step, {time_left((total - done) * rate)}"


def _record(step: int, loss, loss_dict: dict, lr: float, seconds: float, env: DistEnv) -> dict:
    """One metrics.jsonl line: the loss averaged over ranks (the global-batch loss) and scalar parts."""
    record = {"step": step, "loss": mean(float(loss.detach()), env), "lr": lr, "time": round(seconds, 3)}
    for key, value in loss_dict.items():
        if isinstance(value, (int, float)) or (torch.is_tensor(value) and value.numel() == 1):
            record[key] = mean(float(value), env)
    if "per_target" in loss_dict:  # (B_local, N): the clips this rank actually trained on
        record["local_batch"] = int(loss_dict["per_target"].shape[0])
    return record


def _state(step: int, model, optimizer, scheduler, sampler, seconds: float) -> dict:
    generator = getattr(model, "route_generator", None)  # the shuffled routes' own draws
    return {
        "step": step,
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "sampler": sampler.state_dict(),
        "rng": ckpt.rng_state(),
        "elapsed": seconds,
        "route_generator": generator.get_state() if generator is not None else None,
    }


def load_run(run_dir: str | Path) -> torch.nn.Module:
    """The ForecastModel of a finished run, final weights loaded, in eval mode."""
    from predroute.models.forecast import build_model

    run = Path(run_dir)
    cfg = load_config(run_config_path(run))
    weights = ckpt.final_weights(run)
    if not weights.is_file():
        raise UserError(f"{weights}: no final weights (has the run in {run} finished? train it again to resume)")
    model = build_model(cfg.model)
    try:
        load_model(model, str(weights), strict=True)
    except Exception as err:  # noqa: BLE001 - a damaged file raises safetensors' or torch's own kinds
        raise UserError(f"{weights}: unreadable final weights ({str(err).splitlines()[0][:160]})") from None
    bad = [name for name, p in model.state_dict().items() if p.is_floating_point() and not torch.isfinite(p).all()]
    if bad:
        raise UserError(f"{weights}: non-finite weights ({bad[0]} and {len(bad) - 1} more): the run diverged; "
                        "train it again with a lower --lr")
    return model.eval()
