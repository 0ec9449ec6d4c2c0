"""Franka Research 3 arm + a Robotiq-2F-85-sized parallel-jaw gripper, as MJCF generated in Python.

The arm's body chain is built from Franka's published DH table (Craig / modified convention): body i sits
at RotX(alpha_i) @ (a_i, 0, d_i) in body i-1 with orientation RotX(alpha_i), and rotates about its own z.
Collision geometry is MJX-friendly: one capsule per link, boxes for the hand, the finger links and the
pads. Inertials are explicit (solid cylinders along each link capsule, masses close to Franka's URDF).

Gripper (body `fr3_hand`, mounted on the flange rotated by -pi/4 about z, Franka's hand convention):
two mirror-coupled slide fingers (joint equality right = left); the fixed tendon `gripper_opening` =
q_left + q_right is the distance between the inner pad faces, so the single position actuator
`act_gripper` takes the opening in metres (0 .. 0.085). Pads are 22 mm wide x 38 mm long boxes with
high friction and torsional friction (condim 4); their contact parameters take precedence over the
object's (geom priority). The controller closes the opening target at most `GRIPPER_SPEED`.

TCP site `tcp`: between the pad centres, `TCP_OFFSET` = (0, 0, 0.135) m from the flange along the flange
z axis, with orientation Rz(-pi/4) relative to the flange (`TCP_QUAT`): its z axis points out of the
gripper (the approach direction), its y axis is the finger closing direction, x the pad-width direction.

Arm links compensate gravity (`gravcomp=1`, as Franka's own controller does), so the position
actuators only fight dynamics and payload; gains and armature are set for stability at sim_dt = 0.005.

Collision bits (contype = own bit, conaffinity = what it hits): world 1; arm links contype 2,
conaffinity 1|16; gripper contype 4, conaffinity 1|8|16; objects 8; containers 16. The arm and the
gripper therefore never collide with themselves or each other (no self-collision pairs for MJX).

Optionally (`build_robot_spec(menagerie_path)`) the arm takes the link inertials and visual meshes of a MuJoCo
Menagerie checkout's franka_fr3 whose frames match the DH chain; everything else stays as above.
"""
import os

import mujoco
import numpy as np

from franka_scene import kinematics as _dh

JOINT_NAMES = tuple(f"fr3_joint{i}" for i in range(1, 8))
FINGER_JOINT_NAMES = ("left_finger", "right_finger")
ACTUATOR_NAMES = tuple(f"act_j{i}" for i in range(1, 8)) + ("act_gripper",)
BODY_NAMES = tuple(f"fr3_link{i}" for i in range(8)) + ("fr3_hand", "left_finger", "right_finger")

Q_MIN = np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159])
Q_MAX = np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159])
QD_MAX = np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])
TAU_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
HOME_QPOS = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])

GRIPPER_MAX_OPENING = 0.085
GRIPPER_FORCE_MAX = 150.0  # N, actuator force limit (squeeze per pad)
TCP_SITE = "tcp"
FLANGE_SITE = "flange"
FLANGE_D = 0.107
HAND_YAW = -np.pi / 4
TCP_OFFSET = np.array([0.0, 0.0, 0.135])  # m, from the flange, in the flange frame
TCP_QUAT = np.array([np.cos(HAND_YAW / 2), 0.0, 0.0, np.sin(HAND_YAW / 2)])  # wxyz, flange -> tcp

SIM_DT = 0.005

