"""The slot-based tabletop scene (one MJCF for every env) and the per-env scene sampler.

World layout: the table top is at world z = TABLE_Z (= 0, so the world frame *is* the robot base frame;
code should still add BASE_POS when converting), the robot base `fr3_link0` sits at BASE_POS on the
table's back edge, x points over the table. The floor is TABLE_HEIGHT below the top.

Slots (see docs/ARCHITECTURE.md): N_OBJ object slots `obj{i}` (free joint `obj{i}_free`, geoms `obj{i}_box`
and `obj{i}_cap`) and N_CONT container slots `cont{j}` (free joint `cont{j}_free`, geoms `cont{j}_w0..w4`).
Slot order everywhere is obj0..obj4, cont0, cont1 (S = N_SLOT = 7); slot geom order is obj0_box, obj0_cap,
..., obj4_cap, cont0_w0..w4, cont1_w0..w4 (G = N_SLOT_GEOMS = 20). Inactive slots hold a small cube / a
flat plate, parked behind the robot (PARK_XY) out of everything's way: by default (SceneConfig.parking =
"float") PARK_FLOAT_Z above the table, beyond the arm's reach, weightless (body_gravcomp = 1, set per env
in SceneParams.body_gravcomp) and touching nothing, so they add no contact; with parking = "floor" they
rest on the floor, which then collides with slot bodies through frictionless condim-1 contacts.

Collision bits (contype = own bit, conaffinity = what it hits): table 1 (hits 2|4|8|16), floor 0 (hits
nothing with float parking, else 8|16: the arm cannot reach it), arm 2,
gripper 4, objects 8 (hit 1|4|8|16), container bottom plates 16 (hit 1|2|4|8), container walls w1..w4
32 (hit 2|4|8: never the table or floor): containers never collide with each other, the arm never
touches objects (only the gripper does). The table's collision geom is by default (table_collision =
"plane") a plane at the table top: MJX's plane functions are the cheapest it has and plane pairs skip
the broad-phase cap; a plane is infinite for collisions, so an object pushed past the table's edge stays
at table height, and the collector's "nothing fell" check tests the table's xy extent. The shoulder
links fr3_link1/2 are excluded from the world body (table, floor), links 0-2 from the containers.

Finger pads: condim 4 (SceneConfig.pad_condim; torsional friction). MJX allocates max_contact_points
contacts per condim group, so they cost 6 * 32 constraint rows every step, but cheaper pads lose grasps:
on the CPU, 72 attempts each (shards 1-3 of experiments/configs/collect_default.py, 24 envs), condim-4
pads kept 44, condim-3 pads 35, condim-3 pads with explicit condim-4 <pair>s of one pad and the object
capsules (torsion doubled) 38, the same pairs on the object boxes too 36 ("held" failures 27 / 37 / 33 /
35); the pairs on both pads reproduce condim-4 pads exactly and save no rows.

`sample_scenes` draws per env 0-2 containers on the table, then 1-5 objects/tools (at most `max_tools`
tools), each on the table (p = 0.6) or inside a container (p = 0.4), non-overlapping, with a random
resting pose and yaw, dropped from `drop_height` above their support. `apply_scene` writes one env
into a MuJoCo C model/data; `settle_check` steps it and reports penetration and residual motion.
"""
import copy
import functools
import math
import warnings
from dataclasses import dataclass, field, fields

import mujoco
import numpy as np

from franka_scene import assets as A
from franka_scene import cameras as C

N_OBJ, N_CONT = 5, 2
N_SLOT = N_OBJ + N_CONT
OBJ_GEOMS, CONT_GEOMS = 2, 5
N_SLOT_GEOMS = N_OBJ * OBJ_GEOMS + N_CONT * CONT_GEOMS
MAX_TOOL_POINTS = 2  # functional points per tool (padded)
TOOL_PRIMITIVES = ("push", "poke", "cut", "hook", "sweep")

TABLE_Z = 0.0
TABLE_HEIGHT = 0.75
TABLE_X = (-0.25, 1.0)  # table top extent in the base frame
TABLE_Y = (-0.7, 0.7)
FLOOR_Z = TABLE_Z - TABLE_HEIGHT
BASE_POS = np.array([0.0, 0.0, TABLE_Z])

# collision bits
WORLD_BIT, ARM_BIT, GRIPPER_BIT, OBJ_BIT, CONT_BIT, WALL_BIT = 1, 2, 4, 8, 16, 32
WORLD_AFFINITY = ARM_BIT | GRIPPER_BIT | OBJ_BIT | CONT_BIT
OBJ_AFFINITY = WORLD_BIT | GRIPPER_BIT | OBJ_BIT | CONT_BIT
CONT_AFFINITY = WORLD_BIT | ARM_BIT | GRIPPER_BIT | OBJ_BIT
# container walls w1..w4 stand on their bottom plate: they meet the arm, the gripper and objects, never the
# table or the floor (the plate's edge touches first however the container tilts, short of flipping over)
WALL_AFFINITY = ARM_BIT | GRIPPER_BIT | OBJ_BIT

# parking spots behind the robot, one per slot (x, y), far apart (on the floor or PARK_FLOAT_Z high)
PARK_XY = np.array([[-0.6, -0.6 + 0.3 * i] for i in range(N_OBJ)] + [[-1.0, -0.35 + 0.7 * j] for j in range(N_CONT)])
PARK_CUBE_HALF = 0.02
# float parking height: above anything the gripper reaches (the FR3 stretched upright ends ~1.3 m high)
PARK_FLOAT_Z = TABLE_Z + 1.6
PARKING_MODES = ("float", "floor")
TABLE_COLLISION_MODES = ("plane", "box")
EXCLUDED_ARM_LINKS = ("fr3_link0", "fr3_link1", "fr3_link2")
TABLE_EXCLUDED_ARM_LINKS = ("fr3_link1", "fr3_link2")
PAD_GEOMS = ("left_pad", "right_pad")
PARK_PLATE_HALF = (0.05, 0.05, A.WALL_HALF)


@dataclass(frozen=True)
class SceneConfig:
    """Scene build + sampling options (MJX-relevant physics options included)."""
    timestep: float = 0.005
    iterations: int = 10
    ls_iterations: int = 10
    # MJX custom numerics, kept equal to coil_jax/sim/config.py's (H100 sweep at E = 4096)
    max_contact_points: int = 32  # contacts kept per condim group
    max_geom_pairs: int = 8  # pairs kept per collision function (broad phase)
    # Finger pads' contact dimension. 4 (the robot's: torsional friction) keeps a held tool from pivoting in
    # the grasp under a lever arm (the sweeping oracle fails with 3) and keeps more random 6-DoF grasps held
    # (module doc); 3 saves 6 * max_contact_points constraint rows per step.
    pad_condim: int = 4
    parking: str = "float"  # inactive slots: "float" (weightless, out of reach) or "floor" (see module doc)
    table_collision: str = "plane"  # the table's collision geom: "plane" (cheap) or "box"
    camera_width: int = C.DEFAULT_WIDTH
    camera_height: int = C.DEFAULT_HEIGHT
    split: str = "train"  # asset split: "train", "eval" or "all"
    num_containers: tuple = (0, 2)  # inclusive range
    num_objects: tuple = (1, 5)  # inclusive range
    max_tools: int = 2
    p_in_container: float = 0.4
    num_surface_points: int = 256
    drop_height: float = 0.002  # m above the support at t = 0
    # reachable placement regions in the base frame (x range, y range); footprints must stay inside
    object_region: tuple = ((0.28, 0.72), (-0.35, 0.35))
    object_radius: tuple = (0.3, 0.75)  # distance of an object centre from the base axis
    container_region: tuple = ((0.28, 0.75), (-0.42, 0.42))
    gap: float = 0.01  # m between footprints on the table
    # a MuJoCo Menagerie checkout: the arm takes franka_fr3's link inertials and visual meshes
    # (franka_scene.robot.build_robot_spec); empty: the built-in robot alone
    menagerie_dir: str = ""


