"""The `Robot` protocol the control loop drives, and what it returns.

A robot backend (real arm, or a simulator) implements:
    control_rate: float                 Hz at which `command` is called
    observe() -> RobotObservation       latest camera frames and proprioception (non-blocking if possible)
    command(action [10])                one control step of the action space (docs/ARCHITECTURE.md):
                                        [x, y, z, r6, g], absolute TCP target in the base frame, g in [0, 1]

A real FR3 backend should reach each command over the control period, interpolating to its 1 kHz loop, as the
simulated data did (`coil_jax.sim` config `ctrl_interp="linear"` ramps the joint targets across the physics
substeps); a target applied as a step saturates the arm's torque limits.

The loop never imports a robot; it only needs these three members. For a simulator-backed robot
(`SimRobot`, to be wired on `coil_jax.sim.Env` + `coil_jax.control` IK): `observe` renders depth per camera
(intrinsics/extrinsics from `franka_scene.cameras`, as arrays) and reads proprio from the state; `command` maps
the action through the IK controller to `ctrl` and calls `env.step_one` `round(1 / (control_rate * ctrl_dt))`
times (normally once). A simulator's tracker can be a `SyntheticTracker` whose `source` reads the true
keypoint positions from the state (occlusion by comparing with the rendered depth).
"""
from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np

from coil_jax.tracking.fusion import CameraView


@dataclasses.dataclass
class RobotObservation:
    """One capture.

    images: per camera [H, W, 3] uint8 (None entries allowed where the tracker needs no image);
    depths: per camera [H, W] float camera-z depth in m (0 / NaN = no measurement);
    intrinsics: [C, 3, 3]; extrinsics: [C, 4, 4] T_base_cam (OpenCV camera frame, see coil_jax.tracking);
    proprio: [P] RAW proprioception in the policy's layout (the policy normalises it);
    timestamp: s (robot clock), optional.
    """

    images: list
    depths: list
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    proprio: np.ndarray
    timestamp: float = 0.0

    def __post_init__(self):
        c = len(self.depths)
        self.intrinsics = np.asarray(self.intrinsics, np.float64)
        self.extrinsics = np.asarray(self.extrinsics, np.float64)
        self.proprio = np.asarray(self.proprio, np.float32)
        if len(self.images) != c:
            raise ValueError(f"images: expected {c} entries (one per depth map), got {len(self.images)}")
        if self.intrinsics.shape != (c, 3, 3):
            raise ValueError(f"intrinsics: expected shape [{c}, 3, 3], got {self.intrinsics.shape}")
        if self.extrinsics.shape != (c, 4, 4):
            raise ValueError(f"extrinsics: expected shape [{c}, 4, 4], got {self.extrinsics.shape}")
        if self.proprio.ndim != 1:
            raise ValueError(f"proprio: expected shape [P], got {self.proprio.shape}")

    @property
    def num_cameras(self) -> int:
        return len(self.depths)

    def views(self) -> list[CameraView]:
        return [CameraView(img, np.asarray(d), k, t)
                for img, d, k, t in zip(self.images, self.depths, self.intrinsics, self.extrinsics)]


class Robot(Protocol):
    control_rate: float

    def observe(self) -> RobotObservation: ...

    def command(self, action: np.ndarray) -> None: ...
