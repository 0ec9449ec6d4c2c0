"""Scripted oracles for the evaluation tasks: keyframe plans in the collector's format
(`coil_jax.data.primitives.target_at` interpolates them; grasps from `coil_jax.data.grasp.plan_grasp`).

All functions are for ONE env (vmap over the batch); poses in the robot base frame.

  pick_place / place_beside / place_front (plan at t = 0 from the settled poses):
      home -> pregrasp -> grasp -> close -> lift -> above the goal (wrist yawed so the carrot lies along the
      bin's diagonal / parallel to its wall) -> lower -> open -> retreat.
  sweeping (grasp planned at t = 0, the rest replanned at the end of the lift from the measured
  brush-in-hand pose, as the collector's tool primitive does):
      home -> pregrasp -> grasp the handle -> close -> lift -> above the start -> down (the head's front face
      `SWEEP_STANDOFF` behind the carrot, head bottom `SWEEP_CLEARANCE` above the table: over the dustpan's
      8 mm lip) -> sweep along the dustpan's inward direction until the carrot would sit at the interior
      centre -> open -> retreat.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from coil_jax.data import grasp as grasp_lib
from coil_jax.data import primitives as prim
from coil_jax.data import trajectory as tr
from coil_jax.eval.tasks import TaskDef
from franka_scene import robot as _robot

NUM_KEYS = prim.NUM_KEYS
# control steps per segment (ctrl_dt = 0.05 s; slower than the collector's phases: from home the
# velocity-limited IK needs ~1.5 s to reach a grasp): pregrasp, descend, close, lift, move, lower, release, retreat
PICK_TIMES = (30, 12, 6, 12, 28, 12, 5, 8)
# sweeping: pregrasp, descend, close, lift, above, down, sweep, release, retreat
SWEEP_TIMES = (30, 12, 6, 12, 20, 12, 30, 5, 8)
STROKE = _robot.GRIPPER_MAX_OPENING  # m, the gripper's full opening
LIFT_HEIGHT = 0.12
MIN_LIFT_Z = 0.15
SWEEP_CLEARANCE = 0.011  # m between the brush head's bottom and the table (dustpan lip is 8 mm)
SWEEP_STANDOFF = 0.03  # m between the head's face and the carrot's surface at the start of the sweep
PLACE_DROP = 0.03  # m above the bin's wall top (pick_place) at release
BESIDE_DROP = 0.012  # m above the table (place_beside) at release


def _key_times(durations) -> jax.Array:
    t, out = 0, [0]
    for d in durations:
        t += int(d)
        out.append(t)
    out += [out[-1]] * (NUM_KEYS - len(out))
    return jnp.asarray(out[:NUM_KEYS], jnp.int32)


def plan_end(task: TaskDef) -> int:
    """Control step at which the oracle's last keyframe is reached."""
    return int(sum(SWEEP_TIMES if task.goal == "sweep" else PICK_TIMES))


def _yaw_rot(angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _wrap_half_pi(a):
    """Angle modulo pi into [-pi/2, pi/2) (a lying capsule is symmetric under a half turn)."""
    return jnp.mod(a + jnp.pi / 2, jnp.pi) - jnp.pi / 2


def _heading(rot):
    x = rot[:, 0]
    return jnp.arctan2(x[1], x[0])


def _dummy_bezier(p):
    knots, ctrl = tr.bezier_through(jnp.stack([p] * (prim.MAX_WAYPOINTS + 1)), jnp.asarray(2))
    return knots, ctrl, jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (prim.MAX_WAYPOINTS + 1, 1))


def _grasp(key, slot, tcp_quat, slot_pos, slot_rot, lab):
    return grasp_lib.plan_grasp(key, slot_pos[slot], slot_rot[slot], lab["grasp_center"][slot],
                                lab["grasp_axis"][slot], lab["grasp_half_length"][slot],
                                lab["grasp_close_dir"][slot], lab["grasp_width"][slot], tr.quat_to_mat(tcp_quat),
                                table_z=0.0, stroke=STROKE, slide_frac=0.3, pregrasp_dist=0.1)


def _preshaped(grip, g):
    """The approach at the plan's pre-shape opening, as the collector's primitives: the planner checked
    clearance for that opening, and the close phase is sized for it (the controller closes at most
    franka_scene.robot.GRIPPER_SPEED; from the full stroke the fingers would still be closing on a thin
    handle during the lift)."""
    return prim.preshaped(grip, g["opening"], STROKE)


