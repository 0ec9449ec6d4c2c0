"""The FR3 + gripper model against Franka's DH table and datasheet, and its actuation in simulation."""
import mujoco
import numpy as np
import pytest

from franka_scene import kinematics, robot

# FR3 datasheet values, written out here independently of robot.py.
DATASHEET_Q_MIN = [-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159]
DATASHEET_Q_MAX = [2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159]
DATASHEET_TAU = [87, 87, 87, 87, 12, 12, 12]
DATASHEET_QD = [2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26]


def _model(with_floor=True):
    if with_floor:
        return mujoco.MjModel.from_xml_string(robot.robot_xml())
    return robot.apply_sim_options(robot.build_robot_spec()).compile()


def _rot_err_deg(r_a, r_b):
    cos = (np.trace(r_a.T @ r_b) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _site_pose(model, data, name):
    pose = np.eye(4)
    pose[:3, :3] = data.site(name).xmat.reshape(3, 3)
    pose[:3, 3] = data.site(name).xpos
    return pose


def _joint_qpos_adr(model):
    return np.array([model.jnt_qposadr[model.joint(n).id] for n in robot.JOINT_NAMES])


def _random_q(rng, n):
    return rng.uniform(robot.Q_MIN, robot.Q_MAX, size=(n, 7))


def test_fk_matches_dh_table():
    model = _model()
    data = mujoco.MjData(model)
    adr = _joint_qpos_adr(model)
    rng = np.random.default_rng(0)
    pos_err, rot_err = [], []
    for q in _random_q(rng, 50):
        data.qpos[adr] = q
        mujoco.mj_kinematics(model, data)
        for site, expected in ((robot.FLANGE_SITE, kinematics.fk_dh(q)), (robot.TCP_SITE, kinematics.fk_tcp(q))):
            pose = _site_pose(model, data, site)
            pos_err.append(np.linalg.norm(pose[:3, 3] - expected[:3, 3]))
            rot_err.append(_rot_err_deg(pose[:3, :3], expected[:3, :3]))
    print(f"FK vs DH over 50 configs: max pos err {max(pos_err):.2e} m, max rot err {max(rot_err):.2e} deg")
    assert max(pos_err) < 1e-3
    assert max(rot_err) < 0.5


def test_tcp_offset_from_flange():
    model = _model()
    data = mujoco.MjData(model)
    data.qpos[_joint_qpos_adr(model)] = robot.HOME_QPOS
    mujoco.mj_kinematics(model, data)
    flange, tcp = _site_pose(model, data, robot.FLANGE_SITE), _site_pose(model, data, robot.TCP_SITE)
    rel = np.linalg.inv(flange) @ tcp
    np.testing.assert_allclose(rel[:3, 3], robot.TCP_OFFSET, atol=1e-9)
    # The TCP lies midway between the pad centres, and its y axis is the closing direction.
    left, right = data.geom("left_pad").xpos, data.geom("right_pad").xpos
    np.testing.assert_allclose((left + right) / 2, tcp[:3, 3], atol=1e-9)
    closing = (left - right) / np.linalg.norm(left - right)
    assert abs(closing @ tcp[:3, 1]) > 1 - 1e-9
    # At home the gripper points straight down.
    np.testing.assert_allclose(tcp[:3, 2], [0, 0, -1], atol=1e-3)


def test_limits_and_force_ranges_match_datasheet():
    model = _model()
    for i, name in enumerate(robot.JOINT_NAMES):
        jid = model.joint(name).id
        assert model.jnt_limited[jid]
        np.testing.assert_allclose(model.jnt_range[jid], [DATASHEET_Q_MIN[i], DATASHEET_Q_MAX[i]], atol=1e-9)
        act = model.actuator(robot.ACTUATOR_NAMES[i])
        assert model.actuator_trnid[act.id, 0] == jid
        np.testing.assert_allclose(act.ctrlrange, [DATASHEET_Q_MIN[i], DATASHEET_Q_MAX[i]], atol=1e-9)
        np.testing.assert_allclose(act.forcerange, [-DATASHEET_TAU[i], DATASHEET_TAU[i]], atol=1e-9)
        assert model.actuator_forcelimited[act.id] and model.actuator_ctrllimited[act.id]
    np.testing.assert_allclose(robot.QD_MAX, DATASHEET_QD)
    grip = model.actuator("act_gripper")
    np.testing.assert_allclose(grip.ctrlrange, [0.0, 0.085])
    assert 100 <= grip.forcerange[1] <= 200
    assert [model.actuator(i).name for i in range(model.nu)] == list(robot.ACTUATOR_NAMES)
    assert 17.3 < model.body_mass.sum() < 18.3


def _pad_opening(data):
    """Distance between the inner pad faces, from the pad geoms' world poses."""
    left, right = data.geom("left_pad"), data.geom("right_pad")
    axis = left.xpos - right.xpos
    return np.linalg.norm(axis) - 2 * robot.PAD_HALF[1]


@pytest.mark.parametrize("target", [0.085, 0.0, 0.04])
def test_gripper_tracks_opening(target):
    model = _model()
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    data.ctrl[-1] = target
    for _ in range(int(1.0 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    opening = _pad_opening(data)
    left, right = (data.qpos[model.jnt_qposadr[model.joint(n).id]] for n in robot.FINGER_JOINT_NAMES)
    assert abs(opening - target) < 1e-3, opening
    assert abs(left - right) < 1e-4  # mirror coupling


def test_arm_tracks_position_targets():
    model = _model(with_floor=False)
    data = mujoco.MjData(model)
    adr = _joint_qpos_adr(model)
    rng = np.random.default_rng(1)
    errs = []
    for _ in range(5):
        mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
        target = np.clip(robot.HOME_QPOS + rng.uniform(-0.5, 0.5, 7), robot.Q_MIN + 0.05, robot.Q_MAX - 0.05)
        data.ctrl[:7] = target
        for _ in range(int(1.0 / model.opt.timestep)):
            mujoco.mj_step(model, data)
        assert np.all(np.isfinite(data.qpos))
        errs.append(np.abs(data.qpos[adr] - target).max())
    print(f"joint tracking error after 1 s: max {max(errs) * 1e3:.3f} mrad")
    assert max(errs) < 2e-3  # stated tolerance: 2 mrad after 1 s


def test_home_keyframe_is_stable():
    model = _model()
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    adr = _joint_qpos_adr(model)
    for _ in range(int(2.0 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))
    assert np.abs(data.qpos[adr] - robot.HOME_QPOS).max() < 1e-3
    assert data.ncon == 0  # the robot at home touches nothing (no self-collision, clear of the floor)


def test_collision_bits_exclude_self_collision():
    model = _model()
    arm = [model.geom(f"fr3_link{i}_col").id for i in range(8)]
    grip = [model.geom(n).id for n in ("hand_col", "left_pad", "right_pad", "left_finger_link", "right_finger_link")]
    robot_geoms = arm + grip
    for g in arm:
        assert (model.geom_contype[g], model.geom_conaffinity[g]) == (2, 1 | 16)
        assert model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE
    for g in grip:
        assert (model.geom_contype[g], model.geom_conaffinity[g]) == (4, 1 | 8 | 16)
        assert model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
    for a in robot_geoms:
        for b in robot_geoms:
            hits = (model.geom_contype[a] & model.geom_conaffinity[b]) or (model.geom_contype[b] & model.geom_conaffinity[a])
            assert not hits


def test_gripper_holds_half_kilogram_box():
    spec = robot.apply_sim_options(robot.build_robot_spec())
    tcp = kinematics.fk_tcp(robot.HOME_QPOS)
    width = 0.04
    box = spec.worldbody.add_body(name="box", pos=tcp[:3, 3])
    box.add_freejoint()
    # 4 cm along the closing direction (base y at home), 3 cm x 5 cm otherwise; contype 8 like objects.
    box.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.015, width / 2, 0.025], mass=0.5,
                 contype=8, conaffinity=1 | 4, friction=[1.0, 0.01, 0.001])
    model = spec.compile()
    data = mujoco.MjData(model)
    arm_adr = _joint_qpos_adr(model)
    data.qpos[arm_adr] = robot.HOME_QPOS
    for n in robot.FINGER_JOINT_NAMES:
        data.qpos[model.jnt_qposadr[model.joint(n).id]] = width / 2
    box_adr = model.jnt_qposadr[model.body("box").jntadr[0]]
    data.qpos[box_adr:box_adr + 3] = tcp[:3, 3]
    data.qpos[box_adr + 3:box_adr + 7] = [1, 0, 0, 0]
    data.ctrl[:7] = robot.HOME_QPOS
    data.ctrl[7] = 0.0  # close
    z = []
    for _ in range(int(1.0 / model.opt.timestep)):
        mujoco.mj_step(model, data)
        z.append(data.qpos[box_adr + 2])
    drop, creep = tcp[2, 3] - z[-1], z[len(z) // 2] - z[-1]
    print(f"0.5 kg box: drop {drop * 1e3:.2f} mm in 1 s, {creep * 1e3:.3f} mm in the last 0.5 s")
    assert np.all(np.isfinite(data.qpos))
    assert drop < 3e-3 and creep < 0.5e-3


def test_attached_robot_has_same_fk():
    scene = mujoco.MjSpec()
    scene.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.6, 0.6, 0.375],
                             pos=[0.4, 0, 0.375])
    frame_pos = np.array([0.0, 0.0, 0.75])
    yaw = 0.3
    frame_quat = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    frame = scene.worldbody.add_frame(pos=frame_pos, quat=frame_quat)
    scene.attach(robot.build_robot_spec(), frame=frame, prefix="")
    model = scene.compile()
    data = mujoco.MjData(model)
    base = np.eye(4)
    base[:3, :3] = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    base[:3, 3] = frame_pos
    adr = _joint_qpos_adr(model)
    for q in _random_q(np.random.default_rng(2), 5):
        data.qpos[adr] = q
        mujoco.mj_kinematics(model, data)
        expected = base @ kinematics.fk_tcp(q)
        pose = _site_pose(model, data, robot.TCP_SITE)
        assert np.linalg.norm(pose[:3, 3] - expected[:3, 3]) < 1e-6
        assert _rot_err_deg(pose[:3, :3], expected[:3, :3]) < 1e-4
    assert model.nu == 8 and model.key("home") is not None


