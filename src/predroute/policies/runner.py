"""A trained policy as the closed-loop evaluator drives it (the batched Policy protocol of `predroute.eval`).

`load_policy(run_dir)` reads `config.json`, `final/model.safetensors`, `tokenizer.json` and
`norm_stats.json` and returns a `PolicyRunner`: `act(obs)` tokenizes the instructions, normalizes the
state, samples one action chunk per live episode in one batched forward (the prefix once, then
`num_steps` Euler steps of the expert) and returns it in LIBERO's delta end-effector units, clipped to
[-1, 1]. `precision="bf16"` runs that forward under bfloat16 autocast (matrix products and attention in
bf16, norms and the Euler sum in fp32), as openpi serves pi0; it is faster on CPUs with bf16 matrix
units but not the fp32 policy bit for bit (`docs/results/eval_speed/`), so it is an opt-in of the
evaluation. `precision="int8"` runs an int8 copy of the model instead (`quantize.quantized`: the
transformers' projections in 8-bit integers, one scale per token, so batch composition still changes
nothing), the lever on CPUs with int8 dot-product units (VNNI) but no bf16 ones; also an opt-in, also
not bit for bit. The flow's initial noise of each episode is drawn from a generator seeded by (episode
seed, step), so a batched rollout and one episode at a time see the same noise (paired evaluation);
`noise_scale` multiplies it (0: the deterministic flow from zero, a "temperature" benchmarks measure).

A policy trained with `state_history` k also reads the state k steps earlier. The runner remembers
each episode's state from its previous call (keyed by episode seed; `reset` forgets it), so it must
replan every k steps; an episode's first call uses its own state (no change yet). Callers that hold
the earlier state themselves (teacher forcing) pass it as obs["state_before"].

A `privileged` policy (oracle perception, an instrument) also reads obs["bodies"], (B, BODIES * 4)
`normalize.body_features` of the simulator's bodies. The evaluator's observations never carry them
(a policy sees what its cameras see); `benchmarks/policy_privileged.py --vla RUN` adds them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from predroute.errors import UserError, check_number
from predroute.policies.config import BODIES, PRECISIONS
from predroute.policies.normalize import load_norm_stats, normalizers, with_history
from predroute.policies.tokenizer import WordTokenizer

NOISE_STREAM = 0x5EED  # keeps the evaluation noise apart from any other use of the episode seed


def episode_noise(seeds: np.ndarray, steps: np.ndarray, shape: tuple[int, int]) -> torch.Tensor:
    """(B, H, A) standard normal noise, sample b from a generator seeded by (seeds[b], steps[b])."""
    out = []
    for seed, t in zip(np.asarray(seeds).tolist(), np.asarray(steps).tolist(), strict=True):
        g = torch.Generator().manual_seed(int(np.random.SeedSequence([NOISE_STREAM, seed, t]).generate_state(1)[0]))
        out.append(torch.randn(shape, generator=g))
    return torch.stack(out)


class PolicyRunner:
    """A VLAPolicy with its tokenizer and norm stats behind the evaluator's `reset` / `act`."""

    def __init__(self, model, tokenizer: WordTokenizer, norm_stats: dict, name: str = "policy",
                 replan: int | None = None, num_steps: int | None = None, precision: str = "fp32",
                 noise_scale: float = 1.0, cameras: bool = True):
        cfg = model.cfg
        if not cameras and cfg.blind:
            raise UserError("cameras off: this policy is blind (it has no camera tokens to mask out)")
        if precision not in PRECISIONS:
            raise UserError(f"precision: expected one of {', '.join(PRECISIONS)}, got {precision!r}")
        replan = cfg.action_horizon // 2 if replan is None else replan  # 8 of 16 by default
        if not 1 <= replan <= cfg.action_horizon:
            raise UserError(f"replan: expected 1..{cfg.action_horizon} (the action horizon), got {replan}")
        if precision == "int8":
            from predroute.policies.quantize import quantized

            model = quantized(model)
        self.model, self.tokenizer = model.eval(), tokenizer
        self.actions, self.states = normalizers(norm_stats)
        self.name, self.replan, self.num_steps = name, int(replan), num_steps
        check_number("noise_scale", noise_scale, low=0)
        self.precision, self.device_type = precision, next(model.parameters()).device.type
        self.noise_scale = float(noise_scale)  # 1: pi0's standard-normal start; 0: a deterministic flow
        self.cameras = bool(cameras)  # False: every camera token masked out (as keys, and in the rotary count)
        # a blind policy, or any policy with its cameras off, reads no camera: the wrist is not rendered for it
        self.image_size, self.wrist = cfg.image_size, cfg.wrist and not cfg.blind and self.cameras
        self.horizon = cfg.action_horizon
        self.privileged = bool(cfg.privileged)  # its obs must carry "bodies" (oracle perception, an instrument)
        if cfg.state_history and self.replan != cfg.state_history:
            raise UserError(f"replan {self.replan}: this policy reads the state {cfg.state_history} steps back "
                            f"(state_history), so it replans every {cfg.state_history} steps")
        self._before: dict[int, tuple[int, np.ndarray]] = {}  # episode seed -> (step, raw state)

    def reset(self, seeds: np.ndarray) -> None:
        """New episodes: forget the remembered states of these seeds (state_history only)."""
        for seed in np.asarray(seeds).reshape(-1).tolist():
            self._before.pop(int(seed), None)

    def state_inputs(self, obs: dict) -> np.ndarray:
        """(B, state_inputs) normalized state token inputs: with the history a state_history policy reads,
        and the bodies a privileged one reads."""
        state = self.proprio_inputs(obs)
        if not self.privileged:
            return state
        if "bodies" not in obs:
            raise UserError(f"policy {self.name}: trained with --privileged True (oracle perception), it reads "
                            "the simulator's bodies, which an evaluation's observations never carry; evaluate "
                            "it with `python benchmarks/policy_privileged.py --vla RUN`")
        bodies, want = np.asarray(obs["bodies"], np.float32), (len(state), BODIES * 4)
        if bodies.shape != want:
            raise UserError(f"policy {self.name}: obs['bodies'] has shape {bodies.shape}, expected {want} "
                            "(normalize.body_features)")
        return np.concatenate([state, bodies], axis=1)

    def proprio_inputs(self, obs: dict) -> np.ndarray:
        """(B, state_dim or 2 * state_dim) normalized state, with its change where state_history is set."""
        now = np.asarray(obs["state"], np.float32)
        k = self.model.cfg.state_history
        if not k:
            return self.states(now)
        if "state_before" in obs:
            before = np.asarray(obs["state_before"], np.float32)
        else:
            seeds, steps = np.asarray(obs["seed"]).tolist(), np.asarray(obs["t"]).tolist()
            before = now.copy()  # an episode's first call: no change yet
            for i, (seed, t) in enumerate(zip(seeds, steps, strict=True)):
                if int(t) == 0:
                    continue
                if int(seed) not in self._before:
                    raise UserError(f"policy: episode seed {seed} at step {t} without its state {k} steps "
                                    "before (the runner sees every episode from step 0, or obs['state_before'])")
                step, before[i] = self._before[int(seed)]
                if int(t) - step != k:
                    raise UserError(f"policy: episode seed {seed} called at steps {step} and {t}; this policy "
                                    f"reads the state {k} steps back, so it must be called every {k} steps")
            self._before.update({int(seed): (int(t), state.copy()) for seed, t, state in zip(seeds, steps, now, strict=True)})
        return with_history(self.states(now), self.states(before))

    @torch.inference_mode()
    def act(self, obs: dict) -> np.ndarray:
        """Batched obs (the evaluator's protocol) -> (B, H, 7) float32 actions in [-1, 1]."""
        cfg = self.model.cfg
        b = len(obs["instruction"])
        tokens = torch.from_numpy(self.tokenizer.encode(list(obs["instruction"])))
        state = torch.from_numpy(self.state_inputs(obs))
        noise = episode_noise(obs["seed"], obs["t"], (self.horizon, cfg.action_dim))
        if self.noise_scale != 1.0:
            noise = noise * self.noise_scale
        wrist = obs.get("wrist") if self.wrist else None
        if self.wrist and wrist is None:
            raise UserError("policy: this policy reads the wrist camera; the environment gave none")
        with torch.autocast(self.device_type, dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            cameras, images = (None, obs["agentview"]) if self.cameras else (torch.zeros(b, dtype=torch.bool), None)
            out = self.model.sample_actions(images, tokens, state, noise, wrist, self.num_steps, cameras)
        actions = self.actions.inverse(out.float().cpu().numpy().reshape(b, self.horizon, cfg.action_dim))
        return np.clip(actions, -1.0, 1.0).astype(np.float32)


def run_and_weights(path: str | Path) -> tuple[Path, Path]:
    """(run directory, weights file) of a run directory (its final weights) or of one of its checkpoints
    (`RUN/checkpoints/step_N`, for learning curves of a run still training)."""
    from predroute.train import checkpoint as ckpt

    path = Path(path)
    if path.parent.name == ckpt.CHECKPOINTS and path.name.startswith("step_"):
        return path.parent.parent, path / ckpt.WEIGHTS
    return path, ckpt.final_weights(path)


def load_model(run_dir: str | Path):
    """(VLAPolicy with final weights, in eval mode; its PolicyTrainConfig) of a finished policy run, or of
    a checkpoint directory `RUN/checkpoints/step_N`."""
    from safetensors.torch import load_model as load_weights

    from predroute.policies.model import build_policy
    from predroute.train.presets import PolicyTrainConfig, load_config

    run, weights = run_and_weights(run_dir)
    cfg = load_config(run / "config.json")
    if not isinstance(cfg, PolicyTrainConfig):
        raise UserError(f"{run / 'config.json'}: a forecasting run, not a policy run (train one with "
                        "`predroute train policy`)")
    if not weights.is_file():
        raise UserError(f"{weights}: no final weights (has the run in {run} finished? train it again to resume)")
    model = build_policy(cfg.model)
    load_weights(model, str(weights), strict=True)
    return model.eval(), cfg


def load_policy(run_dir: str | Path, replan: int | None = None, num_steps: int | None = None,
                device: str = "cpu", precision: str = "fp32", noise_scale: float = 1.0,
                cameras: bool = True) -> PolicyRunner:
    """The evaluator's policy for a finished run directory (`predroute train policy --out RUN`)."""
    model, _ = load_model(run_dir)
    run, weights = run_and_weights(run_dir)
    name = run.name if weights.parent.name == "final" else f"{run.name}@{weights.parent.name}"
    return PolicyRunner(model.to(device), WordTokenizer.load(run), load_norm_stats(run), name=name,
                        replan=replan, num_steps=num_steps, precision=precision,
                        noise_scale=noise_scale, cameras=cameras)
