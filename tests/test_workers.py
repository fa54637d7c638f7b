"""The studies' worker pool (predroute.studies.workers)."""

from pathlib import Path

import pytest
import torch

from predroute.errors import UserError
from predroute.io import time_left
from predroute.studies.workers import run_tasks


def test_a_failed_worker_task_is_named_and_the_others_still_run(tmp_path):
    tasks = {name: (tmp_path / sub / f"{name}.txt", name) for name, sub in (("a", ""), ("b", "missing"), ("c", ""))}
    with pytest.raises(UserError, match=r"writing: 1 of 3 failed: b \(FileNotFoundError") as err:
        run_tasks(Path.write_text, tasks, jobs=2, label="writing")
    assert isinstance(err.value.__cause__, FileNotFoundError)
    assert (tmp_path / "a.txt").read_text() == "a" and (tmp_path / "c.txt").read_text() == "c"


def test_workers_run_one_torch_thread_and_log_to_their_own_files(tmp_path, capsys):
    assert run_tasks(torch.get_num_threads, {0: (), 1: ()}, jobs=2) == {0: 1, 1: 1}
    here = torch.get_num_threads()
    assert run_tasks(torch.get_num_threads, {0: (), 1: ()}, jobs=1) == {0: here, 1: here}  # in this process
    run_tasks(print, {"x": ("to x",), "y": ("to y",)}, jobs=2, label="printing", logs=tmp_path / "logs")
    assert (tmp_path / "logs" / "x.log").read_text() == "to x\n" and (tmp_path / "logs" / "y.log").read_text() == "to y\n"
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("printing: ")]
    assert "to x" not in "".join(lines) and len([line for line in lines if "/2, " in line]) == 2  # one per task
    assert "(1/2, " in lines[-2] and lines[-2].endswith(" s left)")  # the time left after the first task
    assert "(2/2, " in lines[-1] and "left" not in lines[-1]  # and none after the last


def test_time_left_reads_in_minutes_from_one_minute_on():
    assert [time_left(s) for s in (0.4, 44.2, 59.9, 60, 249, -3)] == [
        "0 s left", "44 s left", "about 1 min left", "about 1 min left", "about 4 min left", "0 s left"]
