"""`predroute data generate` and `predroute data inspect` (issue 2, items 5 and 6)."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

import h5py
import numpy as np
import tyro

from predroute import interrupts
from predroute.data.contact_sheet import contact_sheet
from predroute.data.hdf5 import (
    COMPRESSIONS,
    IMAGE_CONVENTIONS,
    DemoInfo,
    describe,
    read_episodes,
    write_episodes,
)
from predroute.data.schema import Episode
from predroute.errors import UserError, check_number
from predroute.io import check_writable


def _tabletop():
    """The embedded benchmark, imported on use so that `inspect` never needs it."""
    from predroute.data import tabletop

    return tabletop


def episode_seed(seed: int, index: int) -> int:
    """The seed of episode `index` of a run seeded `seed`: independent streams, stable across runs."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1, dtype=np.uint32)[0])


def _rollouts(suite: str, n: int, size: int, wrist: bool, perturb: str | None, magnitude: float,
              seed: int, action_noise: float = 0.0, grasp: str = "strict") -> Iterator[Episode]:
    from tqdm import tqdm

    tabletop = _tabletop()
    n_tasks = len(tabletop.SUITES[suite])
    bar = tqdm(range(n), desc=f"generate {suite}", unit="episode", file=sys.stderr, disable=None)
    if bar.disable:  # off a terminal: one line, so a log (or a test) sees that generation has begun
        print(f"generate {suite}: {n} episodes", file=sys.stderr, flush=True)
    for i in bar:
        interrupts.check()  # a Ctrl-C that an h5py finalizer swallowed stops here
        extra = {"action_noise": action_noise} if action_noise else {}  # clean episodes: the call as before
        if grasp != "strict":
            extra["grasp"] = grasp
        yield tabletop.generate_episode(suite, i % n_tasks, episode_seed(seed, i), size=size, wrist=wrist,
                                        perturb=perturb, magnitude=magnitude, **extra)


def generate(out: Path, suite: str = "object", episodes: int = 500, size: int = 128,
             perturb: str | None = None, seed: int = 0, wrist: bool = False, compression: str = "lzf",
             image_convention: str = "opencv", force: bool = False, action_noise: float = 0.0,
             grasp: str = "strict") -> int:
    """Generate scripted-expert episodes of the tabletop benchmark into one LIBERO-layout HDF5 file.

    Args:
        out: the .hdf5 file to write (written to a temporary file, then renamed).
        suite: object | spatial | goal | long.
        episodes: number of episodes, spread over the suite's tasks (task = i % n_tasks).
        size: image height and width in pixels.
        perturb: a perturbation family NAME or NAME:MAGNITUDE, e.g. position:1.5.
        seed: run seed; episode i uses a seed derived from (seed, i).
        wrist: also render the eye-in-hand camera.
        compression: lzf (fast) | gzip (smaller) | none.
        image_convention: opencv (upright) | opengl (upside down, as LIBERO's simulator stores them).
        force: replace an existing --out file (it is kept until the new one is complete).
        action_noise: DART demonstrations: std of the noise added to the expert's executed translation,
            in action units (0: clean); the episodes record the expert's own actions.
        grasp: the world's grasp rule: strict (the default: the body must sit within millimetres of the
            fingers' centre line) or centring (the closing fingers push it there, as real ones do).
    """
    tabletop = _tabletop()
    if suite not in tabletop.SUITES:
        raise UserError(f"--suite {suite!r}: unknown suite; expected one of {sorted(tabletop.SUITES)}")
    if episodes < 1 or size < 8:
        raise UserError(f"--episodes {episodes} --size {size}: expected at least 1 episode of at least 8 pixels")
    if compression not in COMPRESSIONS or image_convention not in IMAGE_CONVENTIONS:
        raise UserError(f"--compression {compression!r} --image-convention {image_convention!r}: expected "
                        f"one of {COMPRESSIONS} and one of {IMAGE_CONVENTIONS}")
    name, magnitude = None, 1.0
    if perturb:
        try:
            name, magnitude = tabletop.parse_perturbation(perturb)
        except (ValueError, KeyError) as err:
            raise UserError(f"--perturb {perturb!r}: {err}; expected NAME or NAME:MAGNITUDE") from None
    check_number("--action-noise", action_noise, low=0)
    from predroute.data.tabletop.world import GRASP_RULES

    if grasp not in GRASP_RULES:
        raise UserError(f"--grasp {grasp!r}: expected one of {', '.join(GRASP_RULES)}")
    check_output_file(Path(out), "--out", force)
    env_args = {"env_name": "predroute_tabletop", "suite": suite, "size": size, "wrist": wrist,
                "perturb": name, "magnitude": magnitude, "seed": seed, "episodes": episodes}
    if action_noise:
        env_args["action_noise"] = action_noise
    if grasp != "strict":
        env_args["grasp"] = grasp
    path = write_episodes(out, _rollouts(suite, episodes, size, wrist, name, magnitude, seed, action_noise, grasp),
                          image_convention=image_convention, compression=compression, env_args=env_args)
    print(f"wrote {episodes} episodes of suite {suite!r} to {path} ({path.stat().st_size / 2**20:.1f} MiB)")
    return 0


