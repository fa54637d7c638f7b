"""`predroute data compare A B`: the image statistics a forecasting encoder feels, side by side (issue 17).

Both inputs are LIBERO-layout files or folders, read with the project's readers and area-resized
to `size` x `size`. Per source: the moving-pixel fraction of clips (the decoder diagnostic's moving
mask, mean absolute RGB change above 0.08 between o_t and o_{t+h}, Appendix B.3), the mean temporal
change, episode lengths, the number of objects (from `gt/`), per-channel colour mean and standard
deviation, saturation, the radially averaged power spectrum (its log-log slope and band energies)
and, for tabletop files only, image-area fractions of the robot, the objects and the receptacle,
measured from the renderer's id masks by replaying the recorded actions (LIBERO files carry no masks).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from predroute.data.clips import clip_starts
from predroute.data.schema import Episode
from predroute.diagnostics.decoder import moving_mask
from predroute.errors import UserError
from predroute.provenance import git_commit

HORIZON = 24  # the paper's forecast horizon h (Appendix B.1)
THRESHOLD = 0.08  # the moving-pixel threshold of the decoder diagnostic (Appendix B.3)
BANDS = ((1, 4), (4, 8), (8, 16), (16, 32))  # spatial-frequency bands (cycles per image) of the spectrum


def moving_fractions(frames: np.ndarray, horizon: int = HORIZON, threshold: float = THRESHOLD,
                     starts: np.ndarray | None = None) -> np.ndarray:
    """frames (T, H, W, 3) uint8 -> (n,) moving-pixel fraction of each clip (o_t, o_{t+h}) for t in starts
    (default every t with t + h < T)."""
    t = np.arange(max(len(frames) - horizon, 0)) if starts is None else np.asarray(starts, np.int64)
    if len(t) == 0:
        return np.zeros(0)
    a = torch.from_numpy(frames[t]).permute(0, 3, 1, 2).float() / 255
    b = torch.from_numpy(frames[t + horizon]).permute(0, 3, 1, 2).float() / 255
    return moving_mask(a, b, threshold).float().mean((1, 2)).double().numpy()


def mean_change(frames: np.ndarray, horizon: int = HORIZON) -> float:
    """Mean absolute RGB change |o_{t+h} - o_t| in [0, 1] over every clip of one episode."""
    if len(frames) <= horizon:
        return float("nan")
    f = frames.astype(np.float32) / 255
    return float(np.abs(f[horizon:] - f[:-horizon]).mean())


def radial_spectrum(images: np.ndarray) -> np.ndarray:
    """images (N, H, H, 3) uint8 -> (H // 2,) mean power of the grey image's 2-D FFT by integer radius
    (cycles per image, index 0 = DC), averaged over images; each image's mean is removed first."""
    n, h, w = images.shape[:3]
    if h != w:
        raise UserError(f"images {h}x{w}: the power spectrum needs square frames")
    g = images.astype(np.float64).mean(-1) / 255
    g = g - g.mean((1, 2), keepdims=True)
    p = (np.abs(np.fft.fft2(g)) ** 2).mean(0) / (h * w)
    f = np.fft.fftfreq(h) * h
    r = np.rint(np.hypot(*np.meshgrid(f, f, indexing="ij"))).astype(np.int64)
    keep = r < h // 2
    return np.bincount(r[keep], p[keep], h // 2) / np.maximum(np.bincount(r[keep], minlength=h // 2), 1)


def spectrum_slope(spec: np.ndarray) -> float:
    """Least-squares slope of log power against log radius over radii 2 .. H/2 - 1 (natural images: about -2)."""
    k = np.arange(2, len(spec))
    ok = spec[k] > 0
    return float(np.polyfit(np.log(k[ok]), np.log(spec[k][ok]), 1)[0])


def band_energies(spec: np.ndarray) -> dict[str, float]:
    """Share of the non-DC power in each band [lo, hi) of `BANDS` (cycles per image)."""
    total = float(spec[1:].sum())
    return {f"{lo}-{hi}": float(spec[lo:min(hi, len(spec))].sum() / total) if total > 0 else float("nan")
            for lo, hi in BANDS if lo < len(spec)}


def colour_stats(images: np.ndarray) -> dict[str, list[float] | float]:
    """images (N, H, W, 3) uint8 -> per-channel mean and std in [0, 1] and mean HSV saturation."""
    x = images.astype(np.float64) / 255
    mx, mn = x.max(-1), x.min(-1)
    sat = np.where(mx > 0, (mx - mn) / np.maximum(mx, 1e-12), 0.0)
    return {"mean_rgb": x.mean((0, 1, 2)).tolist(), "std_rgb": x.std((0, 1, 2)).tolist(),
            "saturation": float(sat.mean())}


def sample_frames(episodes: list[Episode], n: int, seed: int) -> np.ndarray:
    """(n', H, W, 3) frames drawn uniformly over all frames of all episodes without replacement."""
    index = [(e, t) for e in range(len(episodes)) for t in range(len(episodes[e]))]
    pick = np.sort(np.random.default_rng(seed).choice(len(index), min(n, len(index)), replace=False))
    return np.stack([episodes[index[k][0]].agentview[index[k][1]] for k in pick])


def tabletop_areas(episodes: list[Episode], n_episodes: int, every: int = 4) -> dict[str, float] | None:
    """Mean image-area fractions of the robot (gripper and arm), the objects and the receptacle(s), from
    the renderer's id masks, replaying the recorded actions of up to `n_episodes` tabletop episodes
    (every `every`-th frame). None when the episodes are not unperturbed tabletop ones of this code."""
    from predroute.data.tabletop import SUITES, TabletopEnv
    from predroute.data.tabletop.render import GRIPPER_ID

    chosen = [e for e in episodes if e.meta.get("suite") in SUITES and "seed" in e.meta and "layout" in e.meta
              and not e.meta.get("perturb")]  # the reader replaces meta["source"] with the file's path
    if not chosen:
        return None
    acc = {"robot": [], "objects": [], "receptacle": []}
    for ep in chosen[:n_episodes]:
        env = TabletopEnv(ep.meta["suite"], ep.meta["task_id"], size=ep.image_size[0])
        if not np.array_equal(env.reset(ep.meta["seed"])["agentview"], ep.agentview[0]):
            return None  # rendered by other scene code (or resized): these masks would not be its masks
        rec = np.array([k + 1 for k, b in enumerate(env.world.bodies) if b.inner is not None])
        for t in range(len(ep)):
            if t % every == 0:
                ids = env.ids
                acc["robot"].append(float((ids == GRIPPER_ID).mean()))
                body = (ids > 0) & (ids != GRIPPER_ID)
                is_rec = np.isin(ids, rec)
                acc["receptacle"].append(float(is_rec.mean()))
                acc["objects"].append(float((body & ~is_rec).mean()))
            if t + 1 < len(ep):
                env.step(ep.actions[t])
    return {k: float(np.mean(v)) for k, v in acc.items()}


def source_stats(episodes: list[Episode], clips: int, seed: int, area_episodes: int = 8) -> dict:
    """Every statistic of one source (episodes already at the comparison size)."""
    if not episodes:
        raise UserError("compare: a source holds no episodes")
    rng = np.random.default_rng(seed)
    rows = clip_starts(episodes, HORIZON)
    if len(rows) == 0:
        raise UserError(f"compare: no episode is longer than h = {HORIZON} frames")
    rows = rows[np.sort(rng.choice(len(rows), min(clips, len(rows)), replace=False))]
    moving = np.concatenate([moving_fractions(episodes[e].agentview, starts=rows[rows[:, 0] == e, 1])
                             for e in np.unique(rows[:, 0])])
    frames = sample_frames(episodes, 400, seed)
    spec = radial_spectrum(frames)
    lengths = np.array([len(e) for e in episodes])
    n_obj = [len(e.gt.object_names) for e in episodes if e.gt is not None]
    return {
        "episodes": len(episodes), "image_size": list(episodes[0].image_size),
        "moving_fraction": {"mean": float(moving.mean()), "median": float(np.median(moving)), "clips": len(moving)},
        "mean_change": float(np.nanmean([mean_change(e.agentview) for e in episodes])),
        "length": {"mean": float(lengths.mean()), "min": int(lengths.min()), "max": int(lengths.max())},
        "objects": float(np.mean(n_obj)) if n_obj else None,
        "colour": colour_stats(frames),
        "spectrum": {"slope": spectrum_slope(spec), "bands": band_energies(spec), "power": spec.tolist()},
        "areas": tabletop_areas(episodes, area_episodes),
    }


TOLERANCE = {"moving_fraction": 0.25, "spectrum_slope": 0.3}  # relative, absolute


def agreement(a: dict, b: dict) -> dict[str, bool]:
    """Whether source a agrees with the reference b within `TOLERANCE`."""
    mf_a, mf_b = a["moving_fraction"]["mean"], b["moving_fraction"]["mean"]
    return {"moving_fraction": bool(abs(mf_a - mf_b) <= TOLERANCE["moving_fraction"] * mf_b),
            "spectrum_slope": bool(abs(a["spectrum"]["slope"] - b["spectrum"]["slope"]) <= TOLERANCE["spectrum_slope"])}


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, list):
        return " / ".join(f"{x:.3f}" for x in v)
    return f"{v:.3f}" if isinstance(v, float) else str(v)


def table_rows(stats: dict[str, dict]) -> list[tuple[str, list]]:
    """(statistic, one value per source) rows of the side-by-side table."""
    def get(path):
        out = []
        for s in stats.values():
            v = s
            for key in path:
                v = None if v is None else v.get(key)
            out.append(v)
        return out
    rows = [("episodes", get(["episodes"])), ("episode length mean", get(["length", "mean"])),
            ("episode length min", get(["length", "min"])), ("episode length max", get(["length", "max"])),
            (f"moving-pixel fraction h={HORIZON}, mean", get(["moving_fraction", "mean"])),
            (f"moving-pixel fraction h={HORIZON}, median", get(["moving_fraction", "median"])),
            (f"mean abs RGB change over h={HORIZON}", get(["mean_change"])), ("objects (gt)", get(["objects"])),
            ("RGB mean", get(["colour", "mean_rgb"])), ("RGB std", get(["colour", "std_rgb"])),
            ("saturation", get(["colour", "saturation"])), ("power-spectrum log-log slope", get(["spectrum", "slope"]))]
    rows += [(f"spectrum power share {b} cyc/img", get(["spectrum", "bands", b]))
             for b in next(iter(stats.values()))["spectrum"]["bands"]]
    rows += [(f"area fraction: {k} (tabletop id masks only)", get(["areas", k])) for k in ("robot", "objects", "receptacle")]
    return rows


def markdown(stats: dict[str, dict], reference: str, size: int) -> str:
    """The side-by-side table, the tolerance and each source's agreement with `reference`."""
    names = list(stats)
    lines = [f"Image statistics at {size}x{size} (`predroute data compare`; moving mask: mean abs RGB change "
             f"> {THRESHOLD} over h = {HORIZON}). Area rows come from the tabletop renderer's id masks; "
             "LIBERO files carry no masks, so they are '-' there (not measured).", "",
             "| statistic | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    lines += [f"| {label} | " + " | ".join(_fmt(v) for v in values) + " |" for label, values in table_rows(stats)]
    lines += ["", f"Tolerance against `{reference}`: moving-pixel fraction within "
              f"{TOLERANCE['moving_fraction']:.0%} relative, power-spectrum slope within {TOLERANCE['spectrum_slope']}.", ""]
    for name in names:
        if name != reference:
            ok = agreement(stats[name], stats[reference])
            lines.append(f"- {name}: " + ", ".join(f"{k} {'agrees' if v else 'DISAGREES'}" for k, v in ok.items()))
    return "\n".join(lines) + "\n"


def figure(stats: dict[str, dict], examples: dict[str, np.ndarray], path: Path) -> str:
    """Power spectra (log-log) and one row of example frames per source."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from predroute.io import save_figure

    n = len(examples)  # sources read from an earlier stats.json have spectra but no frames here
    fig = plt.figure(figsize=(12, 3 + 2 * n))
    ax = fig.add_subplot(n + 1, 1, 1)
    for name, s in stats.items():
        p = np.asarray(s["spectrum"]["power"])
        ax.loglog(np.arange(1, len(p)), p[1:], label=f"{name} (slope {s['spectrum']['slope']:.2f})")
    ax.set_xlabel("cycles per image")
    ax.set_ylabel("power")
    ax.legend(fontsize=8)
    for i, (name, frames) in enumerate(examples.items()):
        a = fig.add_subplot(n + 1, 1, i + 2)
        a.imshow(np.concatenate(list(frames), 1))
        a.set_title(name, fontsize=9)
        a.axis("off")
    fig.tight_layout()
    out = save_figure(fig, path)
    plt.close(fig)
    return out


def source_name(path: str | os.PathLike, taken: list[str]) -> str:
    name = Path(path).stem or str(path)
    return name if name not in taken else f"{name}_{len(taken)}"


def compare_sources(paths: list[Path], size: int, clips: int, seed: int, out: Path | None,
                    names: list[str] | None = None) -> dict[str, dict]:
    """Statistics of each source (a LIBERO-layout file or folder, or the stats.json of an earlier
    compare, whose sources are taken as they are; FILE.json:NAME takes its source NAME only), printed side by side and, with `out`, written as
    stats.json, compare.md and compare.png. The last source is the reference of the tolerance check."""
    from predroute.io import atomic_json, atomic_text, json_safe, read_json
    from predroute.train.data import load_episodes

    if len(paths) < 2:
        raise UserError(f"compare: got {len(paths)} source(s); expected at least two files or folders")
    if names is not None and len(names) != len(paths):
        raise UserError(f"--names: {len(names)} names for {len(paths)} sources; expected one per source")
    stats, examples = {}, {}
    for i, path in enumerate(paths):
        file, _, pick = str(path).partition(".json:")
        if pick or Path(path).suffix == ".json":
            file = file + ".json" if pick else file
            earlier = read_json(file, "compare stats.json")
            if "sources" not in earlier or int(earlier.get("size", -1)) != size:
                raise UserError(f"{file}: expected the stats.json of `predroute data compare --size {size}`")
            if pick and pick not in earlier["sources"]:
                raise UserError(f"{path}: no source {pick!r}; expected one of {sorted(earlier['sources'])}")
            for name, s in earlier["sources"].items():
                if not pick or name == pick:
                    stats[source_name(names[i] if names and pick else name, list(stats))] = s
            continue
        episodes = load_episodes(Path(path), size)
        name = names[i] if names else source_name(path, list(stats))
        stats[name] = source_stats(episodes, clips, seed)
        stats[name]["path"] = str(path)
        pick = np.linspace(0, len(episodes) - 1, min(6, len(episodes))).astype(int)  # spread over the tasks
        examples[name] = [episodes[k].agentview[len(episodes[k]) // 2] for k in pick]
    text = markdown(stats, list(stats)[-1], size)
    print(text, end="")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        atomic_json(out / "stats.json", json_safe({"commit": git_commit(), "size": size, "clips": clips,
                                                   "seed": seed, "horizon": HORIZON, "threshold": THRESHOLD,
                                                   "tolerance": TOLERANCE, "sources": stats}))
        atomic_text(out / "compare.md", text)
        figure(stats, examples, out / "compare.png")
    return stats
