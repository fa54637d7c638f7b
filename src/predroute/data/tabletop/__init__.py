"""The embedded tabletop benchmark: a LIBERO-shaped, pure-numpy, deterministic stand-in (issue 2).

Four suites ("object", "spatial", "goal", "long"), a fixed perspective `agentview` camera and an
optional wrist camera, a kinematic world, a scripted expert, LIBERO-PRO-style perturbations and exact
per-frame ground truth. `generate_episode` is `TabletopEnv` driven by `ScriptedExpert`.
"""

from predroute.data.tabletop.env import STATE_FIELDS, TabletopEnv, generate_episode, get_task
from predroute.data.tabletop.expert import ScriptedExpert
from predroute.data.tabletop.perturb import PERTURBATIONS, parse_perturbation
from predroute.data.tabletop.render import GRIPPER_ID
from predroute.data.tabletop.tasks import SUITES, Scene, Task, sample_scene

__all__ = [
    "GRIPPER_ID", "PERTURBATIONS", "STATE_FIELDS", "SUITES", "Scene", "ScriptedExpert", "TabletopEnv", "Task",
    "generate_episode", "get_task", "parse_perturbation", "sample_scene",
]
