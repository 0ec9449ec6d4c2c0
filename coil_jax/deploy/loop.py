"""Robot-agnostic closed-loop execution of a spec with a COIL policy.

Each control tick (at `robot.control_rate`):
    capture    obs = robot.observe()
    tracking   tick 0: tracker.init(views, spec.initial) (paper's init rule); later: tracker.step(views)
               (the 2D trackers see every frame, which online trackers need)
    when the action queue is empty:
      pointcloud  back-project every camera's depth, to the base frame, crop to the workspace, sample N
      inference   actions = policy_fn(Observation, SpecBatch, rng) -> [1, Ta, 10]; queue its first n actions
    command    robot.command(queue.pop(0)), then sleep to the next tick (realtime) and count overruns
The episode ends when every keypoint is visible and within `goal_tolerance` of the spec's goal, when
`done_fn(obs, fused)` says so, or after `max_steps` ticks.

`policy_fn` has the signature of `coil_jax.load_policy(...)` objects: `(obs, spec_batch, rng) -> actions`;
`obs.proprio` is passed RAW (infer normalises it).
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Any, Callable

import numpy as np

from coil_jax.deploy.latency import LatencyTracker
from coil_jax.deploy.robot import Robot, RobotObservation
from coil_jax.spec.spec import POINT_CLOUD_CROP, Spec, Workspace
from coil_jax.tracking.fusion import CameraView, FusedKeypoints, MultiViewTracker, backproject


def fuse_point_cloud(views: list[CameraView], num_points: int, workspace: Workspace = POINT_CLOUD_CROP,
                     rng: np.random.Generator | int | None = None, stride: int = 1,
                     min_depth: float = 0.05, max_depth: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Multi-camera depth -> base-frame cloud of exactly num_points: points [N, 3] float32, mask [N] bool.

    Pixels (every `stride`-th row/column) with depth in [min_depth, max_depth] are back-projected with their
    camera's K and T_base_cam, cropped to `workspace`, then sampled without replacement; with fewer valid
    points than N the rest is zero and masked out."""
    rng = np.random.default_rng(rng)
    clouds = []
    for view in views:
        d = np.asarray(view.depth, np.float64)[::stride, ::stride]
        rows, cols = np.nonzero(np.isfinite(d) & (d >= min_depth) & (d <= max_depth))
        uv = np.stack([cols * stride, rows * stride], -1).astype(np.float64)
        clouds.append(backproject(uv, d[rows, cols], view.K, view.T_base_cam))
    cloud = np.concatenate(clouds) if clouds else np.zeros((0, 3))
    cloud = cloud[workspace.contains(cloud)]
    points = np.zeros((num_points, 3), np.float32)
    mask = np.zeros(num_points, bool)
    take = min(num_points, len(cloud))
    if take:
        idx = rng.choice(len(cloud), size=take, replace=False)
        points[:take] = cloud[idx]
        mask[:take] = True
    return points, mask


@dataclasses.dataclass
class LoopConfig:
    """execute_steps: n actions of each chunk executed before re-planning; max_steps: control ticks;
    num_points, workspace: cloud size N and crop, by default those the collector trains the policy on
    (1024 points, coil_jax.spec.spec.POINT_CLOUD_CROP: the table is dropped); goal_tolerance: m (None:
    never stop early); realtime: sleep to the control rate
    (False for simulators that step on command); log_dir: writes latency.json (+ TensorBoard if
    tensorboard=True) and episode.npz; seed: for point sampling and the policy's rng."""

    execute_steps: int = 8
    max_steps: int = 300
    num_points: int = 1024
    workspace: Workspace = POINT_CLOUD_CROP
    goal_tolerance: float | None = 0.02
    realtime: bool = True
    point_stride: int = 1
    h_bucket: int | None = None
    k_bucket: int | None = None
    log_dir: str | None = None
    tensorboard: bool = False
    print_table: bool = True
    seed: int = 0


@dataclasses.dataclass
class EpisodeResult:
    """steps: ticks run; reason: 'goal' | 'done_fn' | 'max_steps'; keypoints [T, K, 3] fused tracks;
    visible [T, K]; camera [T, K] chosen camera (-1 none); actions [T, 10] commanded; proprio [T, P];
    num_inferences; overruns: ticks that took longer than 1 / control_rate (realtime only)."""

    steps: int
    reason: str
    keypoints: np.ndarray
    visible: np.ndarray
    camera: np.ndarray
    actions: np.ndarray
    proprio: np.ndarray
    num_inferences: int
    overruns: int
    latency: LatencyTracker

    @property
    def success(self) -> bool:
        return self.reason == "goal"


def _default_rng(seed: int) -> Callable[[int], Any]:
    import jax  # lazily: only the policy needs jax keys

    base = jax.random.key(seed)
    return lambda i: jax.random.fold_in(base, i)


