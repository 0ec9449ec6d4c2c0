"""Scripted primitives as keyframe schedules (one env; the collector vmaps them).

A plan is K keyframes of the TCP target (pos, quat, gripper g in {0, 1}) with the control step `key_t[k]` at
which keyframe k is reached. Between keyframes the target moves with minimum-jerk timing: positions
linearly and orientations by SLERP, except segments flagged `key_bezier`, which follow the plan's C1 cubic
Bezier curve (coil_jax.data.trajectory) with piecewise SLERP between the perturbed waypoint orientations.
g is the target keyframe's value for the whole segment (the gripper actuator supplies the dynamics).
The action at step t is that target, as the 10-D action of docs/ARCHITECTURE.md.

Random 6-DoF (primitive 0):  home -> pregrasp -> grasp -> close -> lift -> Bezier through 1-4 random
  waypoints (TCP orientation perturbed at each) -> open -> retreat along the approach axis.
Tool use (primitive 1): home -> pregrasp -> grasp the handle region -> close -> lift -> [replanned at the
  end of the lift from the measured tool-in-hand pose] above the start -> down -> translate the tool's
  nearest functional point along its (yawed) functional direction through the target object -> open ->
  retreat.

Timing (control steps, config `phases`) is the same for every env of a primitive, so `length` is fixed per
primitive and every keyframe time is a static constant.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections

from coil_jax.data import grasp as grasp_lib
from coil_jax.data import trajectory as tr

RANDOM_6DOF, TOOL_USE = 0, 1
NUM_KEYS = 10
MAX_WAYPOINTS = 4


def default_phases() -> ml_collections.ConfigDict:
    """Control steps per phase (at ctrl_dt = 0.05 s)."""
    p = ml_collections.ConfigDict()
    p.pregrasp, p.descend, p.close, p.lift = 28, 14, 6, 16
    p.move, p.release, p.retreat, p.hold = 60, 5, 6, 3          # random 6-DoF
    p.above, p.down, p.push = 24, 10, 28                         # tool use (then release, retreat, hold)
    return p


def key_times(phases, primitive: int) -> list[int]:
    """Cumulative keyframe times (static) for a primitive; padded to NUM_KEYS with the last time."""
    p = phases
    common = [p.pregrasp, p.descend, p.close, p.lift]
    rest = [p.move, p.release, p.retreat] if primitive == RANDOM_6DOF else \
        [p.above, p.down, p.push, p.release, p.retreat]
    t, out = 0, [0]
    for d in common + rest:
        t += int(d)
        out.append(t)
    return out + [out[-1]] * (NUM_KEYS - len(out))


def episode_length(phases, primitive: int) -> int:
    return key_times(phases, primitive)[-1] + int(phases.hold)


# Keyframe indices shared by both primitives
K_HOME, K_PRE, K_GRASP, K_CLOSE, K_LIFT = 0, 1, 2, 3, 4
K6_MOVE, K6_RELEASE, K6_RETREAT = 5, 6, 7
KT_ABOVE, KT_DOWN, KT_PUSH, KT_RELEASE, KT_RETREAT = 5, 6, 7, 8, 9


def _yaw_quat(angle):
    return jnp.stack([jnp.cos(angle / 2), 0.0 * angle, 0.0 * angle, jnp.sin(angle / 2)])


def plan_grasp_for(key, slot, tcp_quat, slot_pos, slot_rot, scene, cfg) -> dict:
    """The grasp of slot `slot` (grasp.plan_slot_grasp: clear of the container walls and neighbours)."""
    from franka_scene.scene import N_OBJ

    return grasp_lib.plan_slot_grasp(key, slot, slot_pos, slot_rot, scene, tr.quat_to_mat(tcp_quat), n_obj=N_OBJ,
                                     table_z=cfg.table_z, stroke=cfg.gripper_stroke, pregrasp_dist=cfg.pregrasp_dist,
                                     preshape_margin=cfg.preshape_margin)


def preshaped(key_g, opening, stroke):
    """Key gripper commands [NUM_KEYS] with the approach (pregrasp, descend) at the grasp plan's pre-shape
    `opening` (m) of the full `stroke` instead of fully open."""
    g_pre = 1.0 - opening / stroke
    return key_g.at[K_PRE].set(g_pre).at[K_GRASP].set(g_pre)


def initial_plan(key, primitive, tcp_pos, tcp_quat, slot_pos, slot_rot, scene, grasp_slot, cfg, phases,
                 grasp: dict | None = None) -> dict:
    """The plan at t = 0. primitive [] int; tcp_pos [3], tcp_quat [4] (home TCP, base frame = world here);
    slot_pos [S, 3], slot_rot [S, 3, 3]; scene: dict of this env's SceneParams label arrays; grasp_slot []:
    the object (6-DoF) or tool (tool use) to grasp; grasp: its plan_grasp_for result if already computed
    (else planned here with the first subkey of `key`).
    """
    k_grasp, k_wp, k_wn, k_rot, k_ang = jax.random.split(key, 5)
    g = grasp if grasp is not None else plan_grasp_for(k_grasp, grasp_slot, tcp_quat, slot_pos, slot_rot, scene, cfg)
    lift_pos = g["pos"] + jnp.array([0.0, 0.0, cfg.lift_height])
    lift_pos = lift_pos.at[2].set(jnp.maximum(lift_pos[2], cfg.min_lift_z))
    # Random 6-DoF: 1-4 waypoints in the workspace (the last one low, so the release drops it gently).
    lo, hi = jnp.asarray(cfg.waypoint_low), jnp.asarray(cfg.waypoint_high)
    wps = lo + (hi - lo) * jax.random.uniform(k_wp, (MAX_WAYPOINTS, 3))
    n_wp = jax.random.randint(k_wn, (), 1, MAX_WAYPOINTS + 1)
    last = jnp.take(wps, n_wp - 1, axis=0)
    last = last.at[2].set(jnp.minimum(last[2], cfg.release_max_z))
    wps = jnp.where((jnp.arange(MAX_WAYPOINTS) == n_wp - 1)[:, None], last, wps)
    axes = jax.random.normal(k_rot, (MAX_WAYPOINTS, 3))
    axes = axes / jnp.linalg.norm(axes, axis=-1, keepdims=True)
    angles = jax.random.uniform(k_ang, (MAX_WAYPOINTS, 1), maxval=cfg.max_rot_perturb)
    wq = tr.quat_mul(tr.axis_angle_to_quat(axes * angles), jnp.broadcast_to(g["quat"], (MAX_WAYPOINTS, 4)))
    bz_points = jnp.concatenate([lift_pos[None], wps], 0)
    bz_quats = jnp.concatenate([g["quat"][None], wq], 0)
    knots, ctrl = tr.bezier_through(bz_points, n_wp + 1)
    end_pos, end_quat = last, jnp.take(wq, n_wp - 1, axis=0)
    retreat = end_pos - cfg.retreat_dist * tr.quat_to_mat(end_quat)[:, 2]

    pos = jnp.stack([tcp_pos, g["pre_pos"], g["pos"], g["pos"], lift_pos] + [end_pos, end_pos, retreat] +
                    [retreat] * (NUM_KEYS - 8))
    quat = jnp.stack([tcp_quat, g["quat"], g["quat"], g["quat"], g["quat"]] + [end_quat] * (NUM_KEYS - 5))
    # Pre-shape: approach with the fingers open only to the grasp width + margin (not the full stroke; the
    # planner narrows the margin where walls or neighbours are close), so they pass clear on the way down.
    grip = preshaped(jnp.array([0, 0, 0, 1, 1, 1, 0, 0, 0, 0], jnp.float32), g["opening"], cfg.gripper_stroke)
    bez = jnp.zeros(NUM_KEYS, bool).at[K6_MOVE].set(True)
    times6 = jnp.asarray(key_times(phases, RANDOM_6DOF), jnp.int32)
    timest = jnp.asarray(key_times(phases, TOOL_USE), jnp.int32)
    is6 = primitive == RANDOM_6DOF
    return {"key_pos": pos, "key_quat": quat, "key_g": grip, "key_bezier": bez & is6,
            "key_t": jnp.where(is6, times6, timest), "bz_knots": knots, "bz_ctrl": ctrl, "bz_quats": bz_quats,
            "grasp_ok": g["ok"], "approach": g["approach"], "num_waypoints": n_wp}


def replan_tool(key, plan, tcp_pos, tcp_quat, slot_pos, slot_rot, scene, tool_slot, target_slot, cfg) -> dict:
    """Tool-use keyframes after the lift, from the measured tool-in-hand pose (one env)."""
    R_tcp = tr.quat_to_mat(tcp_quat)
    R_tool, x_tool = slot_rot[tool_slot], slot_pos[tool_slot]
    fp = x_tool + scene["tool_points"][tool_slot] @ R_tool.T                  # [F, 3] world
    fd = scene["tool_dirs"][tool_slot] @ R_tool.T
    valid = scene["tool_primitive"][tool_slot] >= 0
    obj = slot_pos[target_slot]
    dist = jnp.where(valid, jnp.linalg.norm(fp[:, :2] - obj[:2], axis=-1), jnp.inf)
    i = jnp.argmin(dist)
    f_w, d_w = fp[i], fd[i]
    d_h = d_w.at[2].set(0.0)
    d_h = d_h / jnp.maximum(jnp.linalg.norm(d_h), 1e-6)
    dyaw = jax.random.uniform(key, (), minval=-cfg.max_tool_yaw, maxval=cfg.max_tool_yaw)
    q_yaw = _yaw_quat(dyaw)
    u = tr.rotate(q_yaw, d_h)
    new_quat = tr.quat_normalize(tr.quat_mul(q_yaw, tcp_quat))
    f_tcp = R_tcp.T @ (f_w - tcp_pos)                                       # functional point in the hand
    b = scene["bounds"][target_slot]
    radius = 0.5 * jnp.max(b[1, :2] - b[0, :2])
    f_start = obj - u * (radius + cfg.tool_standoff)
    start = f_start - tr.quat_to_mat(new_quat) @ f_tcp
    start = start.at[2].set(plan["key_pos"][K_GRASP, 2] + cfg.tool_clearance)
    above = start + jnp.array([0.0, 0.0, cfg.tool_above])
    end = start + u * cfg.push_dist
    retreat = end + jnp.array([0.0, 0.0, cfg.retreat_dist])
    pos = plan["key_pos"].at[KT_ABOVE:].set(jnp.stack([above, start, end, end, retreat]))
    quat = plan["key_quat"].at[KT_ABOVE:].set(jnp.broadcast_to(new_quat, (5, 4)))
    grip = plan["key_g"].at[KT_ABOVE:].set(jnp.array([1, 1, 1, 0, 0], jnp.float32))
    return {**plan, "key_pos": pos, "key_quat": quat, "key_g": grip}


def target_at(plan: dict, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """TCP target (pos [3], quat [4], g []) for the action sent at control step t (one env)."""
    kt = plan["key_t"]
    # Segment k covers kt[k-1] <= t < kt[k]; after the last keyframe: hold it.
    k = jnp.clip(jnp.sum(kt <= t), 1, NUM_KEYS - 1)
    t0, t1 = kt[k - 1], kt[k]
    tau = jnp.where(t1 > t0, (t + 1 - t0) / jnp.maximum(t1 - t0, 1), 1.0)
    s = tr.min_jerk(jnp.clip(tau, 0.0, 1.0))
    p0, p1 = plan["key_pos"][k - 1], plan["key_pos"][k]
    q0, q1 = plan["key_quat"][k - 1], plan["key_quat"][k]
    lin_p = p0 + s * (p1 - p0)
    lin_q = tr.slerp(q0, q1, s)
    bz_p, _ = tr.bezier_eval(plan["bz_knots"], plan["bz_ctrl"], s)
    bz_q = tr.piecewise_slerp(plan["bz_quats"], plan["bz_knots"], s)
    bez = plan["key_bezier"][k]
    return jnp.where(bez, bz_p, lin_p), jnp.where(bez, bz_q, lin_q), plan["key_g"][k]


def action_from_target(pos, quat, g) -> jax.Array:
    """[3], [4], [] -> the 10-D action [pos, r6 = (col0, col1) of R, g]."""
    R = tr.quat_to_mat(quat)
    return jnp.concatenate([pos, R[:, 0], R[:, 1], jnp.asarray(g)[None]])
