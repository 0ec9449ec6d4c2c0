"""Evaluation tasks: scene layouts built from held-out assets, keypoints, and success checks.

Every task uses only the asset library's evaluation split (`franka_scene.assets.EVAL_KINDS`: carrot, brush,
dustpan, bin), so no evaluated object kind was seen in training. Scenes are written into the fixed slots of
`franka_scene.scene` (roles below are fixed slot indices, so one compiled program serves every task's batch).

  sweeping      brush (obj0, handle at 25-55 deg to the table's front edge), carrot (obj1) in front of the
                open side of a dustpan (cont0). Success: the brush was lifted (> 3 cm) and brought beside the
                carrot (its functional point within 6 cm of the carrot's surface), the carrot ends fully
                inside the dustpan (every surface point inside the dustpan's interior footprint, below its
                wall top), and the dustpan moved less than 10 cm.
  pick_place    carrot (obj0) and an open bin (cont0). Success: the carrot's centre ends inside the bin's
                interior box and the bin moved less than 2 cm.
  place_beside  carrot (obj0) and a bin (cont0) that must stay still; the carrot goes on the table in front
                of the bin (goal 6 cm beyond its -x wall, in the bin's frame). Success: the carrot's centre
                within 4 cm (horizontally) of the goal, resting on the table (< 5 cm up), and the bin moved
                less than 2 cm. Keypoints lie on both objects; the bin's targets are constant.
  place_front   place_beside's goal and success check in pick_place's scenes: for one seed the two tasks have
                the same scenes and the same 48 carrot keypoints (so the same c[0]); only the spec's later
                targets differ. A policy that ignores the spec rolls out identically in both (the evaluation's
                keys are the task-independent batch seeds), so no scene can succeed at both: the pair
                measures whether a policy reads its spec.

Displacements are horizontal (xy) distances of the slot body origin from its settled start. Every task also
reports two diagnostics, not success terms: the task object's highest rise over the episode (`object_lift`,
body origin; `object_lifted` > 3 cm), which tells a failed grasp from a failed placement, and the TCP's
closest approach to the object's surface (`object_reach`, to the nearest of its surface points;
`object_reached` < 2.5 cm), which tells a hand that never came to the object from a grasp that missed or slipped.
Three more split the grasp itself: `closed_near` (the close command, g >= GRIP_CLOSED, given while the TCP was
within 2.5 cm of the object: the policy decided to grasp there), `object_gripped` (for at least GRIP_FRAMES such
frames the fingers had stalled more than GRIP_GAP wider than commanded: something was between them), so that a
hand that reached the object and did not lift it is one that never closed there, closed on nothing, or held it
and lost it or never lifted; and `grasp_tilt`, at the first such closing frame, the angle (deg) between the TCP's
closing axis and the plane normal to the object's annotated grasp axis (0 = an antipodal grasp across it; 90 =
closing along it; NaN if the gripper never closed near it), which tells a crossed grasp from an offset one. At
the same frame, `grasp_turn` is the angle between the closing axis and the one the TCP had at the episode's
start (sign-free: the fingers are symmetric), and `start_tilt` the tilt that start axis would have there: a
hand that never turned shows grasp_turn ~0 and grasp_tilt = start_tilt. `grasp_slide` is how far along the
annotated grasp axis the TCP was, at that frame, beyond the grasp region (its centre +- half length; 0 inside it),
which tells a grasp of a tool's handle from one of its head.
In a task with a tool (sweeping), the same grasp terms of the tool, the hand's object there, are reported with a
`tool_` prefix (`tool_reach`, `tool_reached`, `tool_closed_near`, `tool_gripped`, `tool_grasp_tilt`,
`tool_grasp_slide`, `tool_last_hold_frame`, ...): the brush must be gripped before anything else can succeed,
while the task object's terms describe a carrot the brush, not the hand, should touch.
Four more split a failed placement (a lifted object that did not end at its goal): while the object is lifted
(body origin > 3 cm above its start), `carry_goal_dist` is the smallest horizontal distance of its centre from
the goal point (the container's interior centre for "inside" and "sweep", the goal on the table for "beside";
NaN if never lifted), `drop_goal_dist` that distance at the last lifted frame (where it was set down or
dropped) and `carry_frames` the number of lifted frames; `goal_dist` is the same distance at the end. An
object carried over the bin and released outside it shows a small carry_goal_dist and a larger
drop_goal_dist; one never brought there a large carry_goal_dist.
Two more time the release: `last_hold_frame`, the last frame (control step, from 0) whose fingers were
commanded closed near the object and stalled on it (-1: never), and `held_at_end`, whether the episode's last
frame was one: a lifted object that failed while still in the hand ran out of time.
Success is a pure function of (task info, settled start poses, the running monitors, final poses); see `success`.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from franka_scene import assets as A
from franka_scene import robot as robot_lib
from franka_scene import scene as scene_lib

TASKS = ("sweeping", "pick_place", "place_beside", "place_front")
LAYOUTS = ("sweeping", "pick_place", "place_beside")  # scene distributions; a scene's seed is (seed, layout)
N_OBJ = scene_lib.N_OBJ
CONT0 = N_OBJ  # slot index of cont0
NUM_KEYPOINTS = 48  # dense keypoints per episode (all granularities are subsets)


@dataclasses.dataclass(frozen=True)
class TaskDef:
    """name; tool / obj / cont: slot indices (-1 none); keypoint_share: (slot, count) pairs summing to
    NUM_KEYPOINTS; container_tol: m the container may move; length: control steps of an episode; layout: the
    scene distribution (LAYOUTS); goal: what success asks ("sweep" the object into the container, put it
    "inside" the container, place it on the table "beside" the container)."""

    name: str
    tool: int
    obj: int
    cont: int
    keypoint_share: tuple
    container_tol: float
    length: int
    layout: str
    goal: str


# Episode lengths (control steps of 0.05 s). A policy moves at its training data's pace, not the oracle's:
# the collector's random 6-DoF primitive closes the gripper at step 42 and opens it at 124, its tool use opens
# at 126 (coil_jax.data.primitives.default_phases), where the oracle opens at 100 (pick) and 122 (sweep). In
# 120-step episodes the s40 GPU policy closed on the carrot at ~42 like its data and, in most failed
# pick-and-place episodes, still held it over the bin at the end; these lengths leave 1.5-2 s past the data's
# release (test_task_lengths_leave_time_past_the_collectors_release).
PICK_LENGTH, SWEEP_LENGTH = 160, 170

TASK_DEFS = {
    "sweeping": TaskDef("sweeping", 0, 1, CONT0, ((0, 24), (1, 24)), 0.10, SWEEP_LENGTH, "sweeping", "sweep"),
    "pick_place": TaskDef("pick_place", -1, 0, CONT0, ((0, 48),), 0.02, PICK_LENGTH, "pick_place", "inside"),
    "place_beside": TaskDef("place_beside", -1, 0, CONT0, ((0, 24), (CONT0, 24)), 0.02, PICK_LENGTH,
                            "place_beside", "beside"),
    "place_front": TaskDef("place_front", -1, 0, CONT0, ((0, 48),), 0.02, PICK_LENGTH, "pick_place", "beside"),
}

# success thresholds (m)
TOOL_LIFT = 0.03
OBJECT_LIFT = 0.03  # the diagnostic part object_lifted (not a success term)
# the diagnostic part object_reached (not a success term): a TCP between the pads of a grasp of the carrot
# (radius 13-17 mm, surface points ~6 mm apart) is 13-20 mm from its nearest surface point
OBJECT_REACH = 0.025
# the diagnostics closed_near / object_gripped: the close command is g >= GRIP_CLOSED (the data's approach
# pre-shapes stay below 0.7, its close command is 1); fingers commanded closed that moved less than GRIP_STALL in a
# control step (closing in free air they move up to robot.GRIPPER_SPEED * ctrl_dt, 7.5 mm at 20 Hz) more than
# GRIP_GAP wider than the commanded opening (in free air they settle at it) hold something; GRIP_FRAMES such
# frames near the object count as a grip
GRIP_CLOSED = 0.9
GRIP_GAP = 0.005
GRIP_STALL = 0.001
GRIP_FRAMES = 3
TOOL_BESIDE = 0.06
PLACE_TOL = 0.04
PLACE_MAX_Z = 0.05
BESIDE_GAP = 0.06


def get_task(name: str) -> TaskDef:
    if name not in TASK_DEFS:
        raise ValueError(f"task: expected one of {TASKS}, got {name!r}")
    return TASK_DEFS[name]


def _yaw_quat(yaw: float) -> np.ndarray:
    return A.axis_angle_quat([0, 0, 1], yaw)


def _rot2(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


# ---------------------------------------------------------------------------------------------- layouts
def _layout_sweeping(rng):
    """[(slot, asset, xy, yaw)] and task extras for one env."""
    pan = A.sample("dustpan", rng, "eval")
    carrot = A.sample("carrot", rng, "eval")
    brush = A.sample("brush", rng, "eval")
    # The dustpan's open side (body +x) faces world -y, towards the carrot and the brush.
    pan_yaw = -np.pi / 2 + rng.uniform(-0.15, 0.15)
    pan_xy = np.array([rng.uniform(0.46, 0.54), rng.uniform(0.23, 0.27)])
    hx = pan.geoms[0].size[0]
    lip = pan_xy + _rot2(pan_yaw) @ np.array([hx, 0.0])  # centre of the open edge
    out = _rot2(pan_yaw) @ np.array([1.0, 0.0])  # outward normal of the opening (world xy)
    c_bounds = carrot.bounds.mean(0)[:2]
    carrot_yaw = pan_yaw + np.pi / 2 + rng.uniform(-0.15, 0.15)  # axis parallel to the opening
    carrot_center = lip + out * rng.uniform(0.05, 0.07) + rng.uniform(-0.02, 0.02) * np.array([out[1], -out[0]])
    carrot_xy = carrot_center - _rot2(carrot_yaw) @ c_bounds
    # Brush: handle at 25-55 deg to the front edge (the y axis), head pointing towards the carrot's side.
    angle = np.deg2rad(rng.uniform(25, 55))
    brush_yaw = np.pi / 2 - angle
    brush_xy = np.array([carrot_center[0] - rng.uniform(0.03, 0.07), carrot_center[1] - rng.uniform(0.17, 0.20)])
    return [(0, brush, brush_xy, brush_yaw), (1, carrot, carrot_xy, carrot_yaw),
            (CONT0, pan, pan_xy, pan_yaw)], np.zeros(3)


def _layout_bin_and_carrot(rng, layout, goal):
    bin_ = A.sample("bin", rng, "eval")
    carrot = A.sample("carrot", rng, "eval")
    bin_yaw = rng.uniform(-0.3, 0.3)
    if layout == "pick_place":
        bin_xy = np.array([rng.uniform(0.45, 0.55), rng.uniform(0.12, 0.2)])
        carrot_c = np.array([rng.uniform(0.45, 0.58), rng.uniform(-0.22, -0.12)])
    else:
        bin_xy = np.array([rng.uniform(0.55, 0.62), rng.uniform(0.1, 0.18)])
        carrot_c = np.array([rng.uniform(0.40, 0.52), rng.uniform(-0.25, -0.15)])
    carrot_yaw = rng.uniform(-np.pi / 2, np.pi / 2)
    carrot_xy = carrot_c - _rot2(carrot_yaw) @ carrot.bounds.mean(0)[:2]
    if goal == "inside":
        it = bin_.interior
        goal_xy = bin_xy + _rot2(bin_yaw) @ it.center[:2]
        goal = np.array([*goal_xy, 2 * A.WALL_HALF + 2 * it.half[2]])
    else:
        hx = bin_.geoms[0].size[0]
        goal_xy = bin_xy + _rot2(bin_yaw) @ np.array([-(hx + BESIDE_GAP), 0.0])
        goal = np.array([*goal_xy, 0.0])
    return [(0, carrot, carrot_xy, carrot_yaw), (CONT0, bin_, bin_xy, bin_yaw)], goal


def sample_task_scenes(task: str, mj_model, num_envs: int, seed: int,
                       config: scene_lib.SceneConfig = scene_lib.SceneConfig()):
    """Scenes of `task` for `num_envs` envs (numpy). Returns (SceneParams, info dict of numpy arrays:
    goal [E, 3] (task-specific placement goal of the object's centre, base frame), kp_slot [E, M] int32 and
    kp_local [E, M, 3] (the dense keypoints: slot and body-frame surface point))."""
    td = get_task(task)
    layout = scene_lib.scene_layout(mj_model)
    P = config.num_surface_points
    p = scene_lib._empty_params(num_envs, mj_model.nq, P)
    goals = np.zeros((num_envs, 3))
    kp_slot = np.zeros((num_envs, NUM_KEYPOINTS), np.int32)
    kp_local = np.zeros((num_envs, NUM_KEYPOINTS, 3), np.float32)
    ss = np.random.SeedSequence([int(seed), LAYOUTS.index(td.layout)])
    for e, child in enumerate(ss.spawn(num_envs)):
        env_seed = int(child.generate_state(1, np.uint64)[0] >> np.uint64(2))
        rng = np.random.default_rng(env_seed)
        p["seed"][e] = env_seed
        p["qpos"][e] = layout.home_qpos
        if td.layout == "sweeping":
            placed, goal = _layout_sweeping(rng)
        else:
            placed, goal = _layout_bin_and_carrot(rng, td.layout, td.goal)
        goals[e] = goal
        filled = set()
        for s, asset, xy, yaw in placed:
            scene_lib._write_asset(p, e, s, asset, P, rng)
            quat = A.quat_mul(_yaw_quat(yaw), asset.rest_quats[0])
            pos = np.array([xy[0], xy[1], scene_lib.TABLE_Z + asset.rest_heights[0] + config.drop_height])
            adr = layout.slot_qpos_adr[s]
            p["qpos"][e, adr:adr + 7] = np.concatenate([pos, quat])
            p["active"][e, s] = True
            p["asset_kind"][e, s] = A.kind_id(asset.kind)
            p["support"][e, s] = -1
            filled.add(s)
        for s in range(scene_lib.N_SLOT):
            if s not in filled:
                scene_lib.park_slot(p, e, s, layout.slot_qpos_adr[s], config.parking, P, rng)
        i = 0
        for s, count in td.keypoint_share:
            idx = rng.choice(P, size=count, replace=False)
            kp_slot[e, i:i + count] = s
            kp_local[e, i:i + count] = p["surface_points"][e, s, idx]
            i += count
    params = scene_lib.SceneParams(**p)
    scene_lib._fill_invweight(mj_model, layout, params)
    return params, {"goal": goals.astype(np.float32), "kp_slot": kp_slot, "kp_local": kp_local}


# ---------------------------------------------------------------------------------------------- success (JAX)
LABEL_KEYS = ("surface_points", "bounds", "interior_center", "interior_half", "tool_points", "tool_dirs", "tool_primitive",
              "grasp_center", "grasp_axis", "grasp_half_length", "grasp_close_dir", "grasp_width", "geom_size")


def labels_from_params(params) -> dict:
    """The label arrays the oracle and the success checks read (jnp, leading axis E)."""
    return {k: jnp.asarray(getattr(params, k)) for k in LABEL_KEYS}


def _surface(slot: int, slot_pos, slot_rot, lab):
    """A slot's surface points [P, 3] in the frame of slot_pos / slot_rot (one env)."""
    return slot_pos[slot] + lab["surface_points"][slot] @ slot_rot[slot].T


def _goal_xy(td: TaskDef, slot_pos, slot_rot, lab, goal):
    """One env: where the task object must go, horizontally [2] (world): the goal on the table for "beside"
    (fixed relative to the bin's start pose), the container's interior centre now otherwise."""
    if td.goal == "beside":
        return goal[:2]
    return (slot_pos[td.cont] + slot_rot[td.cont] @ lab["interior_center"][td.cont])[:2]


def _object_center(td: TaskDef, slot_pos, slot_rot, lab):
    """One env: the task object's bounding-box centre [3] (world)."""
    return slot_pos[td.obj] + slot_rot[td.obj] @ lab["bounds"][td.obj].mean(0)


def _grasp_keys(prefix: str) -> dict:
    """Monitor keys of one slot's grasp diagnostics: the task object's (prefix "") or the tool's ("tool_")."""
    names = ("reach", "close_near", "grip_frames", "grasp_tilt", "grasp_turn", "start_tilt", "last_hold",
             "grasp_slide")
    return {n: (f"tool_{n}" if prefix else ("object_reach" if n == "reach" else n)) for n in names}


def _grasp_init(prefix: str) -> dict:
    k = _grasp_keys(prefix)
    nan = jnp.full((), jnp.nan)
    return {k["reach"]: jnp.full((), jnp.inf), k["close_near"]: jnp.zeros((), jnp.int32),
            k["grip_frames"]: jnp.zeros((), jnp.int32), k["grasp_tilt"]: nan, k["grasp_turn"]: nan,
            k["start_tilt"]: nan, k["last_hold"]: jnp.full((), -1, jnp.int32), k["grasp_slide"]: nan}


def init_monitor(closing0=None) -> dict:
    """Running per-env quantities over an episode (one env): the task object's lift (max rise of the body
    origin) and the TCP's distance to its surface (min), the frames commanded closed near it and those of them
    with stalled fingers (counts; the previous frame's opening), the grasp's angles at the first such closing
    (grasp_tilt, grasp_turn, start_tilt; NaN until then) and there how far along the grasp axis the TCP was past
    the annotated grasp region (grasp_slide), the carry (frames lifted, the object's horizontal distance from its
    goal while lifted: min and at the last lifted frame; NaN until lifted), the hold (the frames seen and the last
    one whose fingers were commanded closed near the object and stalled on it: -1 until then), the tool's lift and
    tool-object distance (min), and the same grasp diagnostics of the tool (keys `tool_*`; `update_monitor` fills
    them only in a task with a tool).
    closing0 [3]: the TCP's closing axis (y) at the episode's start, which grasp_turn and start_tilt compare
    against (None: they stay NaN)."""
    closing0 = jnp.full((3,), jnp.nan) if closing0 is None else jnp.asarray(closing0, jnp.float32)
    return {"object_lift": jnp.zeros(()), **_grasp_init(""), **_grasp_init("tool_"),
            "prev_opening": jnp.full((), jnp.inf), "closing0": closing0,
            "carry_frames": jnp.zeros((), jnp.int32), "carry_goal_dist": jnp.full((), jnp.nan),
            "drop_goal_dist": jnp.full((), jnp.nan), "frame": jnp.zeros((), jnp.int32),
            "tool_lift": jnp.zeros(()), "tool_dist": jnp.full((), jnp.inf)}


def _grasp_update(mon: dict, prefix: str, slot: int, slot_pos, slot_rot, lab, tcp_pos, tcp_rot, stalled,
                  grip_cmd) -> dict:
    """One slot's grasp diagnostics after this frame (`update_monitor`'s arguments; stalled [] bool: the
    fingers stalled wider than commanded)."""
    k = _grasp_keys(prefix)
    reach = jnp.min(jnp.linalg.norm(_surface(slot, slot_pos, slot_rot, lab) - tcp_pos, axis=-1))
    close_near = (grip_cmd >= GRIP_CLOSED) & (reach < OBJECT_REACH)
    axis = slot_rot[slot] @ lab["grasp_axis"][slot]
    tilt = jnp.degrees(jnp.arcsin(jnp.clip(jnp.abs(tcp_rot[:, 1] @ axis), 0.0, 1.0)))
    # a hand that never turned closes along its start axis: its tilt is then start_tilt and its turn ~0
    turn = jnp.degrees(jnp.arccos(jnp.clip(jnp.abs(tcp_rot[:, 1] @ mon["closing0"]), 0.0, 1.0)))
    start_tilt = jnp.degrees(jnp.arcsin(jnp.clip(jnp.abs(mon["closing0"] @ axis), 0.0, 1.0)))
    # how far along the grasp axis the TCP is beyond the annotated region (centre +- half_length, body frame): 0
    # inside it; a tool closed on its head instead of its handle is several cm off (the offset across the axis,
    # e.g. a TCP above a handle's centre line, is the reach's business)
    along = ((tcp_pos - slot_pos[slot]) @ slot_rot[slot] - lab["grasp_center"][slot]) @ lab["grasp_axis"][slot]
    slide = jnp.maximum(jnp.abs(along) - lab["grasp_half_length"][slot], 0.0)
    first = close_near & jnp.isnan(mon[k["grasp_tilt"]])
    held = close_near & stalled
    return {**mon, k["reach"]: jnp.minimum(mon[k["reach"]], reach),
            k["close_near"]: mon[k["close_near"]] + close_near.astype(jnp.int32),
            k["grip_frames"]: mon[k["grip_frames"]] + held.astype(jnp.int32),
            k["last_hold"]: jnp.where(held, mon["frame"], mon[k["last_hold"]]),
            k["grasp_tilt"]: jnp.where(first, tilt, mon[k["grasp_tilt"]]),
            k["grasp_turn"]: jnp.where(first, turn, mon[k["grasp_turn"]]),
            k["start_tilt"]: jnp.where(first, start_tilt, mon[k["start_tilt"]]),
            k["grasp_slide"]: jnp.where(first, slide, mon[k["grasp_slide"]])}


def update_monitor(td: TaskDef, mon: dict, slot_pos, slot_rot, start_pos, lab, tcp_pos, tcp_rot, opening,
                   grip_cmd, goal) -> dict:
    """One env. slot_pos [S, 3], slot_rot [S, 3, 3] now; start_pos [S, 3] settled start (body origins);
    tcp_pos [3], tcp_rot [3, 3] (columns: the TCP axes; y = closing), the finger opening [] (m) now (the same
    frame); grip_cmd [] the frame's action g (1 = closed; coil_jax.control.ik.action_to_pose's opening map);
    goal [3] the task's goal (`sample_task_scenes`' info; used by "beside")."""
    commanded = robot_lib.GRIPPER_MAX_OPENING * (1.0 - jnp.clip(grip_cmd, 0.0, 1.0))
    stalled = (opening > commanded + GRIP_GAP) & (jnp.abs(opening - mon["prev_opening"]) < GRIP_STALL)
    mon = _grasp_update(mon, "", td.obj, slot_pos, slot_rot, lab, tcp_pos, tcp_rot, stalled, grip_cmd)
    rise = slot_pos[td.obj, 2] - start_pos[td.obj, 2]
    up = rise > OBJECT_LIFT
    to_goal = jnp.linalg.norm(_object_center(td, slot_pos, slot_rot, lab)[:2]
                              - _goal_xy(td, slot_pos, slot_rot, lab, goal))
    mon = {**mon, "object_lift": jnp.maximum(mon["object_lift"], rise),
           "prev_opening": jnp.asarray(opening, jnp.float32),
           "carry_frames": mon["carry_frames"] + up.astype(jnp.int32),
           "carry_goal_dist": jnp.fmin(mon["carry_goal_dist"], jnp.where(up, to_goal, jnp.nan)),  # fmin skips NaN
           "drop_goal_dist": jnp.where(up, to_goal, mon["drop_goal_dist"])}
    if td.tool < 0:
        return {**mon, "frame": mon["frame"] + 1}
    # the hand's object in a tool task: sweeping's failures begin at the brush's grasp
    mon = _grasp_update(mon, "tool_", td.tool, slot_pos, slot_rot, lab, tcp_pos, tcp_rot, stalled, grip_cmd)
    lift = slot_pos[td.tool, 2] - start_pos[td.tool, 2]
    fp = slot_pos[td.tool] + slot_rot[td.tool] @ lab["tool_points"][td.tool, 0]
    obj_c = _object_center(td, slot_pos, slot_rot, lab)
    radius = 0.5 * jnp.min(lab["bounds"][td.obj, 1, 1:] - lab["bounds"][td.obj, 0, 1:])  # capsule radius
    dist = jnp.linalg.norm(fp[:2] - obj_c[:2]) - radius
    return {**mon, "frame": mon["frame"] + 1, "tool_lift": jnp.maximum(mon["tool_lift"], lift),
            "tool_dist": jnp.minimum(mon["tool_dist"], dist)}


def _inside_container(points_w, cont_pos, cont_rot, lab, cont, margin=0.0):
    """points_w [N, 3] -> [N] bool: inside the container's interior box (footprint, below the wall top)."""
    local = (points_w - cont_pos) @ cont_rot  # R^T (p - x)
    c, h = lab["interior_center"][cont], lab["interior_half"][cont]
    d = jnp.abs(local - c)
    return (d[:, 0] <= h[0] - margin) & (d[:, 1] <= h[1] - margin) & (local[:, 2] <= c[2] + h[2]) & \
        (local[:, 2] >= c[2] - h[2] - 0.01)


def _grasp_parts(mon: dict, prefix: str) -> dict:
    """The success parts of one slot's grasp diagnostics (module doc; prefix "" the task object, "tool_" the
    tool): reach, reached, close_near, closed_near, grip_frames, gripped, the angles, grasp_slide, last_hold_frame
    and held_at_end."""
    k = _grasp_keys(prefix)
    owner = prefix or "object_"  # object_reached / tool_reached, object_gripped / tool_gripped
    return {k["reach"]: mon[k["reach"]], f"{owner}reached": mon[k["reach"]] < OBJECT_REACH,
            k["close_near"]: mon[k["close_near"]], f"{prefix}closed_near": mon[k["close_near"]] > 0,
            k["grip_frames"]: mon[k["grip_frames"]], f"{owner}gripped": mon[k["grip_frames"]] >= GRIP_FRAMES,
            **{k[n]: mon[k[n]] for n in ("grasp_tilt", "grasp_turn", "start_tilt", "grasp_slide")},
            f"{prefix}last_hold_frame": mon[k["last_hold"]],
            f"{prefix}held_at_end": (mon["frame"] > 0) & (mon[k["last_hold"]] == mon["frame"] - 1)}


def success(td: TaskDef, slot_pos, slot_rot, start_pos, mon, lab, goal, nan) -> tuple[jax.Array, dict]:
    """One env: (success [] bool, components dict). slot_pos/rot final, start_pos [S, 3] settled start."""
    cont_moved = jnp.linalg.norm(slot_pos[td.cont, :2] - start_pos[td.cont, :2])
    cont_ok = cont_moved < td.container_tol
    obj_c = _object_center(td, slot_pos, slot_rot, lab)
    goal_dist = jnp.linalg.norm(obj_c[:2] - _goal_xy(td, slot_pos, slot_rot, lab, goal))
    # object_lifted and the grasp terms are diagnostics, not success terms: they tell where a failure happened.
    parts = {"container_moved": cont_moved, "container_ok": cont_ok, "nan": nan, "object_lift": mon["object_lift"],
             "object_lifted": mon["object_lift"] > OBJECT_LIFT, **_grasp_parts(mon, ""),
             "carry_frames": mon["carry_frames"], "carry_goal_dist": mon["carry_goal_dist"],
             "drop_goal_dist": mon["drop_goal_dist"], "goal_dist": goal_dist}
    if td.tool >= 0:
        parts.update(_grasp_parts(mon, "tool_"))
    if td.goal == "sweep":
        pts = _surface(td.obj, slot_pos, slot_rot, lab)
        inside = jnp.all(_inside_container(pts, slot_pos[td.cont], slot_rot[td.cont], lab, td.cont))
        lifted = mon["tool_lift"] > TOOL_LIFT
        beside = mon["tool_dist"] < TOOL_BESIDE
        parts.update(object_inside=inside, tool_lifted=lifted, tool_beside=beside)
        ok = inside & lifted & beside & cont_ok
    elif td.goal == "inside":
        inside = _inside_container(obj_c[None], slot_pos[td.cont], slot_rot[td.cont], lab, td.cont)[0]
        parts.update(object_inside=inside)
        ok = inside & cont_ok
    else:
        # The goal is fixed relative to the bin's *start* pose (the bin must not move anyway).
        placed = (goal_dist < PLACE_TOL) & (obj_c[2] < PLACE_MAX_Z)
        parts.update(place_error=goal_dist, object_placed=placed)
        ok = placed & cont_ok
    return ok & ~nan, parts