def _make_batch(points, mask, keypoints, proprio):
    fields = {"points": points[None], "points_mask": mask[None], "keypoints": keypoints[None].astype(np.float32),
              "proprio": proprio[None]}
    try:
        from coil_jax.policy.types import Observation
    except ImportError:
        return fields
    return Observation(**fields)


def run_episode(robot: Robot, policy_fn: Callable, spec: Spec, tracker: MultiViewTracker,
                config: LoopConfig = LoopConfig(), done_fn: Callable[[RobotObservation, FusedKeypoints], bool] | None = None,
                make_rng: Callable[[int], Any] | None = None) -> EpisodeResult:
    """Run one episode (module docstring). make_rng(i) -> the policy rng for the i-th inference
    (default: jax.random.fold_in(key(seed), i))."""
    if config.max_steps < 1:
        raise ValueError(f"max_steps: expected >= 1, got {config.max_steps}")
    if config.execute_steps < 1:
        raise ValueError(f"execute_steps: expected >= 1, got {config.execute_steps}")
    rate = float(robot.control_rate)
    if not rate > 0:
        raise ValueError(f"control_rate: expected a positive rate in Hz, got {rate}")
    make_rng = make_rng or _default_rng(config.seed)
    np_rng = np.random.default_rng(config.seed)
    spec_batch = spec.to_batch(config.h_bucket, config.k_bucket)
    lat = LatencyTracker()
    queue: list[np.ndarray] = []
    log = {"keypoints": [], "visible": [], "camera": [], "actions": [], "proprio": []}
    n_inf, overruns, reason = 0, 0, "max_steps"
    period = 1.0 / rate
    next_tick = time.perf_counter()
    for t in range(config.max_steps):
        with lat.stage("capture"):
            obs = robot.observe()
            views = obs.views()
        with lat.stage("tracking"):
            fused = tracker.init(views, spec.initial) if t == 0 else tracker.step(views)
        if config.goal_tolerance is not None and fused.visible.all():
            if np.linalg.norm(fused.points - spec.goal, axis=-1).max() <= config.goal_tolerance:
                reason = "goal"
                break
        if done_fn is not None and done_fn(obs, fused):
            reason = "done_fn"
            break
        if not queue:
            with lat.stage("pointcloud"):
                points, mask = fuse_point_cloud(views, config.num_points, config.workspace, np_rng,
                                                 stride=config.point_stride)
            with lat.stage("inference"):
                batch = _make_batch(points, mask, fused.points, obs.proprio)
                actions = np.asarray(policy_fn(batch, spec_batch, make_rng(n_inf)))
            if actions.ndim == 3:
                actions = actions[0]
            if actions.ndim != 2 or actions.shape[1] != 10:
                raise ValueError(f"policy_fn: expected actions [1, Ta, 10] or [Ta, 10], got {actions.shape}")
            queue = list(actions[:config.execute_steps])
            n_inf += 1
        action = queue.pop(0)
        with lat.stage("command"):
            robot.command(action)
        log["keypoints"].append(fused.points.copy())
        log["visible"].append(fused.visible.copy())
        log["camera"].append(fused.camera.copy())
        log["actions"].append(np.asarray(action, np.float32))
        log["proprio"].append(obs.proprio.copy())
        if config.realtime:
            next_tick += period
            slack = next_tick - time.perf_counter()
            if slack > 0:
                time.sleep(slack)
            else:
                overruns += 1
                next_tick = time.perf_counter()  # do not try to catch up with a burst of commands
    k = spec.num_keypoints
    stack = lambda name, shape, dt: np.asarray(log[name], dt) if log[name] else np.zeros((0,) + shape, dt)
    result = EpisodeResult(
        steps=len(log["actions"]), reason=reason, keypoints=stack("keypoints", (k, 3), np.float64),
        visible=stack("visible", (k,), bool), camera=stack("camera", (k,), np.int64),
        actions=stack("actions", (10,), np.float32), proprio=stack("proprio", (obs.proprio.shape[0],), np.float32),
        num_inferences=n_inf, overruns=overruns, latency=lat)
    if config.print_table:
        print(f"episode: {result.steps} steps, {reason}, {n_inf} inferences, {overruns} overruns")
        print(lat.table())
    if config.log_dir is not None:
        os.makedirs(config.log_dir, exist_ok=True)
        lat.to_json(os.path.join(config.log_dir, "latency.json"))
        if config.tensorboard:
            lat.to_tensorboard(os.path.join(config.log_dir, "tb"))
        np.savez(os.path.join(config.log_dir, "episode.npz"), keypoints=result.keypoints, visible=result.visible,
                 camera=result.camera, actions=result.actions, proprio=result.proprio, spec_targets=spec.targets)
        with open(os.path.join(config.log_dir, "episode.json"), "w") as f:
            json.dump({"steps": result.steps, "reason": reason, "num_inferences": n_inf, "overruns": overruns,
                       "control_rate": rate}, f, indent=1)
    return result
