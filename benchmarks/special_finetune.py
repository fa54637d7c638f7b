"""Can a trained policy's forecast route learn more with everything else frozen? (issue 15, Table D.3)

    python benchmarks/special_finetune.py RUN [RUN ...] [--steps 1500] [--lr 1e-3] [--batch 32]
        [--eval-every 250] [--demos 60] [--seed 0] [--out DIR]

The RQ3 `cpu` policies' M = N special-token routes forecast little of the future residual (`predroute
audit forecast`: skill about 0.1 against the scene-blind forecast, where the vision route has 0.33) and
their credit sits at chance. This asks whether that is the route's own optimization, within the preset's
4,000 steps, or what the frozen prefix offers it: starting from a trained run, only the route's own
parameters train (the special tokens and the prediction head; for `vision`, the head alone), on the
forecast loss alone (the training objective, motion-weighted l2), with the prefix, the vision tower and
its EMA target frozen, so the policy's actions are untouched. Every `--eval-every` steps it prints the
forecast skill (`policy_audit.forecast_skill`) and the same-region credit share at the prefix input and
the last credit layer (`policy_credit`) on the credit audit's frames (`credit_batches`, seed 0).

Training batches: `--demos` demonstrations per data file of the run (seeded), all their frames, through
the run's own `PolicySampler` (tokenizer, norm stats, future frame t + h). AdamW without weight decay at a
constant `--lr` after a 50-step warm-up: a fine-tune given the best chance, not the preset's schedule.
One torch thread (`OMP_NUM_THREADS`). Deterministic for a seed.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402


def load(run: str):
    from predroute.policies.runner import load_model

    model, _ = load_model(run)
    if not model.cfg.forecasts:
        raise SystemExit(f"{run}: the 'none' policy has no forecast route")
    return model


def sampler_for(run: str, demos: int, seed: int):
    """A `PolicySampler` over `demos` demonstrations per data file of the run, all their frames."""
    from predroute.diagnostics.policy_audit import draw_demos, policy_run_data
    from predroute.policies.data import PolicySampler, policy_data_paths

    cfg, tokenizer, stats = policy_run_data(run)
    rng = np.random.default_rng([seed, 7])
    episodes = [ep for path in policy_data_paths(cfg) for ep in draw_demos(path, cfg, demos, rng)]
    return PolicySampler(episodes, cfg.model, tokenizer, stats, seed=seed)


def measure(model, batches) -> dict:
    from predroute.diagnostics.policy_audit import credit_layers, forecast_skill, policy_credit

    last = credit_layers(model.cfg.depth)[-1]
    credit = policy_credit(model, batches, layers=[0, last])["layers"]
    skill = forecast_skill(model, batches)
    return {"skill_vs_blind": skill["skill_vs_blind"], "skill_ci": skill["skill_vs_blind_ci"],
            "credit_prefix": credit[0]["same_region_share"], f"credit_L{last}": credit[last]["same_region_share"]}


def finetune(run: str, steps: int, lr: float, batch: int, every: int, demos: int, seed: int) -> list[dict]:
    from predroute.diagnostics.policy_audit import credit_batches, model_inputs

    torch.manual_seed(seed)
    model = load(run)
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    trainable = list(model.interface.parameters())  # the special tokens (if any) and the prediction head
    for p in trainable:
        p.requires_grad_(True)
    n_train = sum(p.numel() for p in trainable)
    sampler = sampler_for(run, demos, seed)
    batches = credit_batches(run, 60, 20, 8, 0)
    opt = torch.optim.AdamW(trainable, lr=lr, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / 50))
    rows = [{"step": 0, "loss": None, **measure(model, batches)}]
    print(f"{run}: {model.cfg.interface}, {n_train:,} trainable parameters, {len(sampler.clips):,} training frames")
    print(f"  step {0:5d}: skill {rows[0]['skill_vs_blind']:+.3f}, credit {rows[0]['credit_prefix']:.3f} (prefix)",
          flush=True)
    train_cpu, losses = 0.0, []
    for step in range(1, steps + 1):
        t0 = time.process_time()
        b = sampler.batch(sampler.sample_clips(batch))
        obs = model_inputs(b)
        with torch.no_grad():
            main, _, out, kv, valid, pos = model._encode(obs["images"], obs["tokens"], obs["state"], obs.get("wrist"))
        per_target, _ = model.forecast_terms(main, b["future"], out, kv, valid, pos[1])
        loss = per_target.mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
        train_cpu += time.process_time() - t0
        if step % every == 0 or step == steps:
            row = {"step": step, "loss": float(np.mean(losses[-every:])), **measure(model, batches)}
            rows.append(row)
            extra = ", ".join(f"{k} {v:.3f}" for k, v in row.items() if k.startswith("credit"))
            print(f"  step {step:5d}: loss {row['loss']:.5f}, skill {row['skill_vs_blind']:+.3f}, {extra} "
                  f"({train_cpu / step:.2f} CPU s per training step)", flush=True)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--eval-every", type=int, default=250)
    p.add_argument("--demos", type=int, default=60, help="demonstrations per data file for the fine-tune")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="folder for finetune.json")
    a = p.parse_args()
    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]) or 1)
    from predroute.io import atomic_json
    from predroute.provenance import provenance

    results = {}
    for run in a.runs:  # written after each run, so a killed comparison keeps the runs it finished
        results[run] = finetune(run, a.steps, a.lr, a.batch, a.eval_every, a.demos, a.seed)
        if a.out:
            atomic_json(Path(a.out) / "finetune.json", {"provenance": provenance(), "args": vars(a), "results": results})
    print(json.dumps({r: rows[-1] for r, rows in results.items()}, indent=1))


if __name__ == "__main__":
    main()
