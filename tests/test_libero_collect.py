"""collect-libero's bookkeeping without the simulator (issue 16, item 2): quotas, per-episode parts,
resume after a kill, assembling a task's file. Runs in the base install."""

from __future__ import annotations

import h5py
import numpy as np
from test_hdf5 import make_episode

from predroute.data.hdf5 import read_episodes, write_episodes
from predroute.data.libero_cli import TaskLog, _assemble, attempt_seed, quotas


def _part(log: TaskLog, k: int, seed: int) -> None:
    ep = make_episode(seed, T=4 + k)
    write_episodes(log.dir / f"attempt_{k}.hdf5", [ep], image_convention="opengl")
    with h5py.File(log.dir / f"attempt_{k}.hdf5", "r+") as f:
        f["data/demo_0"].attrs["attempt"] = k
    log.record({"attempt": k, "init_index": k, "seed": seed, "success": True, "steps": 4 + k, "seconds": 0.1})


def test_quotas_and_attempt_seeds():
    assert quotas(23, 10) == [3, 3, 3] + [2] * 7 and sum(quotas(500, 10)) == 500
    seeds = {attempt_seed(0, t, k) for t in range(10) for k in range(50)}
    assert len(seeds) == 500 and attempt_seed(0, 1, 2) == attempt_seed(0, 1, 2) != attempt_seed(1, 1, 2)


def test_parts_resume_and_assemble_appends_without_duplicates(tmp_path):
    final = tmp_path / "task_demo.hdf5"
    log = TaskLog(tmp_path, "task")
    for k in range(2):
        _part(log, k, seed=k)
    log.record({"attempt": 2, "init_index": 2, "seed": 9, "success": False, "steps": 9, "seconds": 0.1})
    # a kill here loses nothing kept: a fresh log sees both parts and the failed attempt
    again = TaskLog(tmp_path, "task")
    assert (again.kept(final), again.next_attempt(), len(again.attempts)) == (2, 3, 3)
    parts = again.parts()
    _assemble(parts, final, "libero_object", "task")
    assert not any(p.exists() for p in parts) and again.kept(final) == 2
    _part(again, 3, seed=3)  # a later run with a larger quota appends
    kept_twice = tmp_path / "stale.hdf5"  # a part already in the file (killed before its deletion)
    write_episodes(kept_twice, [make_episode(0, T=4)], image_convention="opengl")
    with h5py.File(kept_twice, "r+") as f:
        f["data/demo_0"].attrs["attempt"] = 0
    _assemble(again.parts() + [kept_twice], final, "libero_object", "task")
    episodes = read_episodes(final)
    assert [len(e) for e in episodes] == [4, 5, 7]  # attempts 0, 1, 3; the stale copy of 0 skipped
    np.testing.assert_array_equal(episodes[0].agentview, make_episode(0, T=4).agentview)
    with h5py.File(final, "r") as f:
        assert f["data"].attrs["num_demos"] == 3 and f["data"].attrs["total"] == 16
        assert f["data"].attrs["bddl_file_name"] == "libero_object/task.bddl"


def test_the_base_install_never_imports_the_simulator():
    import subprocess
    import sys

    code = ("import sys; from predroute.cli import _usage; _usage(); import predroute.data.libero_cli, "
            "predroute.data.hdf5, predroute.eval.protocol; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('libero', 'robosuite', 'mujoco')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_without_the_extra_the_commands_say_how_to_install_it(tmp_path, capsys):
    import importlib.util

    import pytest

    from predroute.cli import main

    if importlib.util.find_spec("libero") is not None:
        pytest.skip("the predroute[libero] extra is installed here")
    assert main(["data", "collect-libero", "--out", str(tmp_path), "--episodes", "1"]) == 2
    assert "pip install 'predroute[libero]'" in capsys.readouterr().err
