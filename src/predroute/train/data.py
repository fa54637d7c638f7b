"""The episodes a training run reads: a user's LIBERO-layout file, or cached tabletop episodes.

Without `TrainConfig.data` the run generates the embedded tabletop suite (`object` by default,
LIBERO-Object's counterpart: 500 episodes in the paper preset, Table B.1) once and caches it as one
HDF5 file under `$PREDROUTE_CACHE` (default `~/.cache/predroute/`), keyed by suite, episode count,
frame size, data seed and the scenes' version (`predroute.data.tabletop.version`). The file is
written atomically (`write_episodes`), so concurrent runs of several seeds may race to generate it but never read a half-written file.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from predroute.data.schema import Episode
from predroute.errors import UserError


def cache_root() -> Path:
    """`$PREDROUTE_CACHE`, else `~/.cache/predroute`."""
    return Path(os.environ.get("PREDROUTE_CACHE") or Path.home() / ".cache" / "predroute")


def tabletop_cache_path(suite: str, episodes: int, size: int, seed: int, wrist: bool = False,
                        action_noise: float = 0.0, grasp: str = "strict") -> Path:
    """The cache file of these episodes; keyed by the scene version too, so that a cache written by
    older scenes (another `SCENE_VERSION`) is never reused, by the DART noise when there is one, and by
    the grasp rule when it is not the default."""
    from predroute.data.tabletop.version import SCENE_VERSION

    dart = f"_dart{action_noise:g}" if action_noise else ""
    rule = "" if grasp == "strict" else f"_{grasp}"
    name = f"{suite}_n{episodes}_s{size}_seed{seed}{'_wrist' if wrist else ''}{dart}{rule}_v{SCENE_VERSION}.hdf5"
    return cache_root() / "tabletop" / name


def generate_tabletop(suite: str, episodes: int, size: int, seed: int, wrist: bool = False,
                      action_noise: float = 0.0, grasp: str = "strict") -> Iterator[Episode]:
    """`episodes` scripted-expert episodes, cycling over the suite's tasks (episode i: task i mod K).

    Seeds follow `predroute data generate` (`predroute.data.cli.episode_seed`), so the cache holds
    the same episodes as `predroute data generate --suite S --episodes N --size P --seed D`.
    """
    from predroute.data.cli import episode_seed
    from predroute.data.tabletop import SUITES, generate_episode

    if suite not in SUITES:
        raise UserError(f"TrainConfig.data_suite: unknown suite {suite!r}, expected one of {sorted(SUITES)}")
    n_tasks = len(SUITES[suite])
    for i in tqdm(range(episodes), desc=f"generate tabletop {suite}", unit="episode", disable=None):
        yield generate_episode(suite, i % n_tasks, episode_seed(seed, i), size=size, wrist=wrist,
                               action_noise=action_noise, grasp=grasp)


def cached_tabletop(suite: str, episodes: int, size: int, seed: int, wrist: bool = False,
                    action_noise: float = 0.0, grasp: str = "strict") -> Path:
    """Path of the cached tabletop file, generating and writing it first when missing (with the wrist
    camera for the policy's data; `action_noise`: DART demonstrations, `generate_episode`; `grasp`: the
    world's grasp rule)."""
    from predroute.data.hdf5 import write_episodes

    path = tabletop_cache_path(suite, episodes, size, seed, wrist, action_noise, grasp)
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        write_episodes(path, generate_tabletop(suite, episodes, size, seed, wrist, action_noise, grasp))
    return path


def data_path(cfg) -> Path:
    """The file or folder the run trains on: `cfg.data`, or the (generated) tabletop cache."""
    if cfg.data is not None:
        return user_data_path(cfg.data)
    return cached_tabletop(cfg.data_suite, cfg.data_episodes, cfg.data_size, cfg.data_seed)


def user_data_path(data: str | os.PathLike) -> Path:
    """`--data` made absolute (so that the run's config names the file however it was typed); it must exist."""
    path = Path(data).expanduser().resolve()
    if not path.exists():
        raise UserError(f"--data {data}: no such file or folder (expected LIBERO-layout HDF5)")
    return path


def load_episodes(path: Path, size: int) -> list[Episode]:
    """Main-camera episodes of `path`, area-resized to size x size while reading (no wrist frames)."""
    from predroute.data.hdf5 import read_episodes

    episodes = read_episodes(path, image_size=size, wrist=False)
    if not episodes:
        raise UserError(f"{path}: holds no episodes")
    return episodes


def prepare_frames(episodes: list[Episode], ids, n: int, seed: int) -> np.ndarray:
    """(n, H, W, 3) uint8 training frames for model.prepare, drawn without replacement by `seed`."""
    index = [(e, t) for e in ids for t in range(len(episodes[e]))]
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(index), size=min(n, len(index)), replace=False)
    return np.stack([episodes[index[k][0]].agentview[index[k][1]] for k in np.sort(pick)])