# ----------------------------------------------------------------------------------------------
# building the model

# Compile-time placeholders that are neither zero nor identity: MuJoCo (and MJX) compile geoms and
# inertial frames that coincide with their body frame as "sameframe" and then ignore geom_pos /
# body_ipos etc., which would break per-env randomisation of these fields.
# The geom and inertial placeholders differ too (a geom coinciding with the inertial frame is also
# compiled as sameframe).
_PLACEHOLDER_POS = [0.001, 0.002, 0.003]
_PLACEHOLDER_QUAT = A.axis_angle_quat([1.0, 2.0, 3.0], 0.1)
_PLACEHOLDER_IPOS = [-0.003, 0.001, 0.002]
_PLACEHOLDER_IQUAT = A.axis_angle_quat([3.0, -1.0, 2.0], 0.2)


def _slot_body(spec, name, park_xyz, geoms, material):
    body = spec.worldbody.add_body(name=name, pos=park_xyz)
    body.add_freejoint(name=f"{name}_free")
    body.explicitinertial = True
    body.mass = 0.1
    body.ipos = _PLACEHOLDER_IPOS
    body.iquat = _PLACEHOLDER_IQUAT
    body.inertia = [1e-4, 1.1e-4, 1.2e-4]
    for gname, gtype in geoms:
        g = body.add_geom(name=gname, type=gtype, size=[0.01, 0.01, 0.01], material=material,
                          pos=_PLACEHOLDER_POS, quat=_PLACEHOLDER_QUAT)
        g.mass = 0.0  # the body's explicit inertial carries the mass
        if name.startswith("obj"):
            g.contype, g.conaffinity = OBJ_BIT, OBJ_AFFINITY
        elif gname.endswith("_w0"):
            g.contype, g.conaffinity = CONT_BIT, CONT_AFFINITY
        else:
            g.contype, g.conaffinity = WALL_BIT, WALL_AFFINITY
    return body


def build_scene_spec(config: SceneConfig = SceneConfig(), robot_spec=None) -> mujoco.MjSpec:
    """The scene as an MjSpec: floor, table, lights, cameras, the robot, object and container slots.

    robot_spec: an MjSpec of the robot (default franka_scene.robot.build_robot_spec(config.menagerie_dir)).
    Slot geoms get placeholder sizes here; their real per-env geometry comes from SceneParams.
    """
    if robot_spec is None:
        from franka_scene.robot import build_robot_spec
        robot_spec = build_robot_spec(config.menagerie_dir)
    spec = mujoco.MjSpec()
    spec.modelname = "coil_scene"
    spec.compiler.autolimits = True
    opt = spec.option
    opt.timestep = config.timestep
    opt.iterations = config.iterations
    opt.ls_iterations = config.ls_iterations
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    # MuJoCo C's mid-phase uses per-body bounding-volume trees computed at compile time from the
    # placeholder slot geoms; with per-env geometry they are stale, so mid-phase is off (MJX has none).
    opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MIDPHASE
    spec.add_numeric(name="max_contact_points", data=[float(config.max_contact_points)])
    spec.add_numeric(name="max_geom_pairs", data=[float(config.max_geom_pairs)])
    # mjx.ray needs every geom to carry a material; one neutral material, geom rgba gives the colour
    spec.add_material(name="scene_mat", rgba=[1, 1, 1, 1])
    spec.visual.global_.offwidth = max(640, config.camera_width)
    spec.visual.global_.offheight = max(480, config.camera_height)

    wb = spec.worldbody
    wb.add_light(name="key_light", pos=[0.5, 0.0, TABLE_Z + 2.0], dir=[0, 0, -1],
                 type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
    wb.add_light(name="fill_light", pos=[0.5, 1.5, TABLE_Z + 1.5], dir=[0, -1, -1])
    _check_choice("table_collision", config.table_collision, TABLE_COLLISION_MODES)
    floor = wb.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3.0, 3.0, 0.05],
                        pos=[0, 0, FLOOR_Z], rgba=[0.45, 0.45, 0.45, 1], material="scene_mat")
    table_half = [(TABLE_X[1] - TABLE_X[0]) / 2, (TABLE_Y[1] - TABLE_Y[0]) / 2, 0.02]
    table_xy = [(TABLE_X[0] + TABLE_X[1]) / 2, 0]
    table_rgba = [0.72, 0.6, 0.45, 1]
    box = wb.add_geom(name="table" if config.table_collision == "box" else "table_body",
                      type=mujoco.mjtGeom.mjGEOM_BOX, size=table_half, pos=[*table_xy, TABLE_Z - 0.02],
                      rgba=table_rgba, material="scene_mat")
    if config.table_collision == "plane":
        # the box stays for looks (and the rays of its side faces); a plane of the table's extent (what
        # rays and renderers see of it) collides
        box.contype = box.conaffinity = 0
        table = wb.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[*table_half[:2], 0.05],
                            pos=[*table_xy, TABLE_Z], rgba=table_rgba, material="scene_mat")
    else:
        table = box
    if config.parking == "float":
        floor.contype = floor.conaffinity = 0  # nothing rests on it (falling objects fall through)
    else:
        # the arm cannot reach 0.75 m below the table top, so the floor only meets slot bodies: contype 0
        # (the arm's conaffinity has the world bit), conaffinity objects | containers. Its contacts are
        # frictionless (condim 1, and priority so the floor's condim decides): they hold the parked
        # slots, which would otherwise fill MJX's per-condim contact budget (max_contact_points) with 4
        # contacts each and crowd out the contacts of the real scene
        floor.contype, floor.conaffinity = 0, OBJ_BIT | CONT_BIT
        floor.condim, floor.priority = 1, 1
    table.contype, table.conaffinity = WORLD_BIT, WORLD_AFFINITY
    C.add_mujoco_cameras(spec, C.make_cameras(config.camera_width, config.camera_height), BASE_POS)

    frame = wb.add_frame(pos=BASE_POS)
    with warnings.catch_warnings():
        # an empty prefix keeps the robot's names (fr3_link0, tcp, act_j1, ...) as the rest of coil-jax expects
        warnings.filterwarnings("ignore", message="Attaching a spec with an empty prefix")
        spec.attach(robot_spec, frame=frame, prefix="")

    # pads: MJX allocates max_contact_points contacts per condim group, so a condim-4 group costs
    # 6 * 32 constraint rows every step whether or not the gripper holds anything (module doc)
    for name in PAD_GEOMS:
        spec.geom(name).condim = config.pad_condim
    box_t, cap_t = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CAPSULE
    gravcomp = _park_gravcomp(config.parking)  # the template's slots are parked
    for i in range(N_OBJ):
        park = _park_pose(i, config.parking)[:3]
        body = _slot_body(spec, f"obj{i}", park, [(f"obj{i}_box", box_t), (f"obj{i}_cap", cap_t)], "scene_mat")
        body.gravcomp = gravcomp
    for j in range(N_CONT):
        park = _park_pose(N_OBJ + j, config.parking)[:3]
        body = _slot_body(spec, f"cont{j}", park, [(f"cont{j}_w{k}", box_t) for k in range(CONT_GEOMS)], "scene_mat")
        body.gravcomp = gravcomp
    # the base and shoulder links stay within ~0.15 m of the base axis, where no container can stand
    for link in EXCLUDED_ARM_LINKS:
        for j in range(N_CONT):
            spec.add_exclude(bodyname1=link, bodyname2=f"cont{j}")
    # ... and the shoulder links (fr3_link1, fr3_link2: capsules around z = 0.14..0.4 m) cannot reach the
    # table (fr3_link0 is welded to the world, so MuJoCo skips it already)
    for link in TABLE_EXCLUDED_ARM_LINKS:
        spec.add_exclude(bodyname1="world", bodyname2=link)
    for g in spec.geoms:
        if not g.material:
            g.material = "scene_mat"
    return spec


