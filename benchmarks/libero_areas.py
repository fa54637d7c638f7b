"""Image-area fractions of the robot, the objects and the receptacle in real LIBERO agentview frames
(issue 17: the rows `predroute data compare` cannot measure from LIBERO files, which carry no masks).

Replays the stored simulator states of a few episodes of a collected LIBERO-layout folder, renders
robosuite's segmentation of the `agentview` camera at SIZE x SIZE and counts, per frame, the pixels of
geoms under the robot's bodies (robot0_*, gripper0_*: the arm and the gripper; separately its
pedestal mount0_*, static in the picture), of the task's objects and of the receptacle (the goal's
'in' region owner, LIBERO-Object's basket). Needs the LIBERO venv:

    MUJOCO_GL=egl PYTHONPATH=src /work/venv-libero/bin/python benchmarks/libero_areas.py \\
        /work/data/libero_object_snapshot --episodes 2 --every 16 --size 64 [--out areas.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import h5py
import numpy as np

from predroute.data.hdf5 import describe
from predroute.data.libero import LiberoScene

GEOM = 5  # mjtObj.mjOBJ_GEOM: segmentation's object-type channel for geoms


ARM = ("robot0_", "gripper0_")  # robosuite's body-name prefixes of the Panda arm and its gripper
MOUNT = ("mount0_",)  # the robot's pedestal: the static white column in front of LIBERO-Object's table


def robot_geoms(model, prefixes: tuple[str, ...] = ARM) -> np.ndarray:
    """Geom ids whose body name starts with one of `prefixes`."""
    names = [model.body_id2name(int(model.geom_bodyid[g])) or "" for g in range(model.ngeom)]
    return np.array([g for g, n in enumerate(names) if n.startswith(prefixes)], np.int64)


def frame_areas(scene: LiberoScene, state: np.ndarray, size: int, robot: np.ndarray,
                mount: np.ndarray) -> dict[str, float]:
    scene.set_state(state)
    seg = scene.env.sim.render(camera_name="agentview", height=size, width=size, segmentation=True)
    ids = np.where(seg[..., 0] == GEOM, seg[..., 1], -1)
    rec = scene.receptacle
    objects = np.concatenate([o.geoms for k, o in enumerate(scene.objects) if k != rec])
    return {"robot": float(np.isin(ids, robot).mean()), "robot_mount": float(np.isin(ids, mount).mean()),
            "objects": float(np.isin(ids, objects).mean()),
            "receptacle": float(np.isin(ids, scene.objects[rec].geoms).mean()) if rec is not None else float("nan")}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("data")
    p.add_argument("--episodes", type=int, default=2, help="episodes per task file")
    p.add_argument("--every", type=int, default=16, help="frame stride")
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--out", type=Path)
    a = p.parse_args()
    infos = describe(a.data)
    per_task: dict[tuple[str, int], list] = {}
    for i in infos:
        per_task.setdefault((i.suite, i.task_id), []).append(i)
    acc: dict[str, list[float]] = {"robot": [], "robot_mount": [], "objects": [], "receptacle": []}
    for (suite, task), demos in sorted(per_task.items()):
        scene = LiberoScene(suite, task, size=a.size, camera_obs=False)
        robot, mount = robot_geoms(scene.env.sim.model), robot_geoms(scene.env.sim.model, MOUNT)
        for info in demos[:a.episodes]:
            with h5py.File(info.file, "r") as f:  # the readers leave `states` out (it is the simulator's)
                if "states" not in f["data"][info.demo]:
                    raise SystemExit(f"{info.file}: data/{info.demo} has no simulator states to replay")
                states = np.asarray(f["data"][info.demo]["states"])
            for t in range(0, len(states), a.every):
                for k, v in frame_areas(scene, states[t], a.size, robot, mount).items():
                    acc[k].append(v)
        scene.close()
        print(f"{suite} task {task}: {len(acc['robot'])} frames so far", flush=True)
    result = {"data": str(a.data), "size": a.size, "episodes_per_task": a.episodes, "every": a.every,
              "frames": len(acc["robot"]), **{k: float(np.nanmean(v)) for k, v in acc.items()}}
    print(json.dumps(result, indent=2))
    if a.out:
        a.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
