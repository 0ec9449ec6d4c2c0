"""Collected episodes replayed in MuJoCo C: a physics cross-check of the collector's grasps.

The collector's controller is open-loop in its state (the IK starts from the previous joint targets,
`collect._make_controller`) and a random 6-DoF plan is fixed at the episode's start, so an episode's recorded
actions give the same joint and gripper commands on any simulator. Replaying them in MuJoCo C on the episode's
scene shows whether a grasp that held in MJX also holds in the reference engine, and `hold_check` recomputes
the collector's `held` test from the replayed frames (the same test, in numpy, on recorded frames).

Tool-use episodes are not replayed: their plan is re-made at the lift from the simulated state.
"""
import copy
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from coil_jax.data import primitives as prim
from coil_jax.sim.config import substep_ctrl
from franka_scene.assets import quat_to_mat


class _Ctrl(NamedTuple):
    ctrl: jax.Array  # the only field the collector's controller reads


def replay_in_mujoco(col, params, env_index: int, actions: np.ndarray, unclamped=()) -> dict:
    """Replays a random 6-DoF episode in MuJoCo C.

    col: a `collect.Collector` (its env's model, solver options and controller); params: the shard's
    SceneParams (`col.sample(shard)`); actions [T, 10]: the episode's recorded actions; unclamped: actuator
    indices whose force limit is lifted (MJX's JAX `implicitfast` keeps a clamped actuator's damping
    derivative, MuJoCo C drops it: lifting the arm's limits shows what that difference does to a grasp).
    -> {"slot_pos" [T, S, 3], "tcp_pose" [T, 7] (xyz, quat wxyz), "qpos" [T, nq]}: base frame, each frame
    before its action, like the collector's outputs; "saturated" [T, n_substeps, nu] bool: actuator force
    at (or, for an unclamped actuator, past) its forcerange limit after each substep.
    """
    actions = np.asarray(actions, np.float32)
    if actions.ndim != 2 or actions.shape[1] != 10:
        raise ValueError(f"actions: expected [T, 10], got {actions.shape}")
    if not 0 <= env_index < params.num_envs:
        raise IndexError(f"env_index {env_index} out of range for {params.num_envs} envs")
    env = col.env
    m = copy.deepcopy(env.mj_model)
    unclamped = np.asarray(unclamped, int).reshape(-1)
    if unclamped.size and (unclamped.min() < 0 or unclamped.max() >= m.nu):
        raise ValueError(f"unclamped: actuator indices in [0, {m.nu}), got {unclamped.tolist()}")
    m.actuator_forcelimited[unclamped] = 0
    d = mujoco.MjData(m)
    col.scene_lib.apply_scene(m, d, params, env_index, col.layout)
    for _ in range(env.n_settle_ctrl * env.n_substeps):  # Env.reset: hold home, settle
        mujoco.mj_step(m, d)
    if "_replay_ctrl" not in col.__dict__:
        col._replay_ctrl = jax.jit(lambda c, a: col.controller(_Ctrl(c), a))
    out, saturated = {"slot_pos": [], "tcp_pose": [], "qpos": []}, []
    base, slots = col.base_body, col.slot_body
    for a in actions:
        R_base = d.xmat[base].reshape(3, 3)
        out["slot_pos"].append((d.xpos[slots] - d.xpos[base]) @ R_base)
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, (R_base.T @ d.site_xmat[col.tcp_site].reshape(3, 3)).ravel())
        out["tcp_pose"].append(np.concatenate([R_base.T @ (d.site_xpos[col.tcp_site] - d.xpos[base]), q]))
        out["qpos"].append(d.qpos.copy())
        target = np.asarray(col._replay_ctrl(jnp.asarray(d.ctrl, jnp.float32), jnp.asarray(a)), np.float64)
        for c in substep_ctrl(env.config, d.ctrl.copy(), target):  # Env.step's targets per substep
            d.ctrl[:] = c
            mujoco.mj_step(m, d)
            saturated.append(np.abs(d.actuator_force) >= m.actuator_forcerange[:, 1] - 1e-6)
    out = {k: np.asarray(v, np.float32) for k, v in out.items()}
    return {**out, "saturated": np.asarray(saturated).reshape(len(actions), env.n_substeps, m.nu)}


def hold_check(cfg, slot_pos: np.ndarray, tcp_pose: np.ndarray, grasp_slot: int) -> dict:
    """The collector's grasp monitor of a random 6-DoF episode, from its frames: slot_pos [T, S, 3] and
    tcp_pose [T, 7] (base frame, before each action). -> {"lift_ok", "hold_dev" (m), "held"}: the grasped
    body rose more than cfg.min_lift by the end of the lift, and moved less than cfg.hold_tol in the TCP
    frame from then to the end of the move."""
    kt = prim.key_times(cfg.phases, prim.RANDOM_6DOF)
    t_lift, t_rel = int(kt[prim.K_LIFT]), int(kt[prim.K6_MOVE])
    if slot_pos.shape[0] <= t_rel:
        raise ValueError(f"slot_pos: {slot_pos.shape[0]} frames, the move ends at frame {t_rel}")
    p = np.asarray(slot_pos, np.float64)[:, grasp_slot]
    q = np.asarray(tcp_pose, np.float64)
    rel = np.einsum("tji,tj->ti", quat_to_mat(q[:, 3:]), p - q[:, :3])
    dev = float(np.linalg.norm(rel[t_lift + 1:t_rel + 1] - rel[t_lift], axis=-1).max())
    lift_ok = bool(p[t_lift, 2] - p[0, 2] > cfg.min_lift)
    return {"lift_ok": lift_ok, "hold_dev": dev, "held": lift_ok and dev < cfg.hold_tol}