def _check_choice(name: str, value, allowed: tuple) -> None:
    if value not in allowed:
        raise ValueError(f"SceneConfig.{name}={value!r}: expected one of {allowed}")


def build_scene_model(config: SceneConfig = SceneConfig(), robot_spec=None) -> mujoco.MjModel:
    """Compiled scene with the parked default geometry written into the slots (a valid model as is)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Attaching a spec with an empty prefix")
        model = build_scene_spec(config, robot_spec).compile()
    layout = scene_layout(model)
    parked = _parked_params(model, layout, config.parking)
    data = mujoco.MjData(model)
    apply_scene(model, data, parked, 0, layout)
    _set_free_qpos0(model, layout, parked.qpos[0])
    return model


def _set_free_qpos0(model, layout, qpos) -> None:
    """Default pose of the slots' free joints only. MuJoCo measures hinge and slide angles from qpos0
    (the reference configuration), so the robot's entries must stay 0: home lives in the keyframe."""
    adr = layout.slot_qpos_adr[:, None] + np.arange(7)
    model.qpos0[adr] = qpos[adr]


# ----------------------------------------------------------------------------------------------
# layout: ids and addresses of the slots in a compiled model

@dataclass(frozen=True)
class SceneLayout:
    """Indices of the slots in a compiled scene model.

    obj_geom_ids [N_OBJ, 2] (box, capsule); cont_geom_ids [N_CONT, 5] (w0..w4);
    slot_geom_ids [G]: obj_geom_ids.ravel() then cont_geom_ids.ravel() (the geom axis of SceneParams);
    slot_body_ids [S]; slot_qpos_adr [S] (7 free-joint qpos each: pos, wxyz quat); slot_dof_adr [S] (6 each);
    robot_qpos_adr [9] (7 arm joints, 2 finger joints); home_qpos [nq] (robot home, slots parked);
    home_ctrl [nu]; table_geom_id, floor_geom_id; nq, nv.
    """
    obj_geom_ids: np.ndarray
    cont_geom_ids: np.ndarray
    slot_geom_ids: np.ndarray
    slot_body_ids: np.ndarray
    slot_qpos_adr: np.ndarray
    slot_dof_adr: np.ndarray
    robot_qpos_adr: np.ndarray
    home_qpos: np.ndarray
    home_ctrl: np.ndarray
    table_geom_id: int
    floor_geom_id: int
    nq: int
    nv: int


def _id(model, objtype, name) -> int:
    i = mujoco.mj_name2id(model, objtype, name)
    if i < 0:
        raise KeyError(f"scene model has no {objtype.name} named {name!r}")
    return i


def scene_layout(model: mujoco.MjModel) -> SceneLayout:
    """Slot ids/addresses of a model built by build_scene_spec."""
    from franka_scene import robot as R
    G, B, J = mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_JOINT
    obj_geoms = np.array([[_id(model, G, f"obj{i}_box"), _id(model, G, f"obj{i}_cap")] for i in range(N_OBJ)])
    cont_geoms = np.array([[_id(model, G, f"cont{j}_w{k}") for k in range(CONT_GEOMS)] for j in range(N_CONT)])
    names = [f"obj{i}" for i in range(N_OBJ)] + [f"cont{j}" for j in range(N_CONT)]
    bodies = np.array([_id(model, B, n) for n in names])
    joints = [_id(model, J, f"{n}_free") for n in names]
    robot_joints = [_id(model, J, n) for n in tuple(R.JOINT_NAMES) + tuple(R.FINGER_JOINT_NAMES)]
    robot_adr = np.array([model.jnt_qposadr[j] for j in robot_joints])
    home = model.qpos0.copy()
    home[robot_adr] = np.concatenate([R.HOME_QPOS, [R.GRIPPER_MAX_OPENING / 2] * 2])
    ctrl = np.zeros(model.nu)
    ctrl[_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, "act_gripper")] = R.GRIPPER_MAX_OPENING
    for k, name in enumerate(R.ACTUATOR_NAMES[:7]):
        ctrl[_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)] = R.HOME_QPOS[k]
    return SceneLayout(
        obj_geom_ids=obj_geoms, cont_geom_ids=cont_geoms,
        slot_geom_ids=np.concatenate([obj_geoms.ravel(), cont_geoms.ravel()]), slot_body_ids=bodies,
        slot_qpos_adr=np.array([model.jnt_qposadr[j] for j in joints]),
        slot_dof_adr=np.array([model.jnt_dofadr[j] for j in joints]), robot_qpos_adr=robot_adr,
        home_qpos=home, home_ctrl=ctrl, table_geom_id=_id(model, G, "table"),
        floor_geom_id=_id(model, G, "floor"), nq=model.nq, nv=model.nv)


def geom_pair_count(model: mujoco.MjModel) -> dict:
    """Geom pairs MJX will consider, from mujoco.mjx's own collision driver.

    Returns {'total': all candidate pairs, 'evaluated': pairs run per step after the max_geom_pairs
    broad-phase cap (plane pairs are never capped), 'contacts': contact rows MJX allocates
    (after max_contact_points), 'groups': {(type1, type2, condim): candidate pairs}}.
    """
    from mujoco.mjx._src import collision_driver
    groups = collision_driver._geom_groups(model)
    cap = int(collision_driver._numeric(model, "max_geom_pairs"))
    out, evaluated = {}, 0
    for key, pairs in groups.items():
        t1, t2 = (mujoco.mjtGeom(int(t)).name[7:].lower() for t in key.types)
        out[(t1, t2, int(key.condim))] = len(pairs)
        no_cap = cap < 0 or "plane" in (t1, t2)
        evaluated += len(pairs) if no_cap else min(len(pairs), cap)
    contacts = len(collision_driver.make_condim(model))
    return {"total": sum(out.values()), "evaluated": evaluated, "contacts": contacts, "groups": out}


# ----------------------------------------------------------------------------------------------
# per-env parameters

