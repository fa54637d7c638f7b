"""The Gymnasium-style tabletop environment and `generate_episode` (the same env driven by the expert).

`generate_episode` records, at every step, the observation, the expert's action for it and the
ground truth, then steps the env; it stops when the env terminates (success) or truncates, and
the last frame (the success frame) is recorded with the expert's next action. LIBERO demos likewise
pair each observation with the action taken from it.
"""

from __future__ import annotations

import numpy as np

from predroute.data.schema import Episode, GroundTruth
from predroute.data.tabletop.agentview import MainRenderer
from predroute.data.tabletop.expert import ScriptedExpert
from predroute.data.tabletop.perturb import apply_perturbation, blur_image, parse_perturbation
from predroute.data.tabletop.tasks import (
    SPREAD,
    STREAM_DART,
    SUITE_INDEX,
    SUITES,
    TRUNCATE,
    Scene,
    Task,
    sample_scene,
)
from predroute.data.tabletop.version import SCENE_VERSION
from predroute.data.tabletop.world import GRASP_RULES, World
from predroute.data.tabletop.wrist import WristRenderer
from predroute.errors import UserError, check_number

STATE_FIELDS = ("eef_x", "eef_y", "eef_z", "eef_ax", "eef_ay", "eef_az", "gripper_opening")
EEF_AXIS_ANGLE = (np.pi, 0.0, 0.0)  # the gripper always points down (rotation actions are ignored)
MAX_STEPS = {"object": 350, "spatial": 350, "goal": 350, "long": 650}


def get_task(suite: str, task_id: int) -> Task:
    if suite not in SUITES:
        raise UserError(f"suite: unknown tabletop suite {suite!r}; expected one of {', '.join(SUITES)}")
    if not 0 <= int(task_id) < len(SUITES[suite]):
        raise UserError(f"task_id: {task_id} is out of range for suite {suite!r} (0..{len(SUITES[suite]) - 1})")
    return SUITES[suite][int(task_id)]


def _resolve(perturb: str | None, magnitude: float) -> tuple[str | None, float]:
    """`perturb` may carry its own magnitude ('position:0.5'); otherwise `magnitude` applies."""
    name, mag = parse_perturbation(perturb)
    if name is not None and ":" not in (perturb or ""):
        mag = float(magnitude)
    return name, mag


class TabletopEnv:
    """reset(seed) -> obs; step(action) -> (obs, reward, terminated, truncated, info).

    obs: "agentview" (H, W, 3) uint8, "wrist" (if wrist), "state" (7,) float32 (STATE_FIELDS),
    "instruction" str. reward is 1.0 on success, which also terminates the episode.
    """

    def __init__(self, suite: str, task_id: int, size: int = 128, wrist: bool = False,
                 perturb: str | None = None, magnitude: float = 1.0, max_steps: int | None = None,
                 grasp: str = "strict"):
        self.task = get_task(suite, task_id)
        if grasp not in GRASP_RULES:
            raise UserError(f"grasp: expected one of {', '.join(GRASP_RULES)} (World's grasp rules), got {grasp!r}")
        self.grasp = grasp
        if int(size) < 16:
            raise UserError(f"size: images must be at least 16 pixels, got {size}")
        self.size, self.wrist = int(size), bool(wrist)
        self.perturb, self.magnitude = _resolve(perturb, magnitude)
        self.max_steps = int(max_steps or MAX_STEPS[suite])
        self.scene: Scene | None = None
        self.world: World | None = None

    def reset(self, seed: int) -> dict:
        scene = sample_scene(self.task, seed)
        self.scene = apply_perturbation(scene, self.task, self.perturb, self.magnitude, seed)
        self.seed = int(seed)
        self.world = World(self.scene.bodies, self.scene.base(), self.scene.eef0,
                           [(g.obj, g.receptacle) for g in self.scene.goals], grasp=self.grasp)
        self.renderer = MainRenderer(self.size, self.scene.style)
        self.wrist_renderer = WristRenderer(self.size, self.scene.style) if self.wrist else None
        self.t = 0
        return self._observe()

    def step(self, action) -> tuple[dict, float, bool, bool, dict]:
        if self.world is None:
            raise RuntimeError("TabletopEnv.step() before reset()")
        action = np.asarray(action, np.float64).reshape(-1)
        if action.shape != (7,) or not np.isfinite(action).all():
            raise UserError(f"action: expected 7 finite numbers (LIBERO delta end-effector), got shape {action.shape}")
        self.world.step(action)
        self.t += 1
        obs = self._observe()
        success = self._success
        info = {"success": success, "t": self.t, "stages_done": sum(self.world.goal_done(i)
                                                                     for i in range(len(self.world.goals)))}
        return obs, float(success), success, (not success) and self.t >= self.max_steps, info

    def _observe(self, wrist: tuple | None = None) -> dict:
        """The obs of the current step; `wrist`: the wrist camera's (frame, ids) if already rendered
        (`wrist.render_many`, which the evaluator calls for its live episodes together)."""
        w = self.world
        img, self.ids = self.renderer.render(w)
        if self.scene.blur > 0:
            img = blur_image(img, self.scene.blur * self.size / 128)
        self._success = w.success()
        state = np.array([*w.eef, *EEF_AXIS_ANGLE, w.opening], np.float32)
        obs = {"agentview": img, "state": state, "instruction": self.scene.instruction}
        if self.wrist:
            obs["wrist"], self.wrist_ids = wrist if wrist is not None else self.wrist_renderer.render(w)
        return obs

    def ground_truth(self) -> dict:
        """Per-frame ground truth of the current state (object centres projected, visibility, ...)."""
        w = self.world
        centers = w.centers()
        rc = self.renderer.centers_px  # projected by the renderer for this very frame
        idx = np.rint(rc).astype(np.int64)
        inside = (idx >= 0).all(1) & (idx < self.size).all(1)
        idx = np.minimum(np.maximum(idx, 0), self.size - 1)
        hit = self.ids[idx[:, 0], idx[:, 1]]
        gt = {"object_centers_px": rc.astype(np.float32), "eef_px": self.renderer.eef_px.astype(np.float32),
              "eef_pos": w.eef.astype(np.float32), "object_pos": centers.astype(np.float32),
              "gripper": np.float32(w.opening), "success": self._success,
              "visible": inside & (hit == np.arange(1, len(centers) + 1))}
        if self.wrist:
            gt["wrist_object_centers_px"] = self.wrist_renderer.cam.project(centers)[0].astype(np.float32)
        return gt