def initial_plan(task: TaskDef, key, tcp_pos, tcp_quat, slot_pos, slot_rot, lab, goal) -> dict:
    """The plan at t = 0. tcp_pos [3], tcp_quat [4]; slot_pos [S, 3], slot_rot [S, 3, 3]; lab: this env's
    label arrays (tasks.labels_from_params); goal [3] (tasks.sample_task_scenes)."""
    grasp_slot = task.tool if task.goal == "sweep" else task.obj
    g = _grasp(key, grasp_slot, tcp_quat, slot_pos, slot_rot, lab)
    lift = g["pos"] + jnp.array([0.0, 0.0, LIFT_HEIGHT])
    lift = lift.at[2].set(jnp.maximum(lift[2], MIN_LIFT_Z))
    R_g = tr.quat_to_mat(g["quat"])
    knots, ctrl, bq = _dummy_bezier(tcp_pos)
    if task.goal == "sweep":
        # Placeholder keys after the lift (hold the lift); replan_sweep fills them at the end of the lift.
        pos = jnp.stack([tcp_pos, g["pre_pos"], g["pos"], g["pos"], lift] + [lift] * 5)
        quat = jnp.stack([tcp_quat] + [g["quat"]] * 9)
        grip = _preshaped(jnp.array([0, 0, 0, 1, 1, 1, 1, 1, 0, 0], jnp.float32), g)
        times = _key_times(SWEEP_TIMES)
    else:
        obj_c = slot_pos[task.obj] + slot_rot[task.obj] @ lab["bounds"][task.obj].mean(0)
        c_tcp = R_g.T @ (obj_c - g["pos"])  # the carrot's centre in the hand (assumed rigid once grasped)
        cont_heading = _heading(slot_rot[task.cont])
        want = cont_heading + (jnp.pi / 4 if task.goal == "inside" else jnp.pi / 2)
        dyaw = _wrap_half_pi(want - _heading(slot_rot[task.obj]))
        R_new = _yaw_rot(dyaw) @ R_g
        half_z = 0.5 * (lab["bounds"][task.obj, 1, 2] - lab["bounds"][task.obj, 0, 2])
        if task.goal == "inside":
            # goal: interior centre at wall-top height (start pose of the bin).
            target_c = goal.at[2].add(half_z + PLACE_DROP)
            above_c = target_c + jnp.array([0.0, 0.0, 0.03])
        else:
            target_c = goal.at[2].set(half_z + BESIDE_DROP)
            above_c = target_c + jnp.array([0.0, 0.0, 0.08])
        place = target_c - R_new @ c_tcp
        above = above_c - R_new @ c_tcp
        retreat = place + jnp.array([0.0, 0.0, 0.1])
        q_new = tr.mat_to_quat(R_new)
        pos = jnp.stack([tcp_pos, g["pre_pos"], g["pos"], g["pos"], lift, above, place, place, retreat, retreat])
        quat = jnp.stack([tcp_quat, g["quat"], g["quat"], g["quat"], g["quat"]] + [q_new] * 5)
        grip = _preshaped(jnp.array([0, 0, 0, 1, 1, 1, 1, 0, 0, 0], jnp.float32), g)
        times = _key_times(PICK_TIMES)
    return {"key_pos": pos, "key_quat": quat, "key_g": grip, "key_bezier": jnp.zeros(NUM_KEYS, bool),
            "key_t": times, "bz_knots": knots, "bz_ctrl": ctrl, "bz_quats": bq, "grasp_ok": g["ok"]}


def replan_sweep(task: TaskDef, plan, tcp_pos, tcp_quat, slot_pos, slot_rot, lab) -> dict:
    """Sweeping keys after the lift, from the measured brush-in-hand pose (one env)."""
    R_tcp = tr.quat_to_mat(tcp_quat)
    tool, obj, cont = task.tool, task.obj, task.cont
    f_w = slot_pos[tool] + slot_rot[tool] @ lab["tool_points"][tool, 0]  # front face centre of the head
    d_w = slot_rot[tool] @ lab["tool_dirs"][tool, 0]
    f_tcp = R_tcp.T @ (f_w - tcp_pos)
    # Sweep inwards through the dustpan's open side (its body +x is the outward normal).
    u = -(slot_rot[cont] @ jnp.array([1.0, 0.0, 0.0]))
    u = u.at[2].set(0.0)
    u = u / jnp.maximum(jnp.linalg.norm(u), 1e-6)
    d_h = d_w.at[2].set(0.0)
    d_h = d_h / jnp.maximum(jnp.linalg.norm(d_h), 1e-6)
    dyaw = jnp.arctan2(d_h[0] * u[1] - d_h[1] * u[0], jnp.dot(d_h, u))
    R_new = _yaw_rot(dyaw) @ R_tcp
    b = lab["bounds"][obj]
    obj_c = slot_pos[obj] + slot_rot[obj] @ b.mean(0)
    radius = 0.5 * jnp.min(b[1, 1:] - b[0, 1:])
    head_half_z = lab["geom_size"][tool * 2, 2]  # obj{tool}_box is the head (assets: tools are [head, handle])
    f_z = head_half_z + SWEEP_CLEARANCE
    inner = slot_pos[cont] + slot_rot[cont] @ lab["interior_center"][cont]
    f_start = (obj_c - u * (radius + SWEEP_STANDOFF)).at[2].set(f_z)
    f_end = (inner - u * radius).at[2].set(f_z)
    start = f_start - R_new @ f_tcp
    end = f_end - R_new @ f_tcp
    above = start + jnp.array([0.0, 0.0, 0.08])
    retreat = end + jnp.array([0.0, 0.0, 0.1])
    q_new = tr.mat_to_quat(R_new)
    pos = plan["key_pos"].at[5:].set(jnp.stack([above, start, end, end, retreat]))
    quat = plan["key_quat"].at[5:].set(jnp.broadcast_to(q_new, (5, 4)))
    return {**plan, "key_pos": pos, "key_quat": quat}


def oracle_action(task: TaskDef, plan, t, tcp_pos, tcp_quat, slot_pos, slot_rot, lab):
    """(action [10], plan) at control step t: replans the sweep at the end of the lift."""
    if task.goal == "sweep":
        at_lift = t == plan["key_t"][prim.K_LIFT]
        new = replan_sweep(task, plan, tcp_pos, tcp_quat, slot_pos, slot_rot, lab)
        plan = jax.tree_util.tree_map(lambda a, b: jnp.where(at_lift, a, b), new, plan)
    pos, quat, g = prim.target_at(plan, t)
    return prim.action_from_target(pos, quat, g), plan
