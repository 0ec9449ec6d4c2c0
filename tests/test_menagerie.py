"""The Menagerie path of franka_scene.robot: the arm takes franka_fr3's inertials and visual meshes.

No Menagerie checkout is shipped or downloaded, so the tests write a directory in its layout
(franka_fr3/fr3.xml with compiler meshdir="assets", classes visual / collision, a `base` body around
fr3_link0..7 in Franka's URDF frames, position actuators named after the joints, OBJ visual and STL
collision meshes) with its own inertials. Set COIL_MENAGERIE_DIR to a real checkout to run the same checks
on it (test_real_menagerie_checkout).
"""
import os

import mujoco
import numpy as np
import pytest
import trimesh

from franka_scene import kinematics, robot
from franka_scene import scene as scene_lib

# Franka's URDF link frames (pos, wxyz quat in the parent), written out independently of the DH table.
URDF_FRAMES = (
    ("0 0 0.333", "1 0 0 0"), ("0 0 0", "1 -1 0 0"), ("0 -0.316 0", "1 1 0 0"), ("0.0825 0 0", "1 1 0 0"),
    ("-0.0825 0.384 0", "1 -1 0 0"), ("0 0 0", "1 1 0 0"), ("0.088 0 0", "1 1 0 0"))
MASSES = (2.9275, 2.9355, 2.2449, 2.6156, 2.3271, 1.8170, 0.6271)
VISUALS_PER_LINK = 2


def _inertial(i: int) -> str:
    q = np.array([1.0, 0.1 * i, -0.05, 0.2])
    q /= np.linalg.norm(q)
    diag = np.array([0.02, 0.015, 0.006]) * (1 + 0.1 * i)
    return (f'<inertial pos="{0.01 * i} {-0.02 - 0.005 * i} {0.03}" quat="{" ".join(map(str, q))}" '
            f'mass="{MASSES[i - 1]}" diaginertia="{" ".join(map(str, diag))}"/>')


def write_menagerie(root, frames=URDF_FRAMES) -> str:
    """A Menagerie-layout franka_fr3 under `root`; returns `root`."""
    assets = os.path.join(root, "franka_fr3", "assets")
    os.makedirs(assets, exist_ok=True)
    mesh_xml, bodies = [], []
    for i in range(8):
        for k in range(VISUALS_PER_LINK):  # visual meshes of a few hundred faces, off the body origin
            m = trimesh.creation.icosphere(subdivisions=2, radius=0.04 + 0.01 * k)
            m.apply_translation([0.01 * k, -0.02, 0.03 * i % 0.1])
            m.export(os.path.join(assets, f"link{i}_{k}.obj"))
            mesh_xml.append(f'<mesh file="link{i}_{k}.obj"/>')
        trimesh.creation.box(extents=[0.08, 0.08, 0.12]).export(os.path.join(assets, f"link{i}.stl"))
        mesh_xml.append(f'<mesh name="link{i}_coll" file="link{i}.stl"/>')
    for i in range(7, -1, -1):
        geoms = "".join(f'<geom mesh="link{i}_{k}" material="paint" class="visual"/>' for k in range(VISUALS_PER_LINK))
        geoms += f'<geom name="fr3_link{i}_collision" mesh="link{i}_coll" class="collision"/>'
        if i == 0:
            bodies = f'<body name="fr3_link0">{geoms}{bodies}</body>'
            continue
        pos, quat = frames[i - 1]
        j = i - 1
        site = '<site name="attachment_site" pos="0 0 0.107"/>' if i == 7 else ""
        bodies = (f'<body name="fr3_link{i}" pos="{pos}" quat="{quat}">{_inertial(i)}'
                  f'<joint name="fr3_joint{i}" axis="0 0 1" range="{robot.Q_MIN[j]} {robot.Q_MAX[j]}" '
                  f'actuatorfrcrange="-{robot.TAU_MAX[j]} {robot.TAU_MAX[j]}"/>{geoms}{site}{bodies}</body>')
    actuators = "".join(f'<position class="fr3" name="fr3_joint{i}" joint="fr3_joint{i}" kp="4500" kv="450"/>'
                        for i in range(1, 8))
    xml = f"""<mujoco model="fr3">
  <compiler angle="radian" meshdir="assets"/>
  <option integrator="implicitfast"/>
  <default>
    <default class="fr3">
      <joint damping="0.21" armature="0.195" frictionloss="1.137"/>
      <position inheritrange="1"/>
      <default class="visual"><geom type="mesh" group="2" contype="0" conaffinity="0"/></default>
      <default class="collision"><geom type="mesh" group="3" mass="0" density="0"/></default>
    </default>
  </default>
  <asset><material name="paint" rgba="0.9 0.9 0.9 1"/>{"".join(mesh_xml)}</asset>
  <worldbody><body name="base" childclass="fr3">{bodies}</body></worldbody>
  <actuator>{actuators}</actuator>
  <keyframe><key name="home" qpos="0 0 0 -1.57079 0 1.57079 -0.7853"/></keyframe>
</mujoco>"""
    with open(os.path.join(root, "franka_fr3", "fr3.xml"), "w") as f:
        f.write(xml)
    return str(root)


def _compiled(menagerie_dir):
    return robot.apply_sim_options(robot.build_robot_spec(menagerie_dir)).compile()