def check_output_file(out: Path, flag: str, force: bool) -> None:
    """Refuse, before any work, an output path that is a folder, lies under a file, or is an existing
    file (unless `force`): a file the user may not be able to recreate is never overwritten silently."""
    if out.is_dir():
        raise UserError(f"{flag} {out}: is a folder; expected the path of the .hdf5 file to write")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UserError(f"{flag} {out}: {parent} is a file, not a folder")
            break
    if out.exists() and not force:
        raise UserError(f"{flag} {out}: exists; choose another path, or add --force to replace it")
    check_writable(out)


# ------------------------------------------------------------------------------------------ inspect
def _keys(file: Path, demo: str) -> list[str]:
    """'name dtype shape' of every dataset in one demo group, and the file-level attrs."""
    lines = []
    with h5py.File(file, "r") as f:
        f["data"][demo].visititems(lambda name, obj: lines.append(
            f"    {demo}/{name:<28s} {str(obj.dtype):<8s} {tuple(obj.shape)}")
            if isinstance(obj, h5py.Dataset) else None)
        attrs = ", ".join(sorted(f["data"].attrs))
    return [f"  data.attrs: {attrs}", f"  keys of data/{demo}:"] + lines


def _summary(infos: list[DemoInfo]) -> list[str]:
    width = max([8] + [len(i.suite) for i in infos])  # LIBERO suite names are longer than the tabletop's
    lines = [f"{'suite':<{width}s} {'task':>4s} {'episodes':>8s} {'length min/mean/max':>20s}  instruction"]
    tasks = dict.fromkeys((i.suite, i.task_id, i.instruction) for i in infos)
    for suite, task, instruction in sorted(tasks, key=lambda k: (k[0], k[1])):
        lengths = [i.length for i in infos if (i.suite, i.task_id, i.instruction) == (suite, task, instruction)]
        stats = f"{min(lengths)}/{np.mean(lengths):.1f}/{max(lengths)}"
        lines.append(f"{suite or '-':<{width}s} {task:>4d} {len(lengths):>8d} {stats:>20s}  {instruction}")
    return lines


def _sheet_demos(infos: list[DemoInfo], rows: int) -> list[DemoInfo]:
    """One episode per task first (so every task is seen), then further episodes, up to `rows`."""
    firsts = list({(i.suite, i.task_id): i for i in reversed(infos)}.values())[::-1]
    rest = [i for i in infos if i not in firsts]
    return (sorted(firsts, key=lambda i: (i.suite, i.task_id)) + rest)[:rows]


def _default_sheet(path: Path) -> Path:
    path = Path(path).resolve()
    return path.with_name(path.stem + "_sheet.png")


def inspect(path: Annotated[Path, tyro.conf.Positional], out: Path | None = None, episodes: int = 8,
            frames: int = 6) -> int:
    """Print the episodes, lengths, tasks and keys of a file or folder and write a contact sheet PNG.

    Args:
        path: one LIBERO-layout .hdf5 file or a folder of per-task files.
        out: the contact sheet PNG (default: <path stem>_sheet.png next to path).
        episodes: rows of the contact sheet (one episode per task first).
        frames: columns of the contact sheet (frames spread over each episode).
    """
    infos = describe(path)
    files = list(dict.fromkeys(i.file for i in infos))
    n_gt, n_wrist = sum(i.has_gt for i in infos), sum(i.has_wrist for i in infos)
    print(f"{path}: {len(files)} file(s), {len(infos)} episodes, {sum(i.length for i in infos)} frames")
    for file in files:
        mine = [i for i in infos if i.file == file]
        print(f"{file}: {len(mine)} episodes, frames {mine[0].image_shape} uint8, "
              f"macros_image_convention {mine[0].convention}")
    print("\n".join(_keys(files[0], infos[0].demo)))
    print(f"ground truth (gt/): {n_gt} of {len(infos)} episodes; wrist camera: {n_wrist} of {len(infos)}")
    print("\n".join(_summary(infos)))
    chosen = _sheet_demos(infos, max(episodes, 1))
    sheet = contact_sheet(read_episodes(path, demos=chosen, wrist=False),
                          out or _default_sheet(path), frames=max(frames, 1))
    print(f"contact sheet ({len(chosen)} episodes x {frames} frames, markers: ring = object, "
          f"red square = target, yellow x = end effector): {sheet}")
    return 0


# ------------------------------------------------------------------------------------------ compare
def compare(sources: Annotated[list[Path], tyro.conf.Positional], size: int = 64, clips: int = 2000,
            seed: int = 0, out: Path | None = None, names: list[str] | None = None) -> int:
    """Print the image statistics of two or more sources side by side (issue 17; Appendix B.1-B.3).

    Args:
        sources: LIBERO-layout .hdf5 files or folders, or the stats.json of an earlier compare
            (STATS.json:NAME: only its source NAME); the last one is the reference of the tolerance check.
        size: frames are area-resized to size x size before measuring.
        clips: clips (o_t, o_t+24) drawn per source for the moving-pixel fraction.
        seed: seed of the clip and frame draws.
        out: folder for stats.json, compare.md and compare.png.
        names: a column name per source (default: the file or folder name).
    """
    from predroute.data.compare import compare_sources

    if size < 8 or clips < 1:
        raise UserError(f"--size {size} --clips {clips}: expected a size of at least 8 and at least 1 clip")
    compare_sources(list(sources), size, clips, seed, out, names)
    return 0
