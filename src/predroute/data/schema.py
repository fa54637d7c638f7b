"""The Episode schema shared by every data source (DESIGN.md, "Data schema").

Images are upright (row 0 is the top of the picture) everywhere downstream of the readers; pixel
coordinates are (row, col) in that orientation. Actions follow LIBERO's 7-D delta end-effector
convention: (dx, dy, dz, droll, dpitch, dyaw, gripper) with gripper -1 = open, +1 = close, each
component clipped to [-1, 1].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class GroundTruth:
    """Per-frame ground truth. Official LIBERO files carry none of it (Episode.gt is None)."""

    object_centers_px: np.ndarray  # (T, K, 2) float32, (row, col) in main-camera pixels, upright
    object_names: list[str]  # K identity names, e.g. "ketchup"; identities are names, not indices
    target_index: int  # which of the K objects the instruction names (the one to move)
    eef_px: np.ndarray  # (T, 2) float32, end-effector (row, col) in main-camera pixels
    eef_pos: np.ndarray | None = None  # (T, 3) float32 end-effector position in world metres
    object_pos: np.ndarray | None = None  # (T, K, 3) float32 object positions in world metres
    gripper: np.ndarray | None = None  # (T,) float32 opening in [0, 1] (1 = fully open)
    success: np.ndarray | None = None  # (T,) bool, task success at each frame
    wrist_object_centers_px: np.ndarray | None = None  # (T, K, 2) in wrist-camera pixels
    visible: np.ndarray | None = None  # (T, K) bool, object visible in the main camera


@dataclass
class Episode:
    """One demonstration or rollout."""

    agentview: np.ndarray  # (T, H, W, 3) uint8 main camera, upright
    actions: np.ndarray  # (T, 7) float32, LIBERO delta-EEF convention
    instruction: str
    task_id: int  # index of the task within its suite
    suite: str = ""  # "object" | "spatial" | "goal" | "long" | a LIBERO suite name
    wrist: np.ndarray | None = None  # (T, H, W, 3) uint8 eye-in-hand camera, upright
    state: np.ndarray | None = None  # (T, S) float32 proprioception (eef xyz, gripper, ...)
    gt: GroundTruth | None = None
    sim_states: np.ndarray | None = None  # (T, S) float64 flattened simulator states (LIBERO's `states`), to replay
    meta: dict = field(default_factory=dict)  # source file, demo key, seed, perturbation, ...

    def __len__(self) -> int:
        return int(self.agentview.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        return int(self.agentview.shape[1]), int(self.agentview.shape[2])