def test_mjx_forward_matches_mujoco_and_tracks_targets():
    import jax
    from mujoco import mjx

    model = _model()
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    target = robot.HOME_QPOS + np.array([0.2, -0.2, 0.2, 0.2, -0.3, 0.3, -0.3])
    data.ctrl[:7] = target
    data.ctrl[7] = 0.04
    data.qvel[:] = 0.3
    mx = mjx.put_model(model)

    # Same forces and accelerations as MuJoCo (actuators saturate here, gravcomp, tendon, equality).
    dx = jax.jit(lambda d: mjx.forward(mx, d))(mjx.put_data(model, data))
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(np.asarray(dx.site_xpos), data.site_xpos, atol=1e-5)
    np.testing.assert_allclose(np.asarray(dx.qacc), data.qacc, rtol=1e-3, atol=1e-2)

    # MJX (the environment's simulator) tracks the targets within 2 mrad / 1 mm after 1 s.
    @jax.jit
    def rollout(d):  # model closed over: faster on the CPU
        return jax.lax.fori_loop(0, int(1.0 / robot.SIM_DT), lambda _, d: mjx.step(mx, d), d)

    dx = rollout(mjx.put_data(model, data))
    qpos = np.asarray(dx.qpos)
    assert np.all(np.isfinite(qpos))
    assert np.abs(qpos[_joint_qpos_adr(model)] - target).max() < 2e-3
    fingers = [model.jnt_qposadr[model.joint(n).id] for n in robot.FINGER_JOINT_NAMES]
    assert abs(qpos[fingers].sum() - 0.04) < 1e-3
