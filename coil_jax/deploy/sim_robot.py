"""`SimRobot`: the deploy `Robot` protocol on the project's MJX simulator (one env), for end-to-end tests of
`coil_jax.deploy.run_episode` with the real tracking stack (MultiViewTracker + SyntheticTracker).

    robot = SimRobot("pick_place", seed=0)
    trackers = [SyntheticTracker(K, T, (H, W), robot.tracker_source(c, kp_slot, kp_local)) for c ...]
    result = run_episode(robot, policy, spec, MultiViewTracker(trackers), LoopConfig(realtime=False))

observe(): ray-cast depth per camera (coil_jax.data.pointcloud, the collector's cameras; 0 = no hit), no RGB
(images are None: synthetic trackers need none), proprio = [joints 7, gripper opening 1, TCP pos 3, TCP r6 6]
(the policy's RAW layout). command(action [10]): the collector's DLS IK controller, one env step of ctrl_dt.

Pixel convention: the ray caster puts pixel (row r, col c) at continuous coordinates (c + 0.5, r + 0.5)
(franka_scene.cameras); coil_jax.tracking puts pixel centres at integers. The intrinsics reported in the
observation are therefore shifted by -0.5 px on the principal point, so both agree on every pixel.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from coil_jax.data import labels as labels_lib
from coil_jax.data import pointcloud
from coil_jax.deploy.robot import RobotObservation


class SimRobot:
    """One simulated episode of an evaluation task (coil_jax.eval.tasks) behind the `Robot` protocol."""

    def __init__(self, task: str = "pick_place", seed: int = 0, evaluator=None, batch=None, index: int = 0):
        """evaluator: a coil_jax.eval.rollout.Evaluator to reuse (else one is built for `task`);
        batch, index: run env `index` of an existing rollout.Batch (else a batch of one from `seed`)."""
        from coil_jax.eval import rollout

        self.ev = evaluator if evaluator is not None else rollout.Evaluator(task)
        full = batch if batch is not None else self.ev.make_batch(seed, 1)
        i = int(index) if batch is not None else 0
        pick = lambda tree: jax.tree_util.tree_map(lambda x: x[i:i + 1], tree)
        self.batch = rollout.Batch(params=None, info=pick(full.info), scene=pick(full.scene),
                                   state=pick(full.state), lab=pick(full.lab), seed=full.seed)
        self.state = jax.tree_util.tree_map(lambda x: x[0], self.batch.state)
        cfg = self.ev.config
        self.control_rate = 1.0 / cfg.ctrl_dt
        self.width, self.height = cfg.camera_width, cfg.camera_height
        K = np.asarray(self.ev.K, np.float64).copy()
        K[:, 0, 2] -= 0.5
        K[:, 1, 2] -= 0.5
        self.intrinsics = K
        self.extrinsics = np.asarray(self.ev.T_base_cam, np.float64)
        self.num_commands = 0
        ev = self.ev

        def observe(st):
            m = ev.env.model_for(st.scene)
            depth, _ = pointcloud.depth_images(m, st.data, ev.T_base_cam, ev.dirs, ev.base_body)
            _, _, tcp_pos, tcp_rot = ev._poses(st.data)
            return jnp.where(jnp.isfinite(depth), depth, 0.0), ev._proprio(st.data, tcp_pos, tcp_rot)

        def command(st, a):
            return ev.env.step_one(st, ev._ctrl_fn(st.data, a))

        def truth(st, slot, local):
            m = ev.env.model_for(st.scene)
            kp = ev._keypoints(st.data, slot, local)
            vis = labels_lib.visibility(m, st.data, kp, K=ev.K, T_base_cam=ev.T_base_cam, width=self.width,
                                        height=self.height, base_body=ev.base_body, tol=cfg.visibility_tol)
            return kp, vis

        self._observe = jax.jit(observe)
        self._command = jax.jit(command)
        self._truth = jax.jit(truth)

    # ------------------------------------------------------------------ Robot protocol
    def observe(self) -> RobotObservation:
        depth, proprio = self._observe(self.state)
        depth = np.asarray(depth).reshape(-1, self.height, self.width)
        return RobotObservation(images=[None] * len(depth), depths=list(depth), intrinsics=self.intrinsics,
                                extrinsics=self.extrinsics, proprio=np.asarray(proprio))

    def command(self, action) -> None:
        a = np.asarray(action, np.float32)
        if a.shape != (10,):
            raise ValueError(f"action: expected shape [10] (pos 3, r6 6, g 1), got {a.shape}")
        self.state = self._command(self.state, jnp.asarray(a))
        self.num_commands += 1

    # ------------------------------------------------------------------ ground truth for trackers / checks
    def keypoints(self, kp_slot, kp_local) -> tuple[np.ndarray, np.ndarray]:
        """True keypoints [M, 3] (base frame) and per-camera visibility [M, C] now."""
        kp, vis = self._truth(self.state, jnp.asarray(kp_slot, jnp.int32), jnp.asarray(kp_local, jnp.float32))
        return np.asarray(kp, np.float64), np.asarray(vis)

    def tracker_source(self, camera: int, kp_slot, kp_local):
        """A `SyntheticTracker` source for camera `camera`: (true points [M, 3], occluded [M]) of the current
        state (the frame the loop just observed)."""
        def source(_t):
            kp, vis = self.keypoints(kp_slot, kp_local)
            return kp, ~vis[:, camera]

        return source

    def dense_keypoints(self) -> tuple[np.ndarray, np.ndarray]:
        """The task's dense keypoints: slot [M] and body-frame points [M, 3] (coil_jax.eval.tasks)."""
        return np.asarray(self.batch.info["kp_slot"][0]), np.asarray(self.batch.info["kp_local"][0])

    def success(self) -> bool:
        """The task's success check on the current state (monitors not tracked here: sweeping's tool
        conditions count as met)."""
        from coil_jax.eval import tasks

        ev, st = self.ev, self.state
        slot_pos, slot_rot, _, _ = ev._poses(st.data)
        s0, _, _, _ = ev._poses(jax.tree_util.tree_map(lambda x: x[0], self.batch.state).data)
        mon = {**tasks.init_monitor(), "tool_lift": jnp.asarray(1.0), "tool_dist": jnp.asarray(0.0)}
        lab = jax.tree_util.tree_map(lambda x: x[0], self.batch.lab)
        ok, _ = tasks.success(ev.task, slot_pos, slot_rot, s0, mon, lab, self.batch.info["goal"][0], st.nan)
        return bool(ok)
