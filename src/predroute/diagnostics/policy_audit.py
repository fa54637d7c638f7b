"""Diagnostics of trained VLA policies (RQ3: Section 6, Appendix D.3-D.4, the VLA rows of Appendix C.1).

Public API (what `predroute study rq3` calls):

- `policy_credit(run_or_model, batches=None, layers=None, grid=4, seed=0, ...) -> dict`
  Same-region share of the forecast-loss gradient (Table D.3, Table C.1 VLA rows), its shuffled-route
  reference and the centered gradient rank, at the prefix input (layer 0: the main-camera tokens after
  the vision projection, before the prefix transformer) and at prefix layers l (the main-camera outputs
  of block l), through the one credit protocol of `diagnostics.credit` (`policy_terms` is the
  `Terms` closure of `VLAPolicy.credit_terms(..., layer=l)`). `batches`: [(obs, future)] with obs the
  keyword inputs {"images" (B, S, S, 3) uint8, "tokens" (B, L) int64, "state" (B, state_dim) normalized,
  "wrist" (B, S, S, 3) uint8} and future (B, S, S, 3) uint8; given a run directory and no batches, they
  come from the run's own training data (`credit_batches`). -> {"interface", "grid", "chance",
  "n_samples", "layers": {l: {"same_region_share", "shuffled_reference_share", "centered_grad_rank",
  "undefined_samples"}}}.
- `forecast_skill(run_or_model, batches=None, seed=0, ...) -> dict`
  The other instrument check behind D.3: how much of the future residual the forecast route predicts,
  scored with the training loss on the credit audit's frames against the copy forecast (no change) and
  the input-blind forecast (each target's mean residual), as skill = 1 - L_route / L_reference with a
  bootstrap interval over frames (`VLAPolicy.forecasts`: `vision_shuffled` against its true targets).
  `predroute audit forecast RUN [RUN ...] [--out DIR]` (`audit_forecast`) prints it as a table.
- `special_attention(policy, bank, rows=None, grid=4) -> {"same_region", "own_patch", "on_main"}`
  The instrument check behind D.3's special-token rows: per prefix block, where an M = N policy's
  special tokens attend over the main patches (`attention_shares` of the attention probabilities that
  `VLAPolicy.run_special(..., attention=[])` records): the share on their own patch's region (chance
  1/16) and on their own patch (chance 1/N). `benchmarks/special_attention.py` prints it for runs.
- `frame_bank(size, wrist, suites, conditions, ...) -> FrameBank`
  The probe frame bank shared by every checkpoint (Appendix D.4): seeded tabletop episodes of the
  unperturbed, `position` and `environment` conditions, `frames_per_episode` frames each, with the four
  probe targets. `save_bank` / `load_bank` keep it on disk (npz) so every process sees the same frames.
- `layer_features(policy, bank, layers=None) -> {l: (n, N, D)}`, `probe_scores(features, bank) ->
  {l: {probe: R^2}}` and `layer_probes(policy, bank, layers=None) -> {l: {probe: R^2}}` (both steps).
  Ridge probes (`diagnostics.probes.ridge_fit`, `r2_score`, `pooled`) on the main-camera tokens 4x4
  average-pooled; fitted on four of five task groups, scored on the held-out group; `condition`
  chooses the scored frames ("position" by default: Table D.4 is under object-position shift).
- `predroute audit probes RUN [RUN ...] [--bank BANK.npz] [--layers ...] [--condition position] [--out DIR]`
  (`audit_probes`): the layer probes of several checkpoints on one bank, as a table.
- `association(points, path=None, layer=None) -> dict`
  Pearson r with its Fisher interval (`stats.pearson_r`) between displacement R^2 and position-shift
  success over checkpoints [(name, r2, success)], and the scatter plot (`predroute.io.save_figure`).

Layers: 0 is the prefix input, l in 1..depth the output of prefix block l (before the final norm);
`default_layers(depth)` (probes) is the prefix input and every other layer (0, 2, 4, ..., as the paper
reads layers 2, 4, ..., 18); `credit_layers(depth)` stops at depth - 1, since the special tokens read
the main tokens only through the keys/values of blocks 1..depth (a special-token policy at layer depth
is a UserError).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
import tyro
from torch import Tensor

from predroute.errors import UserError

POLICY_PROBES = ("object_position", "object_to_gripper", "object_displacement", "eef_displacement")
CONDITIONS = ("none", "position", "environment")


def default_layers(depth: int) -> tuple[int, ...]:
    """The prefix input and every other prefix layer: (0, 2, 4, ..., depth or depth - 1)."""
    return (0, *range(2, depth + 1, 2))


def credit_layers(depth: int) -> tuple[int, ...]:
    """Default credit layers: the prefix input, every other layer and depth - 1 (the last one whose
    main-token outputs the special tokens read; the paper measures L17 of 18): (0, 2, 3) at depth 4."""
    return tuple(sorted({0, *range(2, depth, 2), depth - 1}))


def _check_layers(layers, depth: int, default=default_layers) -> tuple[int, ...]:
    layers = default(depth) if layers is None else tuple(int(x) for x in layers)
    bad = [x for x in layers if not 0 <= x <= depth]
    if bad or not layers:
        raise UserError(f"--layers {list(layers)}: expected prefix layers in 0..{depth} (0 = the prefix input)")
    return layers


# ----------------------------------------------------------------------------- credit (Table D.3)


def policy_terms(model, layer: int = 0, seed: int = 0):
    """`credit.Terms` of a VLAPolicy at prefix layer `layer`: (obs dict, future (B, S, S, 3)) ->
    (main tokens (B, N, D), per-target losses (B, Nt)). The global RNG (vision_shuffled's target
    permutation) is seeded by `seed` inside and restored after."""

    def terms(obs: dict, future):
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return model.credit_terms(**obs, future=future, layer=layer)

    return terms


def policy_run_data(run: str | Path) -> tuple:
    """(train config, tokenizer, norm stats) of a policy run directory or RUN/checkpoints/step_N (a
    checkpoint reads its run's); a UserError for a forecasting run."""
    from predroute.policies.normalize import load_norm_stats
    from predroute.policies.runner import run_and_weights
    from predroute.policies.tokenizer import WordTokenizer
    from predroute.train.presets import PolicyTrainConfig, load_config

    run = run_and_weights(run)[0]
    cfg = load_config(run / "config.json")
    if not isinstance(cfg, PolicyTrainConfig):
        raise UserError(f"{run / 'config.json'}: a forecasting run, not a policy run")
    return cfg, WordTokenizer.load(run), load_norm_stats(run)


def draw_demos(path, cfg, n: int, rng) -> list:
    """n demonstrations of one data file (all if it has fewer), drawn with `rng`, read at the run's
    camera size and cameras."""
    from predroute.data.hdf5 import describe, read_episodes

    infos = describe(path)
    pick = np.sort(rng.choice(len(infos), size=min(n, len(infos)), replace=False))
    return read_episodes(path, image_size=cfg.model.image_size, wrist=cfg.model.wrist, demos=[infos[i] for i in pick])


def credit_batches(run: str | Path, frames_per_suite: int = 60, episodes_per_suite: int = 20,
                   batch: int = 8, seed: int = 0) -> list[tuple[dict, np.ndarray]]:
    """[(obs, future)] batches from a policy run's own training data (Appendix D.3: unperturbed
    demonstration frames balanced over the suites): from each data file (one per tabletop suite, or
    the run's --data), `episodes_per_suite` demonstrations and `frames_per_suite` of their frames, drawn
    seeded, through the run's `PolicySampler` (its tokenizer and norm stats; future = frame t + h)."""
    from predroute.policies.data import PolicySampler, policy_data_paths

    cfg, tokenizer, stats = policy_run_data(run)
    rng = np.random.default_rng(seed)
    out: list[tuple[dict, np.ndarray]] = []
    for path in policy_data_paths(cfg):
        sampler = PolicySampler(draw_demos(path, cfg, episodes_per_suite, rng), cfg.model, tokenizer, stats, seed=seed)
        rows = sampler.clips[np.sort(rng.choice(len(sampler.clips), size=min(frames_per_suite, len(sampler.clips)),
                                                replace=False))]
        for start in range(0, len(rows), batch):
            b = sampler.batch(rows[start:start + batch])
            out.append((model_inputs(b), b["future"]))
    return out


def model_inputs(b: dict) -> dict:
    """A sampler batch -> `credit_terms` / `prefix_tokens` keyword inputs (tokens, state as tensors)."""
    obs = {"images": b["images"], "tokens": torch.as_tensor(b["tokens"]), "state": torch.as_tensor(b["state"])}
    if b.get("wrist") is not None:
        obs["wrist"] = b["wrist"]
    return obs


def forecasting_inputs(run_or_model, batches, what: str, lacks: str, frames_per_suite: int,
                       episodes_per_suite: int, batch: int, seed: int):
    """(VLAPolicy, [(obs, future)]) of a forecasting policy: a run directory is loaded and, without
    batches, gives its own `credit_batches`; the 'none' policy (it has no forecast `lacks`) or no batch is a
    UserError naming `what`."""
    model, name = run_or_model, what
    if isinstance(run_or_model, (str, Path)):
        from predroute.policies.runner import load_model

        model, name = load_model(run_or_model)[0], str(run_or_model)
    if not model.cfg.forecasts:
        raise UserError(f"{name}: the 'none' policy has no forecast {lacks}")
    if batches is None and model is not run_or_model:  # a run directory: its own frames
        batches = credit_batches(run_or_model, frames_per_suite, episodes_per_suite, batch, seed)
    if not batches:
        raise UserError(f"{what}: expected at least one (obs, future) batch")
    return model, batches


def policy_credit(run_or_model, batches: Sequence[tuple[dict, np.ndarray]] | None = None,
                  layers: Sequence[int] | None = None, grid: int = 4, seed: int = 0,
                  frames_per_suite: int = 60, episodes_per_suite: int = 20, batch: int = 8) -> dict:
    """Forecast credit through the VLA (Table D.3, Table C.1 VLA rows): see the module docstring.

    run_or_model: a policy run directory (or `RUN/checkpoints/step_N`) or a VLAPolicy. The `none`
    policy has no forecast loss: UserError. Shares and ranks are means over the samples whose regional
    gradients are defined (a static frame, all motion weights zero, has none: `undefined_samples`).
    """
    from predroute.diagnostics.credit_cli import audit_terms

    model, batches = forecasting_inputs(run_or_model, batches, "credit", "loss to attribute", frames_per_suite,
                                        episodes_per_suite, batch, seed)
    layers = _check_layers(layers, model.cfg.depth, credit_layers)
    per_layer = {}
    for layer in layers:
        a = audit_terms(policy_terms(model, layer, seed), batches, grid, seed)
        per_layer[layer] = {
            "same_region_share": a["share"].nanmean().item(),
            "shuffled_reference_share": a["shuffled"].nanmean().item(),
            "centered_grad_rank": a["rank"].nanmean().item(),
            "undefined_samples": int(a["share"].isnan().sum()),
        }
    return {"interface": model.cfg.interface, "grid": grid, "chance": 1 / grid**2,
            "n_samples": int(sum(len(f) for _, f in batches)), "layers": per_layer}


def audit_policy_run(run: Path, layers, frames_per_suite: int, episodes_per_suite: int, batch: int,
                     seed: int, grid: int, out: Path | None, as_json: bool) -> dict:
    """`predroute audit credit POLICY_RUN`: `policy_credit` on the run's data, printed and written
    (out/credit.json, out/credit.md)."""
    import os

    from predroute.io import atomic_json, atomic_text, check_writable, strict_json

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")) or 1)
    if out is not None:
        check_writable(Path(out) / "credit.json")
    result = {"source": str(run), **policy_credit(run, None, layers, grid, seed, frames_per_suite,
                                                  episodes_per_suite, batch)}
    table = credit_table({result["interface"]: result})
    if out is not None:
        atomic_json(Path(out) / "credit.json", result)
        atomic_text(Path(out) / "credit.md", table)
    print(strict_json(result) if as_json else table, end="" if not as_json else "\n")
    return result


def credit_table(results: dict[str, dict]) -> str:
    """Markdown Table D.3 (same-region share per layer) and the Table C.1 rank, one row per named
    `policy_credit` result (the layers of the first; a layer a result lacks prints n/a)."""
    first = next(iter(results.values()))
    layers = list(first["layers"])
    cols = " | ".join("Prefix" if int(x) == 0 else f"L{x}" for x in layers)
    fmt = lambda v: "n/a" if v is None or v != v else f"{v:.3f}"  # noqa: E731

    def rows(key: str) -> list[str]:
        return [f"| {name} | " + " | ".join(fmt(r["layers"].get(x, {}).get(key)) for x in layers) + " |"
                for name, r in results.items()]

    rule = "|---|" + "---:|" * len(layers)
    return "\n".join([f"| Same-region share | {cols} |", rule, *rows("same_region_share"), "",
                      f"| Centered gradient rank | {cols} |", rule, *rows("centered_grad_rank")]) + \
        f"\n\nChance {first['chance']:.4f}; samples: {', '.join(str(r['n_samples']) for r in results.values())}.\n"


# ----------------------------------------------------------------------------- forecast skill


def skill_losses(r_hat: Tensor, r: Tensor, eps: float = 1e-6) -> dict[str, np.ndarray]:
    """Per-frame motion-weighted losses (the training objective's, `objective.forecast_loss`) of three
    forecasts of targets r (n, T, D): the route's r_hat, the copy forecast (no change, 0) and the
    input-blind one (each target's mean residual over the n frames, the best forecast that does not
    read the scene) -> {"route", "copy", "blind"}: (n,) float64 each."""
    from predroute.objective import forecast_loss

    blind = r.mean(dim=0, keepdim=True).expand_as(r)
    return {name: forecast_loss(p.double(), r.double(), eps)[1].mean(dim=1).numpy()
            for name, p in (("route", r_hat), ("copy", torch.zeros_like(r)), ("blind", blind))}


def skill_summary(losses: dict[str, np.ndarray], seed: int = 0, n_boot: int = 2000) -> dict:
    """Skill = 1 - L_route / L_reference over the frames, with a 95% bootstrap interval over frames
    (`stats.bootstrap_ci`; the blind forecast held fixed). 1: the route predicts every residual; 0: it
    is no better than the reference; below 0: worse."""
    from predroute.stats.bootstrap import bootstrap_ci

    rows = np.stack([losses["route"], losses["copy"], losses["blind"]], axis=1)
    out = {f"{k}_loss": float(v.mean()) for k, v in losses.items()}
    for ref, col in (("blind", 2), ("copy", 1)):
        with np.errstate(invalid="ignore", divide="ignore"):  # a resample of still frames only: no skill (nan)
            est, lo, hi = bootstrap_ci(rows, statistic=lambda m, c=col: 1.0 - m[:, 0].mean() / m[:, c].mean(),
                                       n_boot=n_boot, seed=seed)
        out[f"skill_vs_{ref}"], out[f"skill_vs_{ref}_ci"] = float(est), [float(lo), float(hi)]
    return out


def forecast_skill(run_or_model, batches: Sequence[tuple[dict, np.ndarray]] | None = None, seed: int = 0,
                   frames_per_suite: int = 60, episodes_per_suite: int = 20, batch: int = 8) -> dict:
    """How much of the future residual a policy's forecast route predicts, in feature space: the
    instrument check behind Table D.3 (a route whose forecast reads nothing of its frame cannot have
    local credit). On the credit audit's frames (`credit_batches`: the run's own unperturbed training
    frames, balanced over suites), the route's forecasts are scored against their true targets
    (`VLAPolicy.forecasts`; `vision_shuffled` against the unpermuted ones) with the training loss, beside
    the copy forecast (no change) and the input-blind forecast (each target's mean residual over the
    frames). -> {"interface", "n_samples", "route_loss", "copy_loss", "blind_loss", "skill_vs_blind",
    "skill_vs_blind_ci", "skill_vs_copy", "skill_vs_copy_ci"}. `vision_shuffled` trained on permuted
    targets learns only the input-blind forecast, so its skill against the blind forecast is about 0: the floor a
    route that reads its frame must clear."""
    model, batches = forecasting_inputs(run_or_model, batches, "forecast skill", "route to score", frames_per_suite,
                                        episodes_per_suite, batch, seed)
    model.eval()
    pairs = [model.forecasts(**obs, future=future) for obs, future in batches]
    r_hat = torch.cat([p[0] for p in pairs]).to("cpu", torch.float32)
    r = torch.cat([p[1] for p in pairs]).to("cpu", torch.float32)
    return {"interface": model.cfg.interface, "n_samples": len(r),
            **skill_summary(skill_losses(r_hat, r, model.cfg.loss_eps), seed)}


def skill_table(results: dict[str, dict]) -> str:
    """Markdown: one row per named `forecast_skill` result."""
    def cell(r, key):
        lo, hi = r[f"{key}_ci"]
        return f"{r[key]:+.3f} [{lo:+.3f}, {hi:+.3f}]"

    lines = ["| Run | Interface | Frames | Route loss | Copy loss | Blind loss | Skill vs blind [95% CI] | "
             "Skill vs copy [95% CI] |", "|---|---|---:|---:|---:|---:|---|---|"]
    lines += [f"| {name} | {r['interface']} | {r['n_samples']} | {r['route_loss']:.5f} | {r['copy_loss']:.5f} | "
              f"{r['blind_loss']:.5f} | {cell(r, 'skill_vs_blind')} | {cell(r, 'skill_vs_copy')} |"
              for name, r in results.items()]
    return "\n".join(lines) + ("\n\nLosses: the training objective (motion-weighted l2) on the run's own unperturbed "
                               "training frames. Blind: each target's mean residual over those frames (what a route "
                               "that reads nothing of its frame can learn). Skill = 1 - route loss / reference loss.\n")


def audit_forecast(
    runs: Annotated[tuple[Path, ...], tyro.conf.Positional],
    frames_per_suite: int = 60,
    episodes_per_suite: int = 20,
    seed: int = 0,
    out: Path | None = None,
    json: bool = False,
) -> dict:
    """Forecast skill of policy runs: how much of the future residual each forecast route predicts.

    Args:
        runs: policy run directories (or RUN/checkpoints/step_N) of forecasting interfaces.
        frames_per_suite: unperturbed training frames per data file (as the credit audit's).
        episodes_per_suite: demonstrations per data file the frames are drawn from.
        seed: seed of the frame draw and of the bootstrap.
        out: folder for forecast.json and forecast.md.
        json: print the result as one JSON object.
    """
    import os

    from predroute.errors import check_number
    from predroute.io import atomic_json, atomic_text, check_writable, strict_json

    if not runs:
        raise UserError("audit forecast: expected at least one policy RUN directory")
    for flag, value in (("--frames-per-suite", frames_per_suite), ("--episodes-per-suite", episodes_per_suite)):
        check_number(flag, value, low=1, integer=True)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")) or 1)
    if out is not None:
        check_writable(Path(out) / "forecast.json")
    results = {}
    for run in runs:
        results[str(run)] = forecast_skill(run, None, seed, frames_per_suite, episodes_per_suite)
        if not json:
            print(f"forecast skill: {run}: {results[str(run)]['skill_vs_blind']:+.3f} against the blind forecast",
                  flush=True)
    if out is not None:
        from predroute.provenance import provenance

        atomic_json(Path(out) / "forecast.json", {"provenance": provenance(), "results": results})
        atomic_text(Path(out) / "forecast.md", skill_table(results))
    print(strict_json(results) if json else skill_table(results), end="\n" if json else "")
    return results


# ----------------------------------------------------------------------------- special-token attention


def attention_shares(weights: Tensor, n: int, grid: int = 4) -> dict[str, Tensor]:
    """Where M = N special tokens attend, per sample: weights (B, heads, N, Lk), one block's attention
    probabilities with the N main-camera patches at keys 0..N-1 (`VLAPolicy.run_special(attention=...)`).

    The head-mean attention of special token k on the main patches is split into the share on patch
    k's region of the grid x grid regions (`credit.region_index`; chance 1/grid^2 when spread evenly
    over the patches) and on patch k itself (chance 1/N), both relative to its attention on the main
    patches, then averaged over k. -> {"same_region", "own_patch", "on_main"}: (B,) float.
    """
    from predroute.diagnostics.credit import region_index

    if weights.ndim != 4 or weights.shape[2] != n or weights.shape[3] < n:
        raise ValueError(f"attention weights {tuple(weights.shape)}: expected (B, heads, {n}, >= {n})")
    region = region_index(n, grid).to(weights.device)
    same = (region[:, None] == region[None, :]).to(weights.dtype)  # (N, N)
    on_main = weights[..., :n].mean(1)  # (B, N special, N patches)
    total = on_main.sum(-1)
    return {"same_region": ((on_main * same).sum(-1) / total).mean(1),
            "own_patch": (torch.diagonal(on_main, dim1=1, dim2=2) / total).mean(1),
            "on_main": total.mean(1)}


def special_attention(policy, bank: FrameBank, rows: np.ndarray | None = None, grid: int = 4,
                      batch: int = 64) -> dict[str, list[float]]:
    """Per prefix block, the mean over `rows` of the bank (default: its unperturbed frames) of
    `attention_shares` of an M = N special-token policy (a PolicyRunner or a run directory): the
    instrument check behind Table D.3's special-token rows. The credit share of a route can leave
    chance only if its special tokens' attention does. -> {"same_region", "own_patch", "on_main"}:
    lists of depth floats."""
    runner = _as_runner(policy)
    model = runner.model
    n, m = model.cfg.num_patches, model.cfg.n_special
    if m != n:
        raise UserError(f"special attention needs an M = N special-token policy (special_full, anchored_full); "
                        f"this one ({model.cfg.interface}) has {m} special tokens for {n} patches")
    rows = np.nonzero(bank.condition == "none")[0] if rows is None else np.asarray(rows)
    if not len(rows):
        raise UserError("special attention: no frames (the bank has no unperturbed 'none' frames)")
    tokens, states = bank_inputs(runner, bank, rows, "special attention")
    sums = {key: torch.zeros(model.cfg.depth, dtype=torch.float64) for key in ("same_region", "own_patch", "on_main")}
    model.eval()
    with torch.no_grad():
        for start in range(0, len(rows), batch):
            idx, sl = rows[start:start + batch], slice(start, start + batch)
            wrist = bank.wrist[idx] if model.cfg.wrist else None
            main, _, _, kv, valid, pos = model._encode(bank.images[idx], tokens[sl], states[sl], wrist)
            weights: list[Tensor] = []
            model.run_special(model.interface.special(main.shape[0]), kv, valid, pos[1], attention=weights)
            for layer, w in enumerate(weights):
                for key, value in attention_shares(w.float(), n, grid).items():
                    sums[key][layer] += value.double().sum().cpu()
    return {key: (value / len(rows)).tolist() for key, value in sums.items()}


# ----------------------------------------------------------------------------- the frame bank


@dataclass
class FrameBank:
    """Probe frames shared by every checkpoint (Appendix D.4); n frames."""

    images: np.ndarray  # (n, S, S, 3) uint8 main camera at t
    wrist: np.ndarray | None  # (n, S, S, 3) uint8 eye-in-hand camera at t, or None
    instructions: np.ndarray  # (n,) str
    states: np.ndarray  # (n, state_dim) float32 raw proprioception (each policy normalizes it)
    targets: dict  # probe name -> (n, 2) float64, pixel quantities / image size
    group: np.ndarray  # (n,) int64 task group (task_id % n_groups)
    suite: np.ndarray  # (n,) str
    condition: np.ndarray  # (n,) str, one of CONDITIONS
    seed: int = 0

    def __len__(self) -> int:
        return len(self.images)


def _frame_targets(ep, ts: np.ndarray, horizon: int) -> dict[str, np.ndarray]:
    """The four probe targets (Appendix D.4) of the target object at frames ts, each (len(ts), 2)."""
    gt, size = ep.gt, np.array(ep.image_size, np.float64)
    obj = gt.object_centers_px[:, gt.target_index].astype(np.float64) / size  # (T, 2)
    eef = gt.eef_px.astype(np.float64) / size
    return {"object_position": obj[ts], "object_to_gripper": obj[ts] - eef[ts],
            "object_displacement": obj[ts + horizon] - obj[ts], "eef_displacement": eef[ts + horizon] - eef[ts]}


def frame_bank(size: int = 64, wrist: bool = True, suites: Sequence[str] = ("object", "spatial", "goal", "long"),
               conditions: Sequence[str] = CONDITIONS, episodes_per_task: int = 2, frames_per_episode: int = 8,
               horizon: int = 16, n_groups: int = 5, tasks_per_suite: int | None = None,
               seed: int = 0, grasp: str = "strict") -> FrameBank:
    """Build the probe bank once, seeded (Appendix D.4). For every suite, task and episode index, one
    scripted-expert episode per condition from the same seed (the perturbations draw from their own
    streams, so the three conditions share the base scene), `frames_per_episode` frames t drawn
    without replacement from 0..T-1-horizon. Task group = task_id % n_groups. conditions: "none" or
    perturbation specs NAME[:MAGNITUDE] (`tabletop.parse_perturbation`; the bank's `condition` keeps
    the spec as given). grasp: the world's grasp rule of the expert episodes (`World`)."""
    from predroute.data.tabletop import SUITES, generate_episode, parse_perturbation

    for name in suites:
        if name not in SUITES:
            raise UserError(f"bank suites: unknown suite {name!r}; expected some of {', '.join(sorted(SUITES))}")
    specs = {cond: parse_perturbation(cond) for cond in conditions}  # "position:1.5" -> (name, magnitude)
    rows: list[dict] = []
    for s_idx, suite in enumerate(suites):
        n_tasks = len(SUITES[suite]) if tasks_per_suite is None else min(tasks_per_suite, len(SUITES[suite]))
        for task in range(n_tasks):
            for i in range(episodes_per_task):
                ep_seed = int(np.random.SeedSequence([seed, s_idx, task, i]).generate_state(1)[0])
                for cond in conditions:
                    name, magnitude = specs[cond]
                    ep = generate_episode(suite, task, ep_seed, size=size, wrist=wrist, perturb=name,
                                          magnitude=magnitude if name else 1.0, grasp=grasp)
                    rows += _bank_rows(ep, suite, task % n_groups, cond, horizon, frames_per_episode,
                                       np.random.default_rng([seed, s_idx, task, i, conditions.index(cond)]))
    if not rows:
        raise UserError(f"frame bank: no episode longer than horizon {horizon}")
    return FrameBank(
        images=np.concatenate([r["images"] for r in rows]),
        wrist=np.concatenate([r["wrist"] for r in rows]) if wrist else None,
        instructions=np.concatenate([r["instructions"] for r in rows]),
        states=np.concatenate([r["states"] for r in rows]).astype(np.float32),
        targets={k: np.concatenate([r["targets"][k] for r in rows]) for k in POLICY_PROBES},
        group=np.concatenate([r["group"] for r in rows]), suite=np.concatenate([r["suite"] for r in rows]),
        condition=np.concatenate([r["condition"] for r in rows]), seed=seed,
    )


def _bank_rows(ep, suite: str, group: int, cond: str, horizon: int, k: int, rng) -> list[dict]:
    if len(ep) <= horizon:
        return []
    ts = np.sort(rng.choice(len(ep) - horizon, size=min(k, len(ep) - horizon), replace=False))
    n = len(ts)
    return [{"images": ep.agentview[ts], "wrist": None if ep.wrist is None else ep.wrist[ts],
             "instructions": np.array([ep.instruction] * n), "states": ep.state[ts],
             "targets": _frame_targets(ep, ts, horizon), "group": np.full(n, group, np.int64),
             "suite": np.array([suite] * n), "condition": np.array([cond] * n)}]


def save_bank(bank: FrameBank, path: str | Path) -> Path:
    """Write the bank to one .npz, atomically."""
    from predroute.io import atomic_npz

    arrays = {"images": bank.images, "instructions": bank.instructions.astype(str), "states": bank.states,
              "group": bank.group, "suite": bank.suite.astype(str), "condition": bank.condition.astype(str),
              "seed": np.array(bank.seed), **{f"target_{k}": v for k, v in bank.targets.items()}}
    if bank.wrist is not None:
        arrays["wrist"] = bank.wrist
    atomic_npz(path, arrays)
    return Path(path)


def load_bank(path: str | Path) -> FrameBank:
    """A bank written by `save_bank`."""
    path = Path(path)
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise UserError(f"{path}: not a frame bank written by save_bank ({err})") from None
    with z:
        missing = [k for k in ("images", "states", "group", *(f"target_{p}" for p in POLICY_PROBES)) if k not in z]
        if missing:
            raise UserError(f"{path}: frame bank without {', '.join(missing)}")
        return FrameBank(images=z["images"], wrist=z["wrist"] if "wrist" in z else None,
                         instructions=z["instructions"], states=z["states"],
                         targets={p: z[f"target_{p}"] for p in POLICY_PROBES}, group=z["group"],
                         suite=z["suite"], condition=z["condition"], seed=int(z["seed"]))


# ----------------------------------------------------------------------------- layer probes (D.4, D.5)


def _as_runner(policy):
    from predroute.policies.runner import PolicyRunner, load_policy

    return policy if isinstance(policy, PolicyRunner) else load_policy(policy)


def bank_inputs(runner, bank: FrameBank, rows, what: str) -> tuple[Tensor, Tensor]:
    """(tokens, normalized state inputs) of the bank's `rows` (an index array or slice) under the policy's
    own tokenizer and state normalization; a UserError (naming `what`) if the policy reads a wrist camera
    the bank lacks."""
    if runner.model.cfg.wrist and bank.wrist is None:
        raise UserError(f"{what}: this policy reads the wrist camera; the frame bank has none (build it with wrist=True)")
    tokens = torch.from_numpy(runner.tokenizer.encode([str(s) for s in bank.instructions[rows]]))
    # a state_history policy reads the bank's frames as episode starts (no change of state yet)
    states = torch.from_numpy(runner.state_inputs({"state": bank.states[rows], "state_before": bank.states[rows]}))
    return tokens, states


def layer_features(policy, bank: FrameBank, layers: Sequence[int] | None = None,
                   batch: int = 64) -> dict[int, Tensor]:
    """Main-camera tokens {l: (n, N, D) float32} of `policy` (a PolicyRunner or a run directory) on
    the bank; the policy's own tokenizer and state normalization."""
    runner = _as_runner(policy)
    model = runner.model
    layers = _check_layers(layers, model.cfg.depth)
    tokens, states = bank_inputs(runner, bank, slice(None), "probes")
    parts: dict[int, list[Tensor]] = {x: [] for x in layers}
    model.eval()
    for start in range(0, len(bank), batch):
        sl = slice(start, start + batch)
        out = model.prefix_tokens(bank.images[sl], tokens[sl], states[sl],
                                  bank.wrist[sl] if model.cfg.wrist else None, layers)
        for x in layers:
            parts[x].append(out[x].detach().to("cpu", torch.float32))
    return {x: torch.cat(parts[x]) for x in layers}


def probe_scores(features: dict[int, Tensor], bank: FrameBank, condition: str | None = "position",
                 exclude_suites: Sequence[str] = ("long",), pooled_side: int = 4) -> dict[int, dict[str, float]]:
    """Held-out-task R^2 {l: {probe: R^2}} of ridge probes on tokens features {l: (n, N, D)} (App. D.4).

    Each layer's grid is average-pooled to pooled_side x pooled_side (`probes.pooled`); one ridge
    (alpha of the pooled probes, `probes.RIDGE_ALPHA["position"]`) per held-out task group, fitted on
    every frame of the other groups, predicts all four targets (ridge is separable over outputs, so one
    fit serves every probe). R^2 (`probes.r2_score`, relative to the training mean) on the held-out
    group's frames of `condition` (None: every condition), per suite, averaged over the groups and then
    the suites; `exclude_suites` are fitted on but not scored (the paper leaves LIBERO-10 out, App. D.4).
    """
    from predroute.diagnostics.probes import RIDGE_ALPHA, pooled, r2_score, ridge_fit, ridge_predict

    Y = torch.from_numpy(np.concatenate([bank.targets[p] for p in POLICY_PROBES], axis=1))  # (n, 8)
    cols = np.cumsum([0] + [bank.targets[p].shape[1] for p in POLICY_PROBES])
    scored = np.ones(len(bank), bool) if condition is None else bank.condition == condition
    scored &= ~np.isin(bank.suite, list(exclude_suites))
    suites = [s for s in dict.fromkeys(bank.suite.tolist()) if s not in exclude_suites]
    groups = np.unique(bank.group)
    if len(groups) < 2 or not scored.any():
        raise UserError(f"probes: the bank needs two task groups and frames of condition {condition!r} "
                        f"outside {list(exclude_suites)}; it has groups {groups.tolist()}")
    out = {}
    for layer, feats in features.items():
        X = pooled(feats.to(torch.float64), pooled_side)
        per = {p: {s: [] for s in suites} for p in POLICY_PROBES}
        for g in groups:
            fit = torch.from_numpy(bank.group != g)
            W, b = ridge_fit(X[fit], Y[fit], RIDGE_ALPHA["position"])
            mean = Y[fit].mean(0)
            for s in suites:
                rows = torch.from_numpy((bank.group == g) & scored & (bank.suite == s))
                if int(rows.sum()) < 2:
                    continue
                pred = ridge_predict(X[rows], W, b)
                for k, p in enumerate(POLICY_PROBES):
                    c = slice(cols[k], cols[k + 1])
                    per[p][s].append(r2_score(Y[rows][:, c], pred[:, c], mean[c]))
        out[int(layer)] = {p: _mean_of_means(per[p].values()) for p in POLICY_PROBES}
    return out


def _mean_of_means(lists) -> float:
    means = [float(np.nanmean(v)) for v in lists if len(v) and np.isfinite(v).any()]
    return float(np.mean(means)) if means else float("nan")


def layer_probes(policy, bank: FrameBank, layers: Sequence[int] | None = None, condition: str | None = "position",
                 exclude_suites: Sequence[str] = ("long",), batch: int = 64) -> dict[int, dict[str, float]]:
    """{l: {probe: held-out-task R^2}} of one policy (PolicyRunner or run directory) on the bank
    (Tables D.4, D.5): `layer_features` then `probe_scores`."""
    return probe_scores(layer_features(policy, bank, layers, batch), bank, condition, exclude_suites)


def probe_table(scores: dict[str, dict[int, dict[str, float]]]) -> str:
    """Markdown: one row per (checkpoint, layer), one column per probe, of held-out-task R^2."""
    head = "| Checkpoint | Layer | " + " | ".join(POLICY_PROBES) + " |\n|---|---:|" + "---:|" * len(POLICY_PROBES)
    fmt = lambda v: "n/a" if v is None or v != v else f"{v:.3f}"  # noqa: E731
    rows = [f"| {name} | {'prefix' if int(layer) == 0 else layer} | " + " | ".join(fmt(s[p]) for p in POLICY_PROBES) + " |"
            for name, by_layer in scores.items() for layer, s in by_layer.items()]
    return "\n".join([head, *rows]) + "\n"


def audit_probes(
    runs: Annotated[tuple[Path, ...], tyro.conf.Positional],
    bank: Path | None = None,
    layers: tuple[int, ...] | None = None,
    condition: str = "position",
    episodes_per_task: int = 2,
    frames_per_episode: int = 8,
    bank_seed: int = 0,
    out: Path | None = None,
    json: bool = False,
) -> dict:
    """Held-out-task layer probes of policy runs on one shared frame bank (Appendix D.4, Tables D.4/D.5).

    Args:
        runs: policy run directories (or RUN/checkpoints/step_N), all probed on the same bank.
        bank: a frame bank .npz (`save_bank`); built from the first run's data size, wrist camera and
            horizon h (object displacement after h steps), and written there when missing.
        layers: prefix layers (0 = the prefix input; default the prefix input and every other layer).
        condition: the scored frames: none, position, environment or all (Table D.4: position).
        episodes_per_task: bank episodes per task and condition (a new bank only).
        frames_per_episode: bank frames per episode (a new bank only).
        bank_seed: seed of a new bank.
        out: folder for probes.json and probes.md.
        json: print the result as one JSON object.
    """
    import os

    from predroute.errors import check_number
    from predroute.io import atomic_json, atomic_text, check_writable, strict_json

    if not runs:
        raise UserError("audit probes: expected at least one policy RUN directory")
    for flag, value in (("--episodes-per-task", episodes_per_task), ("--frames-per-episode", frames_per_episode)):
        check_number(flag, value, low=1, integer=True)
    if condition not in (*CONDITIONS, "all"):
        raise UserError(f"--condition {condition!r}: expected one of {', '.join(CONDITIONS)} or all")
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")) or 1)
    if out is not None:
        check_writable(Path(out) / "probes.json")
    runners = {str(r): _as_runner(r) for r in runs}
    frames = _bank_for(runs[0], bank, episodes_per_task, frames_per_episode, bank_seed)
    scores = {name: layer_probes(r, frames, layers, None if condition == "all" else condition)
              for name, r in runners.items()}
    result = {"condition": condition, "n_frames": len(frames), "bank": None if bank is None else str(bank),
              "scores": scores}
    if out is not None:
        atomic_json(Path(out) / "probes.json", result)
        atomic_text(Path(out) / "probes.md", probe_table(scores))
    print(strict_json(result) if json else probe_table(scores), end="\n" if json else "")
    return result


def _bank_for(run: Path, path: Path | None, episodes_per_task: int, frames_per_episode: int, seed: int) -> FrameBank:
    """The bank at `path` if it exists; else one built for `run` (its data size, wrist, horizon and grasp
    rule), saved at path."""
    from predroute.policies.runner import run_and_weights
    from predroute.train.presets import load_config

    if path is not None and Path(path).is_file():
        return load_bank(path)
    cfg = load_config(run_and_weights(run)[0] / "config.json")
    frames = frame_bank(cfg.data_size, cfg.model.wrist, episodes_per_task=episodes_per_task,
                        frames_per_episode=frames_per_episode, horizon=cfg.model.horizon, seed=seed,
                        grasp=getattr(cfg, "grasp", "strict"))
    if path is not None:
        save_bank(frames, path)
    return frames


# ----------------------------------------------------------------------------- the association


def association(points: Sequence[tuple[str, float, float]], path: str | Path | None = None,
                layer: int | None = None, alpha: float = 0.05) -> dict:
    """Pearson r (Fisher-z interval, `stats.pearson_r`) between displacement R^2 and position-shift
    success over checkpoints (Section 6: r = 0.82 over 12 checkpoints at layer 12).

    points: [(checkpoint name, displacement R^2 at `layer`, position-shift success)], n >= 4.
    path: where the scatter plot goes (PNG, `io.save_figure`), or None.
    -> {"r", "low", "high", "n", "alpha", "layer", "points": [{"name", "r2", "success"}]}.
    """
    from predroute.stats import pearson_r

    names = [str(p[0]) for p in points]
    x = [float(p[1]) for p in points]
    y = [float(p[2]) for p in points]
    c = pearson_r(x, y, alpha)
    result = {"r": c.r, "low": c.low, "high": c.high, "n": c.n, "alpha": alpha, "layer": layer,
              "points": [{"name": n, "r2": a, "success": b} for n, a, b in zip(names, x, y, strict=True)]}
    if path is not None:
        plot_association(result, path)
    return result


def plot_association(result: dict, path: str | Path) -> None:
    """Scatter of success against displacement R^2, one labelled dot per checkpoint, r in the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from predroute.io import save_figure

    fig, ax = plt.subplots(figsize=(4.2, 3.4))
    pts = result["points"]
    ax.scatter([p["r2"] for p in pts], [p["success"] for p in pts], s=22)
    for p in pts:
        ax.annotate(p["name"], (p["r2"], p["success"]), fontsize=6, xytext=(3, 2), textcoords="offset points")
    where = "" if result.get("layer") is None else f" (layer {result['layer']})"
    ax.set_xlabel(f"object-displacement R^2{where}")
    ax.set_ylabel("position-shift success")
    level = int(round(100 * (1 - result["alpha"])))
    ax.set_title(f"r = {result['r']:.2f} [{result['low']:.2f}, {result['high']:.2f}] ({level}%), n = {result['n']}",
                 fontsize=9)
    save_figure(fig, path, bbox_inches="tight")
