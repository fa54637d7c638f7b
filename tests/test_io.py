"""predroute.io: every output goes through a temporary file and one rename."""

import os
import stat

import numpy as np
import pytest

from predroute import io


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "results.json"
    io.atomic_text(path, "old")
    with pytest.raises(RuntimeError), io.atomic_path(path) as tmp:
        tmp.write_text("half-written")
        raise RuntimeError("killed mid-write")
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]


def test_outputs_get_umask_permissions_not_mkstemps_0600(tmp_path):
    mask = io.umask_bits()
    io.atomic_text(tmp_path / "a" / "t.md", "x")  # parents are made
    io.atomic_npz(tmp_path / "s.npz", {"v": np.arange(3)})
    for p in (tmp_path / "a" / "t.md", tmp_path / "s.npz"):
        assert stat.S_IMODE(os.stat(p).st_mode) == 0o666 & ~mask
    with np.load(tmp_path / "s.npz") as f:
        assert f["v"].tolist() == [0, 1, 2]


def test_save_figure_writes_a_png_and_closes_the_figure(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure()
    io.save_figure(fig, tmp_path / "f.png")
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not plt.fignum_exists(fig.number)


def test_json_safe_turns_nan_into_null_and_numpy_into_python():
    out = io.json_safe({"a": float("nan"), "b": np.float32(0.5), "c": (np.int64(2),), 3: np.arange(2)})
    assert out == {"a": None, "b": 0.5, "c": [2], "3": [0, 1]}


def test_the_commit_is_read_once_and_kept_while_the_tree_moves(monkeypatch):
    """A run records the code it started with: a checkout that moves mid-run does not change it,
    and the command line reads it before the command starts."""
    from predroute import cli, provenance

    heads = iter(["aaa", "bbb", "ccc"])
    monkeypatch.setattr(provenance, "_read_commit", lambda: next(heads))
    monkeypatch.setattr(provenance, "_COMMIT", [])
    assert cli.main(["data", "inspect", "/nonexistent/file.hdf5"]) == 2  # a user error, after the read
    assert provenance._COMMIT == ["aaa"]  # read by the command line itself, not by the failed command
    assert provenance.git_commit() == "aaa"  # the tree moved to "bbb"; the process still says "aaa"
    assert provenance.provenance()["commit"] == "aaa"
