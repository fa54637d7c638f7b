"""benchmarks/policy_budget.py puts learning curves and single evaluations on one training-minutes axis."""

import importlib.util
import json
from pathlib import Path

import pytest

spec = importlib.util.spec_from_file_location("policy_budget", Path(__file__).parents[1] / "benchmarks" / "policy_budget.py")
budget = importlib.util.module_from_spec(spec)
spec.loader.exec_module(budget)


def fake_run(root: Path, seconds_per_step: float, steps: int) -> Path:
    run = root / "run"
    (run / "curve").mkdir(parents=True)
    lines = [json.dumps({"step": s, "loss": 1.0, "time": s * seconds_per_step}) for s in range(10, steps + 1, 10)]
    (run / "metrics.jsonl").write_text("\n".join(lines) + "\n{\"step\": 9")  # a line cut by a kill is skipped
    points = [{"step": s, "minutes": s * seconds_per_step / 60, "per_suite": {}, "mean": s / 10} for s in (50, 100)]
    (run / "curve" / "curve.json").write_text(json.dumps({"trials": 2, "points": points}))
    return run


def fake_eval(root: Path) -> Path:
    folder = root / "eval"
    folder.mkdir()
    success = {"object": {"none": 40.0, "blur:2": 0.0}, "spatial": {"none": 20.0}, "goal": {"none": 30.0},
               "long": {"none": 10.0}}
    (folder / "results.json").write_text(json.dumps({"success": success, "config": {"trials": 10}, "commit": "abc"}))
    return folder


def test_curves_and_points_land_at_their_training_minutes(tmp_path):
    run, folder = fake_run(tmp_path, 6.0, 100), fake_eval(tmp_path)
    budget.main(["--out", str(tmp_path / "out"), "--curve", f"c={run}", "--point", f"p={folder}@{run}",
                 "--point", f"q={folder}@12.5"])
    series = json.loads((tmp_path / "out" / "budget.json").read_text())["series"]
    assert [(p["minutes"], p["success"]) for p in series["c"]] == [(5.0, 5.0), (10.0, 10.0)]
    # the point: the mean of the unperturbed cells only, at the run's last logged step (100 x 6 s)
    assert series["p"][0]["minutes"] == 10.0 and series["p"][0]["step"] == 100 and series["p"][0]["success"] == 25.0
    assert series["q"][0]["minutes"] == 12.5 and series["q"][0]["step"] is None
    # a curve.json given directly (a committed copy, the run gone) reads the same points
    budget.main(["--out", str(tmp_path / "out2"), "--curve", f"c={run / 'curve' / 'curve.json'}"])
    again = json.loads((tmp_path / "out2" / "budget.json").read_text())["series"]["c"]
    assert [(p["minutes"], p["success"]) for p in again] == [(5.0, 5.0), (10.0, 10.0)]
    assert (tmp_path / "out" / "budget.png").stat().st_size > 0 and "| p | 10.0 | 100 | 25.0 | 10 |" in \
        (tmp_path / "out" / "budget.md").read_text()


def test_missing_inputs_are_named(tmp_path):
    with pytest.raises(SystemExit, match="eval curve"):
        budget.main(["--out", str(tmp_path / "o"), "--curve", f"c={tmp_path}"])
    (tmp_path / "x.json").write_text("[]")
    with pytest.raises(SystemExit, match="not a learning curve"):
        budget.main(["--out", str(tmp_path / "o"), "--curve", f"c={tmp_path / 'x.json'}"])
    with pytest.raises(SystemExit, match="EVAL@RUN"):
        budget.main(["--out", str(tmp_path / "o"), "--point", f"p={tmp_path}"])
    with pytest.raises(SystemExit, match="results.json"):
        budget.main(["--out", str(tmp_path / "o"), "--point", f"p={tmp_path}@3"])
    assert not (tmp_path / "o").exists()  # nothing written on bad input