# Position-actuator gains (Nm/rad, Nms/rad), about critically damped at home (damping ratio 0.9-1.9 with
# the armature below). More damping loses grasps: implicitfast integrates kv implicitly after the contact
# solve, which assumes the unmodified mass matrix, so the hand answers the pads' forces less than the
# solver expects and a held object slides along the pads by ~h * kv / (M + h * kv) of every change of hand
# velocity (with 2.5x this kv ~10 mm as the hand sped up to 0.7 m/s, enough to squeeze a round fruit out).
KP = np.array([4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0])
KV = np.array([180.0, 180.0, 140.0, 140.0, 40.0, 40.0, 40.0])
# Reflected rotor inertia. The wrist's is 0.2 so that kv * sim_dt / armature stays <= ~2.5: with more
# damping per inertia a torque-saturated joint chatters (+-tau_max every step) under implicitfast, which
# linearises the actuator without its force clamp.
ARMATURE = np.array([0.1, 0.1, 0.1, 0.1, 0.2, 0.2, 0.2])
GRIPPER_KP = 5000.0  # N/m on the opening
GRIPPER_KV = 150.0
# m/s: how fast the controller closes the opening target (a 2F-85 closes at 20-150 mm/s). A step from
# open to closed drove the fingers at ~1 m/s into the object: the pads overshot 50-80% of its width before
# the contact stopped them and pushed light boxes (sponges) down through the grasp into the table.
GRIPPER_SPEED = 0.15

# Link masses (kg) close to Franka's FR3 URDF; base 1.4 kg and the gripper (0.725 + 2 x 0.1) bring the
# total to ~17.8 kg.
LINK_MASS = np.array([1.4, 2.93, 2.94, 2.24, 2.62, 2.33, 1.82, 0.63])
HAND_MASS = 0.725
FINGER_MASS = 0.1

# Collision capsules per link in the link frame: (from, to, radius). They follow the DH chain: e.g. link 2
# spans towards joint 3 along its -y, link 4 bridges the elbow offset towards the forearm (link 5 -z).
LINK_CAPSULES = (
    ((0.0, 0.0, 0.03), (0.0, 0.0, 0.14), 0.07),
    ((0.0, 0.0, -0.19), (0.0, 0.0, -0.03), 0.065),
    ((0.0, 0.0, 0.0), (0.0, -0.15, 0.0), 0.065),
    ((0.0, 0.0, -0.16), (0.0, 0.0, -0.02), 0.06),
    ((0.0, 0.0, 0.0), (-0.0825, 0.12, 0.0), 0.06),
    ((0.0, 0.0, -0.26), (0.0, 0.0, -0.04), 0.055),
    ((0.0, 0.0, 0.0), (0.088, 0.0, 0.0), 0.055),
    ((0.0, 0.0, -0.03), (0.0, 0.0, 0.07), 0.05),
)

# Gripper geometry (hand frame = flange rotated by HAND_YAW; fingers slide along hand y).
HAND_HALF = (0.03, 0.055, 0.045)  # box, centred at z = HAND_HALF[2]
PAD_HALF = (0.011, 0.0045, 0.019)  # 22 mm wide (x), 9 mm thick (y), 38 mm long (z)
FINGER_LINK_HALF = (0.011, 0.005, 0.03)
PAD_FRICTION = (1.5, 0.02, 0.002)
# Stiffer, harder pad contacts than MuJoCo's default (0.02 s, 0.9..0.95): with the default a 130 N squeeze
# sinks the pads ~7 mm into the object and it creeps out of the grasp at ~4 mm/s. PAD_PRIORITY makes them
# the contact's: without it MuJoCo averages them with the object's defaults and the 150 N squeeze sank
# the pads 9-11 mm into fruit (5 mm into a 15 mm marker at 23 N).
PAD_SOLREF = (0.01, 1.0)  # time constant >= 2 * SIM_DT
PAD_SOLIMP = (0.95, 0.99, 0.001)
PAD_PRIORITY = 1  # > the objects' 0: the pad's solref, solimp, friction and condim decide

# Simulation options the gripper is tuned for; the scene should use them too (an attached spec keeps
# the parent's options). The elliptic cone with impratio 10 cuts grasp creep ~50x versus pyramidal.
SIM_OPTIONS = {"timestep": SIM_DT, "integrator": "implicitfast", "cone": "elliptic", "impratio": 10.0}

