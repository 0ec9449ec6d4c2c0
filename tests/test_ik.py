"""The batched DLS IK against mink on the same model and targets, the rot6d helpers, and limits."""
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from coil_jax import control
from franka_scene import kinematics, robot

N_TARGETS = 32
POS_TOL, ROT_TOL = 1e-4, 1e-3  # m, rad: both solvers' convergence thresholds


@functools.lru_cache(maxsize=None)
def _setup():
    model = mujoco.MjModel.from_xml_string(robot.robot_xml())
    return model, control.prepare(model)


def _targets(seed=0, n=N_TARGETS):
    """Reachable targets: numpy-DH TCP poses of random configurations within the joint limits."""
    qs = np.random.default_rng(seed).uniform(robot.Q_MIN, robot.Q_MAX, size=(n, 7))
    return np.stack([kinematics.fk_tcp(q) for q in qs])


def _pose_errors(pose_a, pose_b):
    pos = np.linalg.norm(pose_a[:3, 3] - pose_b[:3, 3])
    cos = (np.trace(pose_a[:3, :3].T @ pose_b[:3, :3]) - 1) / 2
    return pos, np.arccos(np.clip(cos, -1, 1))


def _mink_solve(model, target, iters=200):
    import mink

    q_home = model.key("home").qpos.copy()
    configuration = mink.Configuration(model)
    configuration.update(q_home)
    task = mink.FrameTask(robot.TCP_SITE, "site", position_cost=1.0, orientation_cost=1.0, lm_damping=1e-3)
    task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(target[:3, :3]), target[:3, 3]))
    posture = mink.PostureTask(model, cost=1e-4)
    posture.set_target(q_home)
    limits = [mink.ConfigurationLimit(model)]
    dt = 0.01
    adr = [model.jnt_qposadr[model.joint(n).id] for n in robot.JOINT_NAMES]
    for _ in range(iters):
        q7 = configuration.q[adr]
        pos_err, rot_err = _pose_errors(kinematics.fk_tcp(q7), target)
        if pos_err < POS_TOL and rot_err < ROT_TOL:
            return q7, True
        vel = mink.solve_ik(configuration, [task, posture], dt, "daqp", damping=1e-3, limits=limits)
        configuration.integrate_inplace(vel, dt)
    q7 = configuration.q[adr]
    pos_err, rot_err = _pose_errors(kinematics.fk_tcp(q7), target)
    return q7, bool(pos_err < POS_TOL and rot_err < ROT_TOL)


def test_solve_ik_agrees_with_mink():
    model, km = _setup()
    targets = _targets()
    config = control.IKConfig(pos_tol=POS_TOL, rot_tol=ROT_TOL)
    home = jnp.asarray(robot.HOME_QPOS, jnp.float32)
    solve = jax.jit(jax.vmap(lambda p, r: control.solve_ik(km, home, p, r, 200, config)))
    q_ours, conv_ours = solve(jnp.asarray(targets[:, :3, 3], jnp.float32),
                              jnp.asarray(targets[:, :3, :3], jnp.float32))
    q_ours, conv_ours = np.asarray(q_ours, np.float64), np.asarray(conv_ours)
    mink_results = [_mink_solve(model, t) for t in targets]
    q_mink = np.stack([r[0] for r in mink_results])
    conv_mink = np.array([r[1] for r in mink_results])

    # Our convergence flag agrees with the independent numpy FK (float32 slack on the thresholds).
    for q, c, t in zip(q_ours, conv_ours, targets):
        pos_err, rot_err = _pose_errors(kinematics.fk_tcp(q), t)
        if c:
            assert pos_err < 2 * POS_TOL and rot_err < 2 * ROT_TOL
        assert np.all(q >= robot.Q_MIN - 1e-6) and np.all(q <= robot.Q_MAX + 1e-6)
    both = conv_ours & conv_mink
    for i in np.nonzero(both)[0]:
        pos_err, rot_err = _pose_errors(kinematics.fk_tcp(q_ours[i]), kinematics.fk_tcp(q_mink[i]))
        assert pos_err < 1e-3 and np.degrees(rot_err) < 1.0
    print(f"\nconvergence from home over {N_TARGETS} random reachable targets: ours {conv_ours.mean():.0%}, "
          f"mink {conv_mink.mean():.0%}, both {both.mean():.0%}")
    assert conv_ours.mean() >= 0.6
    assert both.sum() >= N_TARGETS // 2