@dataclass
class SceneParams:
    """Per-env scene randomisation, numpy, leading axis E. S = N_SLOT slots (obj0..4, cont0..1),
    G = N_SLOT_GEOMS slot geoms in SceneLayout.slot_geom_ids order, P surface points, F = MAX_TOOL_POINTS.

    Model fields (write into the mjx.Model at the layout's ids):
      geom_size, geom_pos [E, G, 3]; geom_quat [E, G, 4] (wxyz); geom_rgba [E, G, 4]; geom_friction [E, G, 3];
      geom_rbound [E, G]; geom_aabb [E, G, 6] (centre, half extents in the geom frame: MuJoCo's layout);
      body_mass [E, S]; body_inertia [E, S, 3] (principal); body_ipos [E, S, 3]; body_iquat [E, S, 4];
      body_invweight0 [E, S, 2]; dof_invweight0 [E, S, 6] (constraint scaling MuJoCo derives from mass);
      body_gravcomp [E, S] (1 = weightless: the inactive slots with float parking, else 0).
    Data: qpos [E, nq] (full initial qpos: robot home + slot free joints).
    Labels: active [E, S] bool; asset_kind [E, S] int32 (assets.KIND_NAMES id, -1 inactive);
      support [E, S] int32 (-2 inactive, -1 on the table, j = inside container slot cont{j});
      rest_index [E, S] int32; surface_points / surface_normals [E, S, P, 3] float32 (body frame);
      bounds [E, S, 2, 3] (body-frame AABB); is_tool [E, S] bool;
      grasp_center, grasp_axis, grasp_close_dir [E, S, 3]; grasp_half_length, grasp_width [E, S];
      tool_points, tool_dirs [E, S, F, 3]; tool_primitive [E, S, F] int32 (TOOL_PRIMITIVES id, -1 pad);
      interior_center, interior_half [E, S, 3] and opening_dir [E, S, 3] (containers; zeros otherwise);
      seed [E] int64.
    """
    geom_size: np.ndarray
    geom_pos: np.ndarray
    geom_quat: np.ndarray
    geom_rgba: np.ndarray
    geom_friction: np.ndarray
    geom_rbound: np.ndarray
    geom_aabb: np.ndarray
    body_mass: np.ndarray
    body_inertia: np.ndarray
    body_ipos: np.ndarray
    body_iquat: np.ndarray
    body_invweight0: np.ndarray
    dof_invweight0: np.ndarray
    body_gravcomp: np.ndarray
    qpos: np.ndarray
    active: np.ndarray
    asset_kind: np.ndarray
    support: np.ndarray
    rest_index: np.ndarray
    surface_points: np.ndarray
    surface_normals: np.ndarray
    bounds: np.ndarray
    is_tool: np.ndarray
    grasp_center: np.ndarray
    grasp_axis: np.ndarray
    grasp_close_dir: np.ndarray
    grasp_half_length: np.ndarray
    grasp_width: np.ndarray
    tool_points: np.ndarray
    tool_dirs: np.ndarray
    tool_primitive: np.ndarray
    interior_center: np.ndarray
    interior_half: np.ndarray
    opening_dir: np.ndarray
    seed: np.ndarray

    @property
    def num_envs(self) -> int:
        return self.qpos.shape[0]

    def index(self, e) -> "SceneParams":
        """The params of env(s) e (int -> batch of one; slice/array -> that batch)."""
        e = [e] if isinstance(e, (int, np.integer)) else e
        return SceneParams(**{f.name: getattr(self, f.name)[e] for f in fields(self)})


MODEL_FIELDS = ("geom_size", "geom_pos", "geom_quat", "geom_rgba", "geom_friction", "geom_rbound", "geom_aabb",
                "body_mass", "body_inertia", "body_ipos", "body_iquat", "body_invweight0", "dof_invweight0",
                "body_gravcomp")


def _empty_params(num_envs: int, nq: int, num_points: int) -> dict:
    E, S, G, P, F = num_envs, N_SLOT, N_SLOT_GEOMS, num_points, MAX_TOOL_POINTS
    z = np.zeros
    return dict(
        geom_size=z((E, G, 3)), geom_pos=z((E, G, 3)), geom_quat=np.tile([1.0, 0, 0, 0], (E, G, 1)),
        geom_rgba=z((E, G, 4)), geom_friction=z((E, G, 3)), geom_rbound=z((E, G)), geom_aabb=z((E, G, 6)),
        body_mass=z((E, S)), body_inertia=z((E, S, 3)), body_ipos=z((E, S, 3)),
        body_iquat=np.tile([1.0, 0, 0, 0], (E, S, 1)), body_invweight0=z((E, S, 2)), dof_invweight0=z((E, S, 6)),
        body_gravcomp=z((E, S)),
        qpos=z((E, nq)), active=z((E, S), bool), asset_kind=np.full((E, S), -1, np.int32),
        support=np.full((E, S), -2, np.int32), rest_index=z((E, S), np.int32),
        surface_points=z((E, S, P, 3), np.float32), surface_normals=z((E, S, P, 3), np.float32),
        bounds=z((E, S, 2, 3)), is_tool=z((E, S), bool), grasp_center=z((E, S, 3)), grasp_axis=z((E, S, 3)),
        grasp_close_dir=z((E, S, 3)), grasp_half_length=z((E, S)), grasp_width=z((E, S)),
        tool_points=z((E, S, F, 3)), tool_dirs=z((E, S, F, 3)), tool_primitive=np.full((E, S, F), -1, np.int32),
        interior_center=z((E, S, 3)), interior_half=z((E, S, 3)), opening_dir=z((E, S, 3)), seed=z(E, np.int64))


def _geom_bounds(g: A.Geom) -> tuple[float, np.ndarray]:
    """MuJoCo's geom_rbound and geom_aabb (centre, half) for a box / capsule."""
    if g.type == "box":
        return float(np.linalg.norm(g.size)), np.concatenate([np.zeros(3), g.size])
    r, h = g.size[0], g.size[1]
    return float(r + h), np.array([0.0, 0.0, 0.0, r, r, r + h])


def _write_asset(p: dict, e: int, s: int, asset: A.AssetInstance, num_points: int, rng, bounds: bool = True) -> None:
    """Fill slot s of env e with an asset's model fields and labels (pose not included); rng None leaves
    the surface points, bounds False geom_rbound / geom_aabb to the caller (sample_scenes computes them
    for the whole batch at once)."""
    start = s * OBJ_GEOMS if s < N_OBJ else N_OBJ * OBJ_GEOMS + (s - N_OBJ) * CONT_GEOMS
    for k, g in enumerate(asset.geoms):
        gi = start + k
        p["geom_size"][e, gi] = g.size
        p["geom_pos"][e, gi] = g.pos
        p["geom_quat"][e, gi] = g.quat
        p["geom_rgba"][e, gi] = g.rgba
        p["geom_friction"][e, gi] = asset.friction
        if bounds:
            p["geom_rbound"][e, gi], p["geom_aabb"][e, gi] = _geom_bounds(g)
    p["body_mass"][e, s] = asset.mass
    p["body_inertia"][e, s] = asset.inertia
    p["body_ipos"][e, s] = asset.com
    p["body_iquat"][e, s] = asset.iquat
    p["bounds"][e, s] = asset.bounds
    if rng is not None:
        pts, nrm = asset.sample_surface(num_points, rng)
        p["surface_points"][e, s], p["surface_normals"][e, s] = pts, nrm
    if asset.grasp is not None:
        gr = asset.grasp
        p["grasp_center"][e, s], p["grasp_axis"][e, s], p["grasp_close_dir"][e, s] = gr.center, gr.axis, gr.close_dir
        p["grasp_half_length"][e, s], p["grasp_width"][e, s] = gr.half_length, gr.width
    if asset.tool is not None:
        f = len(asset.tool.points)
        p["is_tool"][e, s] = True
        p["tool_points"][e, s, :f], p["tool_dirs"][e, s, :f] = asset.tool.points, asset.tool.directions
        p["tool_primitive"][e, s, :f] = [TOOL_PRIMITIVES.index(n) for n in asset.tool.primitives]
    if asset.interior is not None:
        it = asset.interior
        p["interior_center"][e, s], p["interior_half"][e, s], p["opening_dir"][e, s] = it.center, it.half, it.opening_dir