ARM_CONTYPE, ARM_CONAFFINITY = 2, 1 | 16
GRIPPER_CONTYPE, GRIPPER_CONAFFINITY = 4, 1 | 8 | 16

# MuJoCo's geom groups: the renderer draws 0-2 by default, the rays skip 2 (coil_jax.data.pointcloud).
# Built-in geoms are in group 0; with Menagerie's visual meshes (group 2) the link capsules move to 3.
VISUAL_GROUP = 2
COLLISION_GROUP = 3
MENAGERIE_FR3_XML = ("franka_fr3", "fr3.xml")
MENAGERIE_MATERIAL = "fr3_menagerie_visual"
MENAGERIE_KIN_TOL = 1e-4  # m (and rad): Menagerie's link frames must equal the DH chain's


def _fmt(values) -> str:
    return " ".join(f"{float(v):.10g}" for v in np.ravel(values))


def _rotx_quat(alpha: float) -> np.ndarray:
    return np.array([np.cos(alpha / 2), np.sin(alpha / 2), 0.0, 0.0])


def _rotx(alpha: float) -> np.ndarray:
    c, s = np.cos(alpha), np.sin(alpha)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _link_frame(i: int) -> tuple[np.ndarray, np.ndarray]:
    """Body fr3_link{i} (1..7) in its parent: pos [3] and wxyz quat [4] from the DH table (module doc)."""
    a, d, alpha = _dh.DH_A[i - 1], _dh.DH_D[i - 1], _dh.DH_ALPHA[i - 1]
    return _rotx(alpha) @ np.array([a, 0.0, d]), _rotx_quat(alpha)