def test_rot6d_round_trip_against_numpy():
    rng = np.random.default_rng(3)
    mats = np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(20)])
    mats *= np.linalg.det(mats)[:, None, None]  # proper rotations
    r6 = np.asarray(control.matrix_to_rot6d(jnp.asarray(mats)))
    np.testing.assert_allclose(r6, np.concatenate([mats[:, :, 0], mats[:, :, 1]], -1), atol=1e-6)
    np.testing.assert_allclose(np.asarray(control.rot6d_to_matrix(jnp.asarray(r6))), mats, atol=1e-5)

    # A noisy, unnormalised 6D vector: compare with numpy Gram-Schmidt.
    noisy = r6 * 3.0 + rng.normal(scale=0.2, size=r6.shape)
    out = np.asarray(control.rot6d_to_matrix(jnp.asarray(noisy)))
    for v, rot in zip(noisy, out):
        b1 = v[:3] / np.linalg.norm(v[:3])
        b2 = v[3:] - (b1 @ v[3:]) * b1
        b2 /= np.linalg.norm(b2)
        np.testing.assert_allclose(rot, np.stack([b1, b2, np.cross(b1, b2)], -1), atol=1e-5)
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-5)
        assert np.linalg.det(rot) > 0.999
    with pytest.raises(ValueError, match="r6"):
        control.rot6d_to_matrix(jnp.zeros(5))


def test_quaternion_and_matrix_targets_agree():
    _, km = _setup()
    t = _targets(seed=5, n=1)[0]
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, t[:3, :3].ravel())
    step = jax.jit(lambda q, p, r: control.ik_step(km, q, p, r))
    q0 = jnp.asarray(robot.HOME_QPOS, jnp.float32)
    p = jnp.asarray(t[:3, 3], jnp.float32)
    q_mat = step(q0, p, jnp.asarray(t[:3, :3], jnp.float32))
    q_quat = step(q0, p, jnp.asarray(-quat, jnp.float32))  # q and -q are the same rotation
    np.testing.assert_allclose(np.asarray(q_quat), np.asarray(q_mat), atol=1e-5)
    assert np.abs(np.asarray(q_mat) - robot.HOME_QPOS).max() > 1e-3  # it moved


def test_controller_respects_joint_and_velocity_limits_and_maps_gripper():
    _, km = _setup()
    ctrl_dt = 0.05
    controller = control.Controller(km, ctrl_dt)
    rng = np.random.default_rng(7)
    # Start next to the limits; targets partly out of reach (beyond 1 m) so the solver pushes hard.
    q = np.clip(rng.uniform(robot.Q_MIN, robot.Q_MAX, size=(2, 4, 7)), robot.Q_MIN + 0.01, robot.Q_MAX - 0.01)
    rots = np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(8)]).reshape(2, 4, 3, 3)
    rots *= np.linalg.det(rots)[..., None, None]
    pos = rng.uniform([-1.2, -1.2, -0.2], [1.2, 1.2, 1.4], size=(2, 4, 3))
    g = np.array([0.0, 1.0, 0.5, 2.0])[None, :].repeat(2, 0)  # 2.0 is clipped to closed
    action = np.concatenate([pos, np.asarray(control.matrix_to_rot6d(jnp.asarray(rots))), g[..., None]], -1)
    q_cur = jnp.asarray(q, jnp.float32)
    for _ in range(20):
        ctrl = np.asarray(controller(q_cur, jnp.asarray(action, jnp.float32)))
        assert ctrl.shape == (2, 4, 8)
        step = np.abs(ctrl[..., :7] - np.asarray(q_cur))
        assert np.all(step <= robot.QD_MAX * ctrl_dt + 1e-5)
        assert np.all(ctrl[..., :7] >= robot.Q_MIN - 1e-6) and np.all(ctrl[..., :7] <= robot.Q_MAX + 1e-6)
        q_cur = jnp.asarray(ctrl[..., :7])
    np.testing.assert_allclose(ctrl[0, :, 7], [0.085, 0.0, 0.0425, 0.0], atol=1e-7)


def test_controller_reaches_a_target_in_closed_loop():
    _, km = _setup()
    ctrl_dt = 0.05
    controller = control.Controller(km, ctrl_dt)
    t = kinematics.fk_tcp(robot.HOME_QPOS + np.array([0.3, 0.2, -0.2, 0.3, 0.2, -0.3, 0.4]))
    action = np.concatenate([t[:3, 3], np.concatenate([t[:3, 0], t[:3, 1]]), [0.0]])[None]
    q = jnp.asarray(robot.HOME_QPOS[None], jnp.float32)
    for _ in range(40):  # 2 s of commanded motion
        q = controller(q, jnp.asarray(action, jnp.float32))[:, :7]
    pos_err, rot_err = _pose_errors(kinematics.fk_tcp(np.asarray(q[0], np.float64)), t)
    assert pos_err < 1e-3 and np.degrees(rot_err) < 0.5