@functools.lru_cache(maxsize=None)
def _parked_asset(slot: int) -> A.AssetInstance:
    """Fixed geometry of an inactive slot: a cube (objects) or a flat plate (containers)."""
    grey = (0.4, 0.4, 0.4, 1.0)
    friction = np.array([1.0, 0.005, 0.0001])
    if slot < N_OBJ:
        geoms = [A._box([PARK_CUBE_HALF] * 3, rgba=grey), A._tiny("capsule")]
        return A._finish("parked", "object", geoms, 0.1, friction, [A.Q_ID])
    t = PARK_PLATE_HALF[2]
    geoms = [A._box(PARK_PLATE_HALF, [0, 0, t], grey)] + [
        A.Geom("box", np.full(3, A.TINY), np.array([0, 0, t]), A.Q_ID.copy(), np.zeros(4), used=False)] * 4
    return A._finish("parked", "container", geoms, 0.2, friction, [A.Q_ID])


@functools.lru_cache(maxsize=None)
def _parked_surface(slot: int, num_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Fixed surface samples of an inactive slot's parked geometry (the same in every env)."""
    pts, nrm = _parked_asset(slot).sample_surface(num_points, np.random.default_rng(slot))
    pts.flags.writeable = nrm.flags.writeable = False
    return pts, nrm


_SLOT_GEOM_IS_BOX = np.array([True, False] * N_OBJ + [True] * (N_CONT * CONT_GEOMS))


def _slot_geom_bounds(size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """geom_rbound [..., G] and geom_aabb [..., G, 6] of the slot geoms (boxes and capsules in slot order)
    from their sizes [..., G, 3], as MuJoCo's compiler computes them (vectorised _geom_bounds)."""
    r, h = size[..., 0], size[..., 1]
    rbound = np.where(_SLOT_GEOM_IS_BOX, np.linalg.norm(size, axis=-1), r + h)
    half = np.where(_SLOT_GEOM_IS_BOX[:, None], size, np.stack([r, r, r + h], -1))
    return rbound, np.concatenate([np.zeros_like(half), half], -1)


@functools.lru_cache(maxsize=None)
def _parked_template(num_points: int) -> dict:
    """One env's params with every slot parked (no qpos), read-only; sample_scenes starts from it."""
    p = _empty_params(1, 0, num_points)
    for s in range(N_SLOT):
        _write_asset(p, 0, s, _parked_asset(s), num_points, None)
        p["surface_points"][0, s], p["surface_normals"][0, s] = _parked_surface(s, num_points)
    for v in p.values():
        v.flags.writeable = False
    return p


def _park_gravcomp(parking: str) -> float:
    """body_gravcomp of an inactive slot: weightless (1) when it floats, else 0."""
    return float(parking == "float")


def _park_pose(slot: int, parking: str) -> np.ndarray:
    """Free-joint qpos (pos, wxyz quat) of an inactive slot (SceneConfig.parking)."""
    _check_choice("parking", parking, PARKING_MODES)
    z = (PARK_FLOAT_Z if parking == "float" else FLOOR_Z) + (PARK_CUBE_HALF if slot < N_OBJ else 0.0)
    return np.array([*PARK_XY[slot], z, 1.0, 0.0, 0.0, 0.0])


def park_slot(p: dict, e: int, s: int, qpos_adr: int, parking: str, num_points: int, rng) -> None:
    """Make slot s of env e inactive in the params dict p: the parked geometry, pose and gravity
    compensation (weightless with float parking). qpos_adr: the slot's free-joint qpos address."""
    _write_asset(p, e, s, _parked_asset(s), num_points, rng)
    p["qpos"][e, qpos_adr:qpos_adr + 7] = _park_pose(s, parking)
    p["body_gravcomp"][e, s] = _park_gravcomp(parking)
    p["active"][e, s] = False


def _parked_params(model, layout, parking: str, num_points: int = 8) -> SceneParams:
    p = _empty_params(1, model.nq, num_points)
    rng = np.random.default_rng(0)
    p["qpos"][0] = layout.home_qpos
    for s in range(N_SLOT):
        park_slot(p, 0, s, layout.slot_qpos_adr[s], parking, num_points, rng)
    params = SceneParams(**p)
    _fill_invweight(model, layout, params)
    return params


# ----------------------------------------------------------------------------------------------
# 2-D placement geometry: rectangles (centre (2,), half (2,), yaw)

def _rot2(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def _corners(center, half, yaw) -> np.ndarray:
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
    return local @ _rot2(yaw).T + center


def _rects_overlap(a, b, gap: float) -> bool:
    """Separating-axis test of two rectangles (center, half, yaw), each grown by gap / 2.

    Along each rectangle axis n, they are separated iff |(cb - ca) . n| > ra(n) + rb(n), where a
    rectangle's radius along n is sum_i h_i |u_i . n| (u_i its axes)."""
    (ca, ha, ya), (cb, hb, yb) = a, b
    g = gap / 2
    ax0, ax1, bx0, bx1 = ha[0] + g, ha[1] + g, hb[0] + g, hb[1] + g
    ca_, sa_, cb_, sb_ = math.cos(ya), math.sin(ya), math.cos(yb), math.sin(yb)
    dx, dy = cb[0] - ca[0], cb[1] - ca[1]
    c, s_ = ca_ * cb_ + sa_ * sb_, sa_ * cb_ - ca_ * sb_  # cos / sin of the relative yaw (ya - yb)
    ac, as_ = abs(c), abs(s_)
    # axes of a: (ca_, sa_), (-sa_, ca_); b's axes projected on them have |cos|, |sin| of the relative yaw
    if abs(dx * ca_ + dy * sa_) > ax0 + bx0 * ac + bx1 * as_:
        return False
    if abs(-dx * sa_ + dy * ca_) > ax1 + bx0 * as_ + bx1 * ac:
        return False
    if abs(dx * cb_ + dy * sb_) > bx0 + ax0 * ac + ax1 * as_:
        return False
    if abs(-dx * sb_ + dy * cb_) > bx1 + ax0 * as_ + ax1 * ac:
        return False
    return True


def _inside(corners, x_range, y_range) -> bool:
    return bool(np.all((corners[:, 0] >= x_range[0]) & (corners[:, 0] <= x_range[1])
                       & (corners[:, 1] >= y_range[0]) & (corners[:, 1] <= y_range[1])))


@dataclass
class _Placed:
    asset: A.AssetInstance
    rest: int
    pos: np.ndarray  # (3,) world body origin
    yaw: float
    rect: tuple  # world footprint (centre, half, yaw)
    support: int  # -1 table, j container


def _pose_rect(asset, rest, yaw, center_xy):
    """Body origin xy so that the footprint centre lands on center_xy, and the footprint rectangle."""
    c, h = asset.footprint(rest)
    origin = np.asarray(center_xy) - _rot2(yaw) @ c
    return origin, (np.asarray(center_xy, float), h, yaw)


def _aabb_half(half: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """[K, 2] axis-aligned half extents of rectangles with half extents half [K, 2] rotated by yaw [K]."""
    c, s = np.abs(np.cos(yaw)), np.abs(np.sin(yaw))
    return np.stack([c * half[:, 0] + s * half[:, 1], s * half[:, 0] + c * half[:, 1]], -1)


def _candidates(asset, rng, k: int, lo, hi, rest_fixed: int | None = None):
    """k random (rest, yaw, footprint centre) whose rotated footprint lies inside the box [lo, hi] (2,).

    Drawn in one go (the rejection sampling of the placement loop, vectorised); returns the rest indices,
    yaws and centres of the candidates that fit, in draw order."""
    n_rest = len(asset.rest_quats)
    u = rng.random((k, 4))  # one draw: rest, yaw, centre x, centre y
    rest = np.full(k, rest_fixed) if rest_fixed is not None else np.minimum((u[:, 0] * n_rest).astype(int), n_rest - 1)
    yaw = np.pi * (2.0 * u[:, 1] - 1.0)
    center = lo + (hi - lo) * u[:, 2:]
    half = asset.footprint_halves()[rest]
    ext = _aabb_half(half, yaw)
    ok = np.all((center - ext >= lo) & (center + ext <= hi), -1)
    return rest[ok], yaw[ok], center[ok]


def _try_place_container(asset, rng, cfg, placed) -> _Placed | None:
    xr, yr = cfg.container_region
    lo, hi = np.array([xr[0], yr[0]]), np.array([xr[1], yr[1]])
    for _, yaw, center in zip(*_candidates(asset, rng, 60, lo, hi, rest_fixed=0)):
        origin, rect = _pose_rect(asset, 0, yaw, center)
        if any(_rects_overlap(rect, q.rect, 2 * cfg.gap) for q in placed):
            continue
        pos = np.array([origin[0], origin[1], TABLE_Z + asset.rest_heights[0] + cfg.drop_height])
        return _Placed(asset, 0, pos, float(yaw), rect, -1)
    return None


def _try_place_on_table(asset, rng, cfg, placed) -> _Placed | None:
    (xr, yr), (rmin, rmax) = cfg.object_region, cfg.object_radius
    lo, hi = np.array([xr[0], yr[0]]), np.array([xr[1], yr[1]])
    rests, yaws, centers = _candidates(asset, rng, 20, lo, hi)
    radius = np.linalg.norm(centers, axis=-1)
    on_table = [q for q in placed if q.support == -1]
    for rest, yaw, center in zip(*(v[(radius >= rmin) & (radius <= rmax)] for v in (rests, yaws, centers))):
        rest = int(rest)
        origin, rect = _pose_rect(asset, rest, yaw, center)
        if any(_rects_overlap(rect, q.rect, cfg.gap) for q in on_table):
            continue
        pos = np.array([origin[0], origin[1], TABLE_Z + asset.rest_heights[rest] + cfg.drop_height])
        return _Placed(asset, rest, pos, float(yaw), rect, -1)
    return None


def _try_place_in_container(asset, rng, cfg, placed, j, cont: _Placed) -> _Placed | None:
    """Inside container `cont` (slot j): the footprint (rotated) within the interior shrunk by a 4 mm
    margin, on the bottom plate, clear of the objects already in it."""
    it = cont.asset.interior
    margin = 0.004
    lo, hi = it.center[:2] - it.half[:2] + margin, it.center[:2] + it.half[:2] - margin
    if np.any(hi <= lo):
        return None
    inside = [q for q in placed if q.support == j]
    rot = _rot2(cont.yaw)
    for rest, rel_yaw, c_local in zip(*_candidates(asset, rng, 20, lo, hi)):
        rest = int(rest)
        yaw = cont.yaw + rel_yaw
        center = cont.pos[:2] + rot @ c_local
        origin, rect = _pose_rect(asset, rest, yaw, center)
        if any(_rects_overlap(rect, q.rect, 0.005) for q in inside):
            continue
        floor_z = cont.pos[2] + 2 * A.WALL_HALF
        pos = np.array([origin[0], origin[1], floor_z + asset.rest_heights[rest] + cfg.drop_height])
        return _Placed(asset, rest, pos, float(yaw), rect, j)
    return None


def _sample_env(rng, cfg: SceneConfig):
    """Containers and objects of one env as lists of _Placed."""
    cont_kinds = A.kinds("container", cfg.split)
    obj_kinds, tool_kinds = A.kinds("object", cfg.split), A.kinds("tool", cfg.split)
    conts: list[_Placed] = []
    for _ in range(int(rng.integers(cfg.num_containers[0], cfg.num_containers[1] + 1))):
        for _attempt in range(20):
            q = _try_place_container(A.sample(str(rng.choice(cont_kinds)), rng, cfg.split), rng, cfg, conts)
            if q is not None:
                conts.append(q)
                break
    objs: list[_Placed] = []
    n_tools = 0
    for _ in range(int(rng.integers(cfg.num_objects[0], cfg.num_objects[1] + 1))):
        want_cont = len(conts) > 0 and rng.random() < cfg.p_in_container
        order = list(rng.permutation(len(conts))) if want_cont else []
        result = None
        for attempt in range(40):
            pool = obj_kinds + (tool_kinds if n_tools < cfg.max_tools else [])
            asset = A.sample(str(rng.choice(pool)), rng, cfg.split)
            if order:
                # the chosen container first; if it is full, the other one
                j = int(order[0] if attempt < 25 else order[-1])
                result = _try_place_in_container(asset, rng, cfg, objs, j, conts[j])
            else:
                result = _try_place_on_table(asset, rng, cfg, conts + objs)
            if result is not None:
                break
        if result is None and order:
            # no object fits in the containers: fall back to the table
            for _attempt in range(40):
                pool = obj_kinds + (tool_kinds if n_tools < cfg.max_tools else [])
                asset = A.sample(str(rng.choice(pool)), rng, cfg.split)
                result = _try_place_on_table(asset, rng, cfg, conts + objs)
                if result is not None:
                    break
        if result is not None:
            objs.append(result)
            n_tools += result.asset.category == "tool"
    if not objs:
        raise RuntimeError("sample_scenes: could not place a single object; check SceneConfig regions")
    return conts, objs


def _skew(v: np.ndarray) -> np.ndarray:
    """[..., 3] -> [..., 3, 3] cross-product matrices ([v]x w = v x w)."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def free_body_invweight0(mass, inertia, ipos, iquat, quat, armature=None) -> tuple[np.ndarray, np.ndarray]:
    """body_invweight0 [..., 2] and dof_invweight0 [..., 6] of free bodies hanging off the world, computed
    the way mj_setConst does (at qpos0 = the given pose), vectorised over any leading axes.

    mass [...]; inertia [..., 3] principal moments in the frame iquat [..., 4] at ipos [..., 3] (body
    frame); quat [..., 4] the body's world orientation at qpos0; armature [..., 6] of the free joint's
    dofs (default 0). A free joint's dofs are the body origin's world-frame velocity v and the body-frame
    angular velocity w, so with c = ipos the COM velocity is v - R [c]x w and the 6x6 joint-space inertia is
        M = [[m I, -m R [c]x], [m [c]x R^T, I_b - m [c]x [c]x]] + diag(armature),  I_b = Q diag(I) Q^T.
    mj_setConst: dof_invweight0 = mean of diag(M^-1) over the 3 translational / 3 rotational dofs;
    body_invweight0 = the same means of diag(J M^-1 J^T), J = [[I, -R [c]x], [0, R]] the COM Jacobian
    (translation, rotation in the world frame).
    """
    mass = np.asarray(mass, float)
    c = np.asarray(ipos, float)
    rot = A.quat_to_mat(quat)
    qi = A.quat_to_mat(iquat)
    i_b = qi @ (np.asarray(inertia, float)[..., :, None] * np.swapaxes(qi, -1, -2))
    cx = _skew(c)
    eye = np.broadcast_to(np.eye(3), rot.shape)
    m = mass[..., None, None]
    top = np.concatenate([m * eye, -m * (rot @ cx)], -1)
    bottom = np.concatenate([m * (cx @ np.swapaxes(rot, -1, -2)), i_b - m * (cx @ cx)], -1)
    mm = np.concatenate([top, bottom], -2)
    if armature is not None:
        mm = mm + np.asarray(armature, float)[..., None] * np.eye(6)
    minv = np.linalg.inv(mm)
    zero = np.zeros_like(rot)
    jac = np.concatenate([np.concatenate([eye, -(rot @ cx)], -1), np.concatenate([zero, rot], -1)], -2)
    a = jac @ minv @ np.swapaxes(jac, -1, -2)
    da, dm = np.diagonal(a, axis1=-2, axis2=-1), np.diagonal(minv, axis1=-2, axis2=-1)
    body = np.stack([da[..., :3].mean(-1), da[..., 3:].mean(-1)], -1)
    dof = np.concatenate([np.repeat(dm[..., :3].mean(-1, keepdims=True), 3, -1),
                          np.repeat(dm[..., 3:].mean(-1, keepdims=True), 3, -1)], -1)
    return body, dof


def _fill_invweight(model, layout, params: SceneParams) -> None:
    """body_invweight0 / dof_invweight0 of the slots for each env's masses and initial poses (what
    mj_setConst gives; closed form, free_body_invweight0)."""
    dofs = layout.slot_dof_adr[:, None] + np.arange(6)
    quat = params.qpos[:, layout.slot_qpos_adr[:, None] + np.arange(3, 7)]
    params.body_invweight0[:], params.dof_invweight0[:] = free_body_invweight0(
        params.body_mass, params.body_inertia, params.body_ipos, params.body_iquat, quat,
        np.broadcast_to(model.dof_armature[dofs], params.body_inertia.shape[:-1] + (6,)))


def check_distribution(config: SceneConfig) -> None:
    """ValueError naming the field unless the scene distribution's counts and probability are in range."""
    for name, lo, hi in (("num_containers", 0, N_CONT), ("num_objects", 1, N_OBJ)):
        r = getattr(config, name)
        if len(r) != 2 or not lo <= r[0] <= r[1] <= hi:
            raise ValueError(f"config.{name} must be an inclusive range (lo, hi) within [{lo}, {hi}], got {r}")
    if not 0.0 <= config.p_in_container <= 1.0:
        raise ValueError(f"config.p_in_container must be in [0, 1], got {config.p_in_container}")


SURFACE_BLOCK = 32  # envs whose surface points are sampled in one batch (sample_scenes_from_seeds)


def env_seeds(rng: np.random.Generator, num_envs: int) -> np.ndarray:
    """[num_envs] int64: the per-env seeds `sample_scenes` draws from `rng` (env e's scene is a function of
    seeds[e] alone, so any split of the seeds samples the same scenes)."""
    if num_envs <= 0:
        raise ValueError(f"num_envs must be positive, got {num_envs}")
    return np.array([int(rng.integers(2 ** 62)) for _ in range(num_envs)], np.int64)


def sample_scenes(model_or_layout, num_envs: int, rng: np.random.Generator,
                  config: SceneConfig = SceneConfig()) -> SceneParams:
    """Sample `num_envs` random scenes. model_or_layout: the compiled scene MjModel (or its SceneLayout,
    in which case the model is rebuilt from `config` to compute the mass-dependent constants)."""
    return sample_scenes_from_seeds(model_or_layout, env_seeds(rng, num_envs), config)


def concat_scenes(parts: list) -> SceneParams:
    """SceneParams batches joined along the env axis (e.g. those of `sample_scenes_from_seeds` on the chunks
    of one seed array, in order: the same as sampling the whole array)."""
    return SceneParams(**{f.name: np.concatenate([getattr(q, f.name) for q in parts])
                          for f in fields(SceneParams)})


def sample_scenes_from_seeds(model_or_layout, seeds: np.ndarray, config: SceneConfig = SceneConfig()) -> SceneParams:
    """The scenes of per-env seeds [E] (`env_seeds`); see `sample_scenes`."""
    seeds = np.asarray(seeds, np.int64)
    if seeds.ndim != 1 or seeds.size == 0:
        raise ValueError(f"seeds must be a non-empty 1-D array of per-env seeds, got shape {seeds.shape}")
    num_envs = seeds.size
    check_distribution(config)
    if isinstance(model_or_layout, mujoco.MjModel):
        model = model_or_layout
        layout = scene_layout(model)
    elif isinstance(model_or_layout, SceneLayout):
        model = build_scene_model(config)
        layout = model_or_layout
        if layout.nq != model.nq:
            raise ValueError(f"layout.nq = {layout.nq} does not match a scene built from config (nq = {model.nq})")
    else:
        raise TypeError(f"model_or_layout must be a mujoco.MjModel or SceneLayout, got {type(model_or_layout)}")
    P = config.num_surface_points
    p = _empty_params(num_envs, model.nq, P)
    # every slot starts parked; placed assets overwrite their slots' rows
    for k, v in _parked_template(P).items():
        if k not in ("qpos", "seed"):
            p[k][:] = v
    p["qpos"][:] = layout.home_qpos
    for s in range(N_SLOT):
        p["qpos"][:, layout.slot_qpos_adr[s]:layout.slot_qpos_adr[s] + 7] = _park_pose(s, config.parking)
    p["body_gravcomp"][:] = _park_gravcomp(config.parking)  # active slots get 0 below
    # (env, slot, asset, env rng) per block of SURFACE_BLOCK envs: each block's surface points in one batch
    surf = [[] for _ in range(-(-num_envs // SURFACE_BLOCK))]
    for e in range(num_envs):
        seed = int(seeds[e])
        env_rng = np.random.default_rng(seed)
        p["seed"][e] = seed
        conts, objs = _sample_env(env_rng, config)
        slots = [(i, q) for i, q in enumerate(objs)] + [(N_OBJ + j, q) for j, q in enumerate(conts)]
        for s, q in slots:
            _write_asset(p, e, s, q.asset, P, None, bounds=False)
            surf[e // SURFACE_BLOCK].append((e, s, q.asset, env_rng))
            quat = A.quat_mul(A.axis_angle_quat([0, 0, 1], q.yaw), q.asset.rest_quats[q.rest])
            p["qpos"][e, layout.slot_qpos_adr[s]:layout.slot_qpos_adr[s] + 7] = np.concatenate([q.pos, quat])
            p["active"][e, s] = True
            p["body_gravcomp"][e, s] = 0.0
            p["asset_kind"][e, s] = A.kind_id(q.asset.kind)
            p["support"][e, s] = q.support
            p["rest_index"][e, s] = q.rest
    p["geom_rbound"], p["geom_aabb"] = _slot_geom_bounds(p["geom_size"])
    # In blocks: the batched rejection test's rounding depends on which assets share a batch (a point on a face
    # two primitives share may flip), so fixed blocks keep env e's points the same in any split of the seeds
    # that cuts at block boundaries (SceneSamplerPool).
    for block in surf:
        pts, nrm = A.sample_surface_batch([a for _, _, a, _ in block], P, [r for _, _, _, r in block])
        es, ss = np.array([e for e, _, _, _ in block]), np.array([s for _, s, _, _ in block])
        p["surface_points"][es, ss], p["surface_normals"][es, ss] = pts, nrm
    params = SceneParams(**p)
    _fill_invweight(model, layout, params)
    return params


_WORKER: dict = {}  # a SceneSamplerPool worker's model and config (built once per process)


def _worker_init(config: SceneConfig) -> None:
    _WORKER["model"], _WORKER["config"] = build_scene_model(config), config


def _worker_sample(seeds: np.ndarray) -> SceneParams:
    return sample_scenes_from_seeds(_WORKER["model"], seeds, _WORKER["config"])


class SceneSamplerPool:
    """`sample_scenes` over worker processes: the per-env seeds are drawn here, in order, and split into
    one contiguous run of SURFACE_BLOCK-env blocks per worker, so the scenes equal
    `sample_scenes(model, num_envs, rng, config)`'s exactly.

    Scene sampling is Python (~3-6 ms an env): at thousands of envs a shard it takes longer than the device's
    rollout unless it runs on several cores. Workers are spawned (not forked: the parent runs JAX's threads)
    and each builds the scene model once; as with any spawned pool, a script that starts one needs the
    `if __name__ == "__main__":` guard.
    """

    def __init__(self, config: SceneConfig, workers: int):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        if workers < 1:
            raise ValueError(f"SceneSamplerPool: workers must be >= 1, got {workers}")
        self.workers = int(workers)
        self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                         initializer=_worker_init, initargs=(config,))

    def sample(self, num_envs: int, rng: np.random.Generator) -> SceneParams:
        seeds = env_seeds(rng, num_envs)
        # the block starts, shared out in contiguous runs: each run after the first cuts the seeds at its start
        runs = np.array_split(np.arange(0, num_envs, SURFACE_BLOCK), self.workers)
        chunks = np.split(seeds, [int(r[0]) for r in runs[1:] if r.size])
        return concat_scenes(list(self._pool.map(_worker_sample, chunks)))

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


# ----------------------------------------------------------------------------------------------
# MuJoCo C helpers

def _write_model_fields(m, params: SceneParams, e: int, layout: SceneLayout, with_invweight=True) -> None:
    g, b = layout.slot_geom_ids, layout.slot_body_ids
    m.geom_size[g] = params.geom_size[e]
    m.geom_pos[g] = params.geom_pos[e]
    m.geom_quat[g] = params.geom_quat[e]
    m.geom_rgba[g] = params.geom_rgba[e]
    m.geom_friction[g] = params.geom_friction[e]
    m.geom_rbound[g] = params.geom_rbound[e]
    m.geom_aabb[g] = params.geom_aabb[e]
    m.body_mass[b] = params.body_mass[e]
    m.body_inertia[b] = params.body_inertia[e]
    m.body_ipos[b] = params.body_ipos[e]
    m.body_iquat[b] = params.body_iquat[e]
    m.body_gravcomp[b] = params.body_gravcomp[e]
    if with_invweight:
        m.body_invweight0[b] = params.body_invweight0[e]
        m.dof_invweight0[layout.slot_dof_adr[:, None] + np.arange(6)] = params.dof_invweight0[e]


def apply_scene(mj_model: mujoco.MjModel, mj_data: mujoco.MjData, params: SceneParams, env_index: int,
                layout: SceneLayout | None = None) -> None:
    """Write env `env_index` of params into a MuJoCo C model and data (qpos, zero qvel, home ctrl), then mj_forward."""
    layout = scene_layout(mj_model) if layout is None else layout
    if not 0 <= env_index < params.num_envs:
        raise IndexError(f"env_index {env_index} out of range for {params.num_envs} envs")
    if params.qpos.shape[1] != mj_model.nq:
        raise ValueError(f"params.qpos has {params.qpos.shape[1]} entries per env, model nq = {mj_model.nq}")
    _write_model_fields(mj_model, params, env_index, layout)
    # keep the body's subtree mass consistent for anything that reads it
    mj_model.body_subtreemass[layout.slot_body_ids] = params.body_mass[env_index]
    mujoco.mj_resetData(mj_model, mj_data)
    mj_data.qpos[:] = params.qpos[env_index]
    mj_data.qvel[:] = 0.0
    mj_data.ctrl[:] = layout.home_ctrl
    mujoco.mj_forward(mj_model, mj_data)


@dataclass
class SettleReport:
    """max_penetration (m, >= 0) over contacts involving a slot geom; max_lin_speed (m/s) and
    max_ang_speed (rad/s) over active slots; slot_pos [S, 3] world positions after settling;
    max_drift (m): largest displacement of an active slot during the hold after settling (0 if no hold)."""
    max_penetration: float
    max_lin_speed: float
    max_ang_speed: float
    slot_pos: np.ndarray
    ok: bool
    max_drift: float = 0.0


def settle_check(mj_model, mj_data, params: SceneParams, env_index: int, layout: SceneLayout | None = None,
                 duration: float = 1.0, max_penetration: float = 1e-3, max_lin_speed: float = 0.01,
                 max_ang_speed: float = 0.1, hold_time: float = 0.0, max_drift: float = 2e-3) -> SettleReport:
    """Apply env `env_index`, step `duration` s with the arm holding home, and check penetration and rest;
    then keep stepping `hold_time` s more and check that no active slot moves more than `max_drift` m
    from where it settled (slow creep, e.g. a round object rolling on a container that its weight tilts,
    passes the speed check but not this one). Penetration / speeds are measured at the end."""
    layout = scene_layout(mj_model) if layout is None else layout
    apply_scene(mj_model, mj_data, params, env_index, layout)
    for _ in range(int(round(duration / mj_model.opt.timestep))):
        mujoco.mj_step(mj_model, mj_data)
    active = np.nonzero(params.active[env_index])[0]
    settled = np.stack([mj_data.xpos[layout.slot_body_ids[s]] for s in active]) if len(active) else np.zeros((0, 3))
    drift = 0.0
    for _ in range(int(round(hold_time / mj_model.opt.timestep))):
        mujoco.mj_step(mj_model, mj_data)
    if hold_time > 0 and len(active):
        now = np.stack([mj_data.xpos[layout.slot_body_ids[s]] for s in active])
        drift = float(np.linalg.norm(now - settled, axis=1).max())
    slot_geoms = set(layout.slot_geom_ids.tolist())
    pen = 0.0
    for c in mj_data.contact[:mj_data.ncon]:
        if c.geom1 in slot_geoms or c.geom2 in slot_geoms:
            pen = max(pen, -float(c.dist))
    lin, ang = 0.0, 0.0
    for s in active:
        v = mj_data.qvel[layout.slot_dof_adr[s]:layout.slot_dof_adr[s] + 6]
        lin, ang = max(lin, float(np.linalg.norm(v[:3]))), max(ang, float(np.linalg.norm(v[3:])))
    pos = np.stack([mj_data.xpos[b] for b in layout.slot_body_ids])
    ok = pen <= max_penetration and lin <= max_lin_speed and ang <= max_ang_speed and drift <= max_drift
    return SettleReport(pen, lin, ang, pos, bool(ok), drift)