def _cylinder_inertial(p0, p1, radius: float, mass: float) -> str:
    """`<inertial>` of a solid cylinder of `mass` along the segment p0-p1 (a plausible link inertia)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    axis = axis / length if length > 0 else np.array([0.0, 0.0, 1.0])
    i_axial = 0.5 * mass * radius**2
    i_trans = mass * (3 * radius**2 + length**2) / 12.0
    inertia = i_trans * np.eye(3) + (i_axial - i_trans) * np.outer(axis, axis)
    full = [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]]
    return f'<inertial pos="{_fmt((p0 + p1) / 2)}" mass="{mass:.6g}" fullinertia="{_fmt(full)}"/>'


def _link_geom(i: int) -> str:
    p0, p1, r = LINK_CAPSULES[i]
    return (f'<geom name="fr3_link{i}_col" type="capsule" fromto="{_fmt(p0)} {_fmt(p1)}" size="{r}" '
            f'contype="{ARM_CONTYPE}" conaffinity="{ARM_CONAFFINITY}" rgba="0.92 0.92 0.95 1"/>')


def _finger(side: str, sign: float) -> str:
    """A slide finger; `sign` = +1 (left, +y) or -1 (right, -y). Its inner pad face sits at y = sign*q."""
    pad_y = sign * PAD_HALF[1]
    link_y = sign * (2 * PAD_HALF[1] + FINGER_LINK_HALF[1])
    link_z = 2 * HAND_HALF[2] + FINGER_LINK_HALF[2]
    return f"""
          <body name="{side}_finger" gravcomp="1">
            <inertial pos="0 {link_y:.6g} {link_z:.6g}" mass="{FINGER_MASS}" diaginertia="2e-5 2e-5 1e-5"/>
            <joint name="{side}_finger" type="slide" axis="0 {sign:.0f} 0" range="0 {GRIPPER_MAX_OPENING / 2}"
                   armature="0.05" damping="2"/>
            <geom name="{side}_finger_link" type="box" size="{_fmt(FINGER_LINK_HALF)}"
                  pos="0 {link_y:.6g} {link_z:.6g}" contype="{GRIPPER_CONTYPE}"
                  conaffinity="{GRIPPER_CONAFFINITY}" rgba="0.15 0.15 0.15 1"/>
            <geom name="{side}_pad" type="box" size="{_fmt(PAD_HALF)}" pos="0 {pad_y:.6g} {TCP_OFFSET[2]:.6g}"
                  friction="{_fmt(PAD_FRICTION)}" condim="4" priority="{PAD_PRIORITY}"
                  solref="{_fmt(PAD_SOLREF)}" solimp="{_fmt(PAD_SOLIMP)}" contype="{GRIPPER_CONTYPE}"
                  conaffinity="{GRIPPER_CONAFFINITY}" rgba="0.3 0.3 0.3 1"/>
          </body>"""


def _arm_bodies() -> str:
    """Nested `<body>` XML for links 1..7, the flange site and the gripper."""
    hand = f"""
        <body name="fr3_hand" pos="0 0 {FLANGE_D}" quat="{_fmt(TCP_QUAT)}" gravcomp="1">
          <inertial pos="0 0 {HAND_HALF[2]}" mass="{HAND_MASS}" diaginertia="1.2e-3 8e-4 9e-4"/>
          <geom name="hand_col" type="box" size="{_fmt(HAND_HALF)}" pos="0 0 {HAND_HALF[2]}"
                contype="{GRIPPER_CONTYPE}" conaffinity="{GRIPPER_CONAFFINITY}" rgba="0.2 0.2 0.2 1"/>
          <site name="{TCP_SITE}" pos="{_fmt(TCP_OFFSET)}" size="0.005" rgba="1 0 0 1"/>
          {_finger("left", 1.0)}
          {_finger("right", -1.0)}
        </body>"""
    inner = f'<site name="{FLANGE_SITE}" pos="0 0 {FLANGE_D}" size="0.005"/>' + hand
    for i in range(7, 0, -1):
        pos, quat = _link_frame(i)
        p0, p1, r = LINK_CAPSULES[i]
        inner = f"""
      <body name="fr3_link{i}" pos="{_fmt(pos)}" quat="{_fmt(quat)}" gravcomp="1">
        {_cylinder_inertial(p0, p1, r, LINK_MASS[i])}
        <joint name="{JOINT_NAMES[i - 1]}" axis="0 0 1" range="{Q_MIN[i - 1]} {Q_MAX[i - 1]}"
               armature="{ARMATURE[i - 1]}" damping="1"/>
        {_link_geom(i)}
        {inner}
      </body>"""
    p0, p1, r = LINK_CAPSULES[0]
    return f"""
    <body name="fr3_link0">
      {_cylinder_inertial(p0, p1, r, LINK_MASS[0])}
      {_link_geom(0)}
      {inner}
    </body>"""


def _actuators() -> str:
    lines = []
    for i in range(7):
        lines.append(
            f'<position name="{ACTUATOR_NAMES[i]}" joint="{JOINT_NAMES[i]}" kp="{KP[i]}" kv="{KV[i]}" '
            f'ctrlrange="{Q_MIN[i]} {Q_MAX[i]}" forcerange="{-TAU_MAX[i]} {TAU_MAX[i]}"/>')
    lines.append(
        f'<position name="act_gripper" tendon="gripper_opening" kp="{GRIPPER_KP}" kv="{GRIPPER_KV}" '
        f'ctrlrange="0 {GRIPPER_MAX_OPENING}" forcerange="{-GRIPPER_FORCE_MAX} {GRIPPER_FORCE_MAX}"/>')
    return "\n    ".join(lines)


def _mjcf(with_floor: bool) -> str:
    floor = ('<geom name="floor" type="plane" size="2 2 0.05" contype="1" conaffinity="1" '
             'rgba="0.6 0.6 0.6 1"/>') if with_floor else ""
    # The standalone model carries the simulation options; an attached robot takes its scene's.
    option = ("<option " + " ".join(f'{k}="{v}"' for k, v in SIM_OPTIONS.items()) + "/>"
              if with_floor else "")
    home_qpos = _fmt(np.concatenate([HOME_QPOS, [GRIPPER_MAX_OPENING / 2] * 2]))
    home_ctrl = _fmt(np.concatenate([HOME_QPOS, [GRIPPER_MAX_OPENING]]))
    return f"""<mujoco model="fr3_gripper">
  <compiler angle="radian" autolimits="true"/>
  {option}
  <worldbody>
    <light name="robot_light" pos="0 0 3" dir="0 0 -1" directional="true"/>
    {floor}
    {_arm_bodies()}
  </worldbody>
  <tendon>
    <fixed name="gripper_opening">
      <joint joint="left_finger" coef="1"/>
      <joint joint="right_finger" coef="1"/>
    </fixed>
  </tendon>
  <equality>
    <joint name="finger_mirror" joint1="right_finger" joint2="left_finger" polycoef="0 1 0 0 0"/>
  </equality>
  <actuator>
    {_actuators()}
  </actuator>
  <keyframe>
    <key name="home" qpos="{home_qpos}" ctrl="{home_ctrl}"/>
  </keyframe>