def check_adopted(menagerie_dir):
    """The checks shared by the fixture and a real checkout."""
    src = mujoco.MjModel.from_xml_path(os.path.join(menagerie_dir, "franka_fr3", "fr3.xml"))
    model, builtin = _compiled(menagerie_dir), _compiled("")
    # names, limits and actuators stay the built-in's
    assert [model.actuator(i).name for i in range(model.nu)] == list(robot.ACTUATOR_NAMES)
    for name in robot.JOINT_NAMES:
        np.testing.assert_allclose(model.joint(name).range, builtin.joint(name).range)
    np.testing.assert_array_equal(model.actuator_gainprm, builtin.actuator_gainprm)
    assert model.nq == builtin.nq == 9 and model.nu == builtin.nu
    # inertials are Menagerie's for the moving links (compiled principal axes: any quat sign)
    for name in robot.BODY_NAMES[1:8]:
        a, b = model.body(name), src.body(name)
        np.testing.assert_allclose(a.mass, b.mass, rtol=1e-9)
        np.testing.assert_allclose(a.ipos, b.ipos, atol=1e-9)
        np.testing.assert_allclose(a.inertia, b.inertia, rtol=1e-6)
        assert abs(abs(a.iquat @ b.iquat) - 1) < 1e-6
    # visual meshes: as many as Menagerie's visual geoms, drawn (group 2) but never colliding; every other
    # geom is the built-in's, with the same collision bits
    vis = model.geom_group == robot.VISUAL_GROUP
    src_vis = (src.geom_type == mujoco.mjtGeom.mjGEOM_MESH) & (src.geom_contype == 0) & (src.geom_conaffinity == 0)
    assert vis.sum() == src_vis.sum() > 0
    assert np.all(model.geom_type[vis] == mujoco.mjtGeom.mjGEOM_MESH)
    assert not np.any(model.geom_contype[vis] | model.geom_conaffinity[vis])
    np.testing.assert_array_equal(model.geom_contype[~vis], builtin.geom_contype)
    np.testing.assert_array_equal(model.geom_type[~vis], builtin.geom_type)
    # ... and where Menagerie draws them: the visual geoms' world positions at random q equal the source's
    data, sdata = mujoco.MjData(model), mujoco.MjData(src)
    rng = np.random.default_rng(0)
    src_adr = [src.jnt_qposadr[src.joint(n).id] for n in robot.JOINT_NAMES]
    for q in rng.uniform(robot.Q_MIN, robot.Q_MAX, size=(5, 7)):
        data.qpos[:7], sdata.qpos[src_adr] = q, q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_kinematics(src, sdata)
        np.testing.assert_allclose(np.sort(data.geom_xpos[vis], 0), np.sort(sdata.geom_xpos[src_vis], 0), atol=1e-6)
        # the TCP still follows the numpy DH chain
        tcp = data.site(robot.TCP_SITE)
        np.testing.assert_allclose(tcp.xpos, kinematics.fk_tcp(q)[:3, 3], atol=1e-6)
    return model


@pytest.fixture(scope="module")
def menagerie(tmp_path_factory):
    return write_menagerie(tmp_path_factory.mktemp("menagerie"))


def test_arm_takes_menagerie_inertials_and_visuals(menagerie):
    model = check_adopted(menagerie)
    # the heavier Menagerie-style links still hold the home posture under the built-in gains
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    for _ in range(int(1.0 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    assert np.abs(data.qpos[:7] - robot.HOME_QPOS).max() < 2e-3


def test_scene_with_menagerie_arm_simulates_and_rays_skip_visual_meshes(menagerie):
    import jax
    from mujoco import mjx

    from coil_jax.data import pointcloud

    model = scene_lib.build_scene_model(scene_lib.SceneConfig(menagerie_dir=menagerie))
    vis = np.flatnonzero(model.geom_group == robot.VISUAL_GROUP)
    assert len(vis) == 8 * VISUALS_PER_LINK
    data = mujoco.MjData(model)
    data.qpos[:] = scene_lib.scene_layout(model).home_qpos
    mujoco.mj_forward(model, data)
    # a ray down onto a visual mesh that MuJoCo, seeing all groups, hits first; the rays' default mask (as
    # mjx.ray gets it) passes through to the capsule or whatever lies below
    gid, vec = np.zeros(1, np.int32), np.array([0.0, 0.0, -1.0])
    for v in vis:
        origin = data.geom_xpos[v] + np.array([0.0, 0.0, 0.5])
        mujoco.mj_ray(model, data, origin, vec, None, 1, -1, gid)
        if gid[0] in vis:
            break
    assert gid[0] in vis
    m, d = mjx.put_model(model), mjx.put_data(model, data)
    _, g = jax.jit(lambda d: pointcloud.cast_rays(m, d, origin, vec[None]))(d)
    mask = np.asarray(pointcloud.RAY_GEOMGROUP, np.uint8)
    mujoco.mj_ray(model, data, origin, vec, mask, 1, -1, gid)
    assert int(g[0]) == gid[0] and gid[0] not in vis
    # the scene's physics runs in MJX with the visual meshes present (they join no collision pair)
    d = jax.jit(lambda d: mjx.step(m, d))(d)
    assert np.all(np.isfinite(np.asarray(d.qpos)))


def test_menagerie_with_other_kinematics_is_refused(tmp_path):
    frames = list(URDF_FRAMES)
    frames[2] = ("0 -0.32 0", "1 1 0 0")  # fr3_link3 4 mm further out: not an FR3
    with pytest.raises(ValueError, match="fr3_link3"):
        robot.build_robot_spec(write_menagerie(tmp_path, frames))


def test_menagerie_path_missing_raises(tmp_path):
    with pytest.raises(FileNotFoundError, match="franka_fr3"):
        robot.build_robot_spec(str(tmp_path))


@pytest.mark.skipif(not os.environ.get("COIL_MENAGERIE_DIR"), reason="set COIL_MENAGERIE_DIR to a Menagerie checkout")
def test_real_menagerie_checkout():
    check_adopted(os.environ["COIL_MENAGERIE_DIR"])