def generate_episode(suite: str, task_id: int, seed: int, size: int = 128, wrist: bool = False,
                     perturb: str | None = None, magnitude: float = 1.0, action_noise: float = 0.0,
                     grasp: str = "strict") -> Episode:
    """One scripted-expert rollout of task `task_id` of `suite` with ground truth (Appendix B.1 data).

    action_noise > 0 (DART, Laskey et al. 2017): the environment executes the expert's translation
    plus Gaussian noise of that std (in action units; 1 = MAX_DELTA metres per step), while the
    episode records the expert's own action. The expert closes its loop on the state it observes, so
    the data shows it correcting the drift and retrying missed grasps: recovery states a policy that
    only saw clean demonstrations never visits. The noise has its own seeded stream.

    grasp: the world's grasp rule (`World`: "strict", the default, or "centring").
    """
    check_number("action_noise", action_noise, low=0)
    env = TabletopEnv(suite, task_id, size, wrist, perturb, magnitude, grasp=grasp)
    obs = env.reset(seed)
    expert = ScriptedExpert(env.scene, seed)
    dart = np.random.default_rng([int(seed), STREAM_DART, SUITE_INDEX[suite], int(task_id)]) if action_noise else None
    frames, wrists, states, actions, gts = [], [], [], [], []
    done = False
    while True:
        action = expert.act(env.world)
        frames.append(obs["agentview"])
        if wrist:
            wrists.append(obs["wrist"])
        states.append(obs["state"])
        actions.append(action)
        gts.append(env.ground_truth())
        if done:
            break
        executed = action
        if dart is not None:
            executed = action.copy()
            executed[:3] = np.clip(action[:3] + dart.normal(0.0, action_noise, 3), -1.0, 1.0)
        obs, _, terminated, truncated, _ = env.step(executed)
        done = terminated or truncated
    episode = _episode(env, frames, wrists, states, actions, gts)
    if action_noise:
        episode.meta["action_noise"] = float(action_noise)
    if grasp != "strict":
        episode.meta["grasp"] = grasp
    return episode


def _episode(env: TabletopEnv, frames, wrists, states, actions, gts) -> Episode:
    scene, task = env.scene, env.task

    def stack(key):
        return np.stack([g[key] for g in gts])
    target = scene.goals[0].obj
    gt = GroundTruth(
        object_centers_px=stack("object_centers_px"), object_names=list(scene.names), target_index=int(target),
        eef_px=stack("eef_px"), eef_pos=stack("eef_pos"), object_pos=stack("object_pos"),
        gripper=stack("gripper").astype(np.float32), success=stack("success").astype(bool),
        wrist_object_centers_px=stack("wrist_object_centers_px") if env.wrist else None,
        visible=stack("visible").astype(bool))
    offset = scene.xy[target] - scene.means[target]
    meta = {
        "source": "tabletop", "scene_version": SCENE_VERSION, "seed": env.seed, "suite": task.suite, "task_id": task.task_id,
        "perturb": env.perturb, "magnitude": env.magnitude if env.perturb else 0.0,
        "success": bool(gt.success[-1]), "goals": [[g.obj, g.receptacle] for g in scene.goals],
        "layout": {"means": scene.means.tolist(), "xy": scene.xy.tolist(),
                   "target_mean": scene.means[target].tolist(), "target_offset": offset.tolist(),
                   "target_distance": float(np.hypot(*offset)), "spread": SPREAD,
                   "truncate_radius": TRUNCATE * SPREAD},
        "state_fields": list(STATE_FIELDS), "training_instruction": task.instruction,
    }
    return Episode(agentview=np.stack(frames), actions=np.stack(actions).astype(np.float32),
                   instruction=scene.instruction, task_id=task.task_id, suite=task.suite,
                   wrist=np.stack(wrists) if env.wrist else None, state=np.stack(states), gt=gt, meta=meta)