</mujoco>
"""


def _check_menagerie(menagerie_path: str) -> str:
    xml = os.path.join(menagerie_path, *MENAGERIE_FR3_XML)
    if not os.path.isfile(xml):
        raise FileNotFoundError(
            f"SceneConfig.menagerie_dir / menagerie_path = {menagerie_path!r} lacks {xml}; coil-jax never "
            "downloads MuJoCo Menagerie: clone it there yourself, or leave it empty for the built-in robot")
    return xml


def _same_rotation(q1, q2, tol: float = 1e-6) -> bool:
    return abs(abs(float(np.dot(q1, q2))) - 1.0) < tol


def _adopt_menagerie_arm(spec: mujoco.MjSpec, menagerie_path: str) -> None:
    """Gives the built-in arm in `spec` the link inertials and visual meshes of Menagerie's franka_fr3.

    Checked first: Menagerie's body frames fr3_link1..7 equal the DH chain's (Franka's URDF frames are the
    DH frames) and its joint ranges the datasheet's, so that everything tested against the built-in
    kinematics holds. What is taken: each moving link's mass, centre of mass and principal inertia, and
    its visual-only mesh geoms (group VISUAL_GROUP, no contacts, one plain material: Menagerie's PBR
    textures are not copied). What stays built-in: collision capsules (MJX-fast; Menagerie's collision
    meshes are dropped), joint armature and damping, actuators and gains (tuned for them, module doc),
    the gripper and the TCP.
    """
    xml = _check_menagerie(menagerie_path)
    try:
        src = mujoco.MjSpec.from_file(xml)
        src_model = src.compile()
    except Exception as e:  # MuJoCo raises ValueError for parse and compile errors alike
        raise ValueError(f"{xml}: MuJoCo cannot load it: {e}") from e
    for i, name in enumerate(BODY_NAMES[1:8], start=1):
        if mujoco.mj_name2id(src_model, mujoco.mjtObj.mjOBJ_BODY, name) < 0:
            raise ValueError(f"{xml}: no body {name!r} (expected Menagerie's franka_fr3 naming, fr3_link0..7)")
        a, (pos, quat) = src_model.body(name), _link_frame(i)
        if np.abs(a.pos - pos).max() > MENAGERIE_KIN_TOL or not _same_rotation(a.quat, quat):
            raise ValueError(f"{xml}: body {name!r} sits at pos {a.pos.tolist()} quat {a.quat.tolist()} in its "
                             f"parent; the FR3 DH table puts it at {pos.tolist()} {quat.tolist()}")
    for i, name in enumerate(JOINT_NAMES):
        if mujoco.mj_name2id(src_model, mujoco.mjtObj.mjOBJ_JOINT, name) < 0:
            raise ValueError(f"{xml}: no joint {name!r} (expected fr3_joint1..7)")
        rng = src_model.joint(name).range
        if np.abs(rng - [Q_MIN[i], Q_MAX[i]]).max() > MENAGERIE_KIN_TOL:
            raise ValueError(f"{xml}: joint {name!r} range {rng.tolist()} differs from the FR3 datasheet's "
                             f"[{Q_MIN[i]}, {Q_MAX[i]}]")

    spec.add_material(name=MENAGERIE_MATERIAL, rgba=[0.95, 0.95, 0.95, 1.0])
    meshdir = os.path.join(os.path.dirname(xml), src.meshdir)
    src_meshes = {m.name or os.path.splitext(os.path.basename(m.file))[0]: m for m in src.meshes}
    mesh_type = mujoco.mjtGeom.mjGEOM_MESH
    for i, name in enumerate(BODY_NAMES[:8]):
        body = spec.body(name)
        if i > 0:  # fr3_link0 is welded to the world: its inertia never enters the dynamics
            a = src_model.body(name)
            body.mass, body.ipos, body.iquat, body.inertia = float(a.mass[0]), a.ipos, a.iquat, a.inertia
            body.fullinertia = [np.nan] * 6  # the built-in's full inertia would override the principal one
        for g in body.geoms:  # the capsules collide but are not drawn where the meshes are
            g.group = COLLISION_GROUP
        for g in src.body(name).geoms:
            if g.type != mesh_type or g.contype or g.conaffinity:
                continue  # Menagerie's collision meshes: the capsules replace them
            m = src_meshes[g.meshname]
            mesh_name = f"menagerie_{g.meshname}"
            if spec.mesh(mesh_name) is None:
                spec.add_mesh(name=mesh_name, file=os.path.join(meshdir, m.file), scale=m.scale,
                              refpos=m.refpos, refquat=m.refquat, inertia=m.inertia)
            body.add_geom(name=f"{name}_{g.meshname}_visual", type=mesh_type, meshname=mesh_name, pos=g.pos,
                          quat=g.quat, group=VISUAL_GROUP, contype=0, conaffinity=0, density=0.0,
                          material=MENAGERIE_MATERIAL)


def apply_sim_options(spec: mujoco.MjSpec) -> mujoco.MjSpec:
    """Sets `SIM_OPTIONS` on `spec` (e.g. the scene the robot is attached to); returns it."""
    spec.option.timestep = SIM_OPTIONS["timestep"]
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = SIM_OPTIONS["impratio"]
    return spec


def build_robot_spec(menagerie_path: str = "") -> mujoco.MjSpec:
    """The robot alone as an MjSpec: base body `fr3_link0` at the origin, a light, nothing else.

    Attach it into a scene with `frame = scene.worldbody.add_frame(pos=...)` and
    `scene.attach(build_robot_spec(), frame=frame, prefix="")`.
    menagerie_path: a MuJoCo Menagerie checkout (holding franka_fr3/fr3.xml) whose FR3 link inertials and
    visual meshes the arm takes (`_adopt_menagerie_arm`); empty: the built-in robot alone. Names, gains,
    collision geometry, the gripper and the TCP are the built-in's either way. Menagerie's robotiq_2f85 is
    not used: its four-bar linkage (8 joints, a 0..255 control, an opening nonlinear in the driver angle)
    does not fit the gripper interface the collector, grasp planner and dataset share (opening =
    q_left + q_right in metres); the built-in gripper has the 2F-85's stroke and pad size.
    """
    spec = mujoco.MjSpec.from_string(_mjcf(with_floor=False))
    if menagerie_path:
        _adopt_menagerie_arm(spec, menagerie_path)
    return spec


def robot_xml() -> str:
    """A complete standalone MJCF of the robot on a floor plane (for tests and viewing)."""
    return _mjcf(with_floor=True)
