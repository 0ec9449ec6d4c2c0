"""Batched damped-least-squares differential IK at the FR3's TCP site, on the MJX model.

Poses are in the robot base frame (body `fr3_link0`), as everywhere in coil-jax; the world pose of the
base is read from the kinematics, so the same code serves `robot_xml()` and a scene with the robot
attached on a table.

Jacobian: one `mjx.kinematics` pass gives each arm joint's world axis `xaxis` and anchor `xanchor`; for
a chain of hinges the TCP's geometric Jacobian column is [axis x (p_tcp - anchor); axis]. This is exact
and the cheapest of the three options (see benchmarks in the report / `tests/test_ik.py`): it needs no
`com_pos` pass (which `mjx.support.jac` requires) and no 7 forward-mode tangents through the whole
scene's kinematics (which `jax.jacfwd` needs).

All functions take unbatched arrays (shapes in the docstrings) and are vmap/jit friendly; the model is
closed over (prepare it once with `prepare(mj_model)`, then jit a lambda that captures it).
"""
import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from franka_scene import robot


class IKConfig(NamedTuple):
    """DLS parameters (hashable, so it can be a static closure).

    damping: lambda of dq = J^T (J J^T + lambda^2 I)^-1 e (m / rad units).
    rot_weight: metres of position error per radian of orientation error in the task error.
    nullspace_gain: fraction of (HOME_QPOS - q) pulled in the Jacobian's null space per iteration.
    max_step: per-joint |dq| cap per iteration (rad); a (7,) tuple or a scalar. The whole step is
        scaled down uniformly, so the direction of motion is kept.
    pos_tol, rot_tol: convergence thresholds (m, rad) reported by `solve_ik`.
    """
    damping: float = 0.01
    rot_weight: float = 0.5
    nullspace_gain: float = 0.05
    max_step: tuple | float = 0.25
    pos_tol: float = 1e-4
    rot_tol: float = 1e-3


@dataclasses.dataclass(frozen=True)
class KinematicModel:
    """What the IK needs from a compiled model (close over it; do not pass it through jit)."""
    mx: mjx.Model
    data0: mjx.Data  # template data (qpos0 of the whole model)
    qpos_adr: np.ndarray  # (7,) qpos addresses of fr3_joint1..7
    jnt_id: np.ndarray  # (7,) joint ids
    site_id: int  # the TCP site
    base_id: int  # body fr3_link0
    q_min: np.ndarray
    q_max: np.ndarray


def prepare(model: mujoco.MjModel, prefix: str = "") -> KinematicModel:
    """Host-side set-up from a compiled MjModel (robot attached with `prefix`, default none)."""
    if isinstance(model, KinematicModel):
        return model
    if not isinstance(model, mujoco.MjModel):
        raise TypeError(f"model must be a mujoco.MjModel or KinematicModel, got {type(model).__name__}")
    jnt_id = np.array([model.joint(prefix + n).id for n in robot.JOINT_NAMES])
    mx = mjx.put_model(model)
    return KinematicModel(
        mx=mx,
        data0=mjx.make_data(mx),
        qpos_adr=np.asarray(model.jnt_qposadr[jnt_id]),
        jnt_id=jnt_id,
        site_id=model.site(prefix + robot.TCP_SITE).id,
        base_id=model.body(prefix + "fr3_link0").id,
        q_min=np.asarray(model.jnt_range[jnt_id, 0]),
        q_max=np.asarray(model.jnt_range[jnt_id, 1]),
    )


# ---------------------------------------------------------------------------------------- rotations

def matrix_to_rot6d(rot: jax.Array) -> jax.Array:
    """[..., 3, 3] rotation -> [..., 6] = (first column, second column), the action's r6."""
    rot = jnp.asarray(rot)
    if rot.shape[-2:] != (3, 3):
        raise ValueError(f"rot must have shape [..., 3, 3], got {rot.shape}")
    return jnp.concatenate([rot[..., :, 0], rot[..., :, 1]], axis=-1)


def rot6d_to_matrix(r6: jax.Array) -> jax.Array:
    """[..., 6] (two columns, any scale) -> [..., 3, 3] rotation by Gram-Schmidt."""
    r6 = jnp.asarray(r6)
    if r6.shape[-1] != 6:
        raise ValueError(f"r6 must have shape [..., 6], got {r6.shape}")
    a1, a2 = r6[..., :3], r6[..., 3:]
    b1 = a1 / jnp.maximum(jnp.linalg.norm(a1, axis=-1, keepdims=True), 1e-9)
    a2 = a2 - jnp.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / jnp.maximum(jnp.linalg.norm(a2, axis=-1, keepdims=True), 1e-9)
    b3 = jnp.cross(b1, b2)
    return jnp.stack([b1, b2, b3], axis=-1)


def quat_to_matrix(quat: jax.Array) -> jax.Array:
    """[..., 4] quaternion (w, x, y, z), any norm -> [..., 3, 3]."""
    q = quat / jnp.linalg.norm(quat, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _as_matrix(target_rot: jax.Array) -> jax.Array:
    target_rot = jnp.asarray(target_rot)
    if target_rot.shape == (3, 3):
        return target_rot
    if target_rot.shape == (4,):
        return quat_to_matrix(target_rot)
    raise ValueError(f"target_rot must be a (3, 3) rotation matrix or a (4,) wxyz quaternion, "
                     f"got shape {target_rot.shape} (batch with vmap)")


def rotation_error(rot_target: jax.Array, rot: jax.Array) -> jax.Array:
    """(3,) axis-angle vector w with exp([w]) rot = rot_target (both (3, 3), same frame)."""
    r = rot_target @ rot.T
    vee = 0.5 * jnp.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    cos = jnp.clip((jnp.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    sin = jnp.linalg.norm(vee)
    angle = jnp.arctan2(sin, cos)
    # Near angle = pi the vee part vanishes: take the axis from the symmetric part instead.
    sym_axis = jnp.sqrt(jnp.clip((jnp.diag(r) + 1.0) / 2.0, 0.0, 1.0))
    k = jnp.argmax(sym_axis)
    sym_axis = jnp.where(jnp.arange(3) == k, sym_axis, (r[k] + r[:, k]) / (4.0 * sym_axis[k] + 1e-12))
    sym_axis = sym_axis * jnp.where(vee @ sym_axis < 0, -1.0, 1.0)
    axis = jnp.where(sin > 1e-4, vee / jnp.maximum(sin, 1e-12), sym_axis / jnp.linalg.norm(sym_axis))
    small = sin < 1e-4
    return jnp.where(small & (cos > 0), vee, axis * angle)


# ------------------------------------------------------------------------------ kinematics + DLS

def tcp_pose_and_jacobian(model: KinematicModel, qpos7: jax.Array):
    """TCP pose and (6, 7) geometric Jacobian [linear; angular], all in the robot base frame.

    qpos7: (7,) arm joints. Returns pos (3,), rot (3, 3), jac (6, 7).
    """
    qpos = model.data0.qpos.at[model.qpos_adr].set(qpos7)
    d = mjx.kinematics(model.mx, model.data0.replace(qpos=qpos))
    base_rot, base_pos = d.xmat[model.base_id], d.xpos[model.base_id]
    p_world = d.site_xpos[model.site_id]
    axes, anchors = d.xaxis[model.jnt_id], d.xanchor[model.jnt_id]
    jac_world = jnp.concatenate([jnp.cross(axes, p_world - anchors).T, axes.T], axis=0)
    pos = base_rot.T @ (p_world - base_pos)
    rot = base_rot.T @ d.site_xmat[model.site_id]
    jac = jnp.concatenate([base_rot.T @ jac_world[:3], base_rot.T @ jac_world[3:]], axis=0)
    return pos, rot, jac


def tcp_pose(model: KinematicModel, qpos7: jax.Array):
    """(pos (3,), rot (3, 3)) of the TCP in the base frame for arm joints qpos7 (7,)."""
    pos, rot, _ = tcp_pose_and_jacobian(model, qpos7)
    return pos, rot


def _pose_error(model, qpos7, target_pos, target_rot):
    pos, rot, jac = tcp_pose_and_jacobian(model, qpos7)
    return target_pos - pos, rotation_error(target_rot, rot), jac


def _limit_step(dq: jax.Array, max_step) -> jax.Array:
    """Scales dq (7,) uniformly so that |dq_i| <= max_step_i."""
    max_step = jnp.broadcast_to(jnp.asarray(max_step, dq.dtype), dq.shape)
    scale = jnp.min(max_step / jnp.maximum(jnp.abs(dq), 1e-12))
    return dq * jnp.minimum(1.0, scale)


def _dls(jac_w, err, z, free, damping):
    """DLS step on the joints in `free` (7,) (others' columns zeroed), plus z projected on the null space."""
    jac_w = jac_w * free[None, :]
    jjt = jac_w @ jac_w.T
    eye6 = jnp.eye(6, dtype=jac_w.dtype)
    dq_task = jac_w.T @ jnp.linalg.solve(jjt + damping**2 * eye6, err)
    # Exact null-space projector (eigenvectors of J^T J with ~zero eigenvalue): projecting with the
    # damped pseudo-inverse would leak the home pull into the task (a steady pose error ~lambda^2), and
    # a regularised inverse is singular in float32 once frozen joints leave fewer than 6 free ones.
    evals, evecs = jnp.linalg.eigh(jac_w.T @ jac_w)
    null = (evecs * (evals < 1e-6)[None, :]) @ evecs.T
    return dq_task + null @ (z * free)


def _dls_step(model: KinematicModel, qpos7, target_pos, target_rot, config: IKConfig):
    """(7,) unclipped joint step, and the (3,) position / (3,) rotation errors at qpos7.

    Joints at a limit whose step would push past it are frozen and the step re-solved on the others,
    so the remaining joints take over that motion instead of the clamp discarding it.
    """
    err_p, err_r, jac = _pose_error(model, qpos7, target_pos, target_rot)
    w = config.rot_weight
    err = jnp.concatenate([err_p, w * err_r])
    jac_w = jac.at[3:].multiply(w)
    z = config.nullspace_gain * (jnp.asarray(robot.HOME_QPOS, qpos7.dtype) - qpos7)
    dq = _dls(jac_w, err, z, jnp.ones(7, qpos7.dtype), config.damping)
    margin = 1e-4
    blocked = (((qpos7 <= model.q_min + margin) & (dq < 0)) | ((qpos7 >= model.q_max - margin) & (dq > 0)))
    dq = _dls(jac_w, err, z, 1.0 - blocked.astype(qpos7.dtype), config.damping)
    return dq, err_p, err_r


def _converged(err_p, err_r, config: IKConfig):
    return (jnp.linalg.norm(err_p) < config.pos_tol) & (jnp.linalg.norm(err_r) < config.rot_tol)


def _apply_step(model: KinematicModel, qpos7, dq, config: IKConfig):
    return jnp.clip(qpos7 + _limit_step(dq, config.max_step), model.q_min, model.q_max)


def ik_step(model, qpos7, target_pos, target_rot, config: IKConfig = IKConfig()) -> jax.Array:
    """One DLS iteration: (7,) arm joints -> (7,) next joints, step-limited and clamped to limits.

    target_pos (3,) base frame; target_rot (3, 3) matrix or (4,) wxyz quaternion.
    """
    model = prepare(model)
    qpos7 = jnp.asarray(qpos7)
    if qpos7.shape != (7,):
        raise ValueError(f"qpos7 must have shape (7,), got {qpos7.shape} (batch with vmap)")
    target_pos = jnp.asarray(target_pos, qpos7.dtype)
    if target_pos.shape != (3,):
        raise ValueError(f"target_pos must have shape (3,), got {target_pos.shape}")
    dq, _, _ = _dls_step(model, qpos7, target_pos, _as_matrix(target_rot).astype(qpos7.dtype), config)
    return _apply_step(model, qpos7, dq, config)


def solve_ik(model, q0, target_pos, target_rot, iters: int = 100, config: IKConfig = IKConfig()):
    """Iterates `ik_step` from q0 (7,) until converged or `iters` steps (a lax.while_loop).

    Returns (q (7,), converged ()) with converged = position error < config.pos_tol and orientation
    error < config.rot_tol at q.
    """
    model = prepare(model)
    q0 = jnp.asarray(q0)
    target_rot = _as_matrix(target_rot).astype(q0.dtype)
    target_pos = jnp.asarray(target_pos, q0.dtype)

    # One kinematics pass per iteration: the step at q also tells whether q has converged.
    def cond(carry):
        i, _, done = carry
        return (i < iters) & ~done

    def body(carry):
        i, q, _ = carry
        dq, err_p, err_r = _dls_step(model, q, target_pos, target_rot, config)
        done = _converged(err_p, err_r, config)
        return i + 1, jnp.where(done, q, _apply_step(model, q, dq, config)), done

    _, q, _ = jax.lax.while_loop(cond, body, (jnp.asarray(0), q0, jnp.asarray(False)))
    err_p, err_r, _ = _pose_error(model, q, target_pos, target_rot)
    return q, _converged(err_p, err_r, config)


# -------------------------------------------------------------------------------------- controller

def action_to_pose(action: jax.Array):
    """(10,) action [pos (3), r6 (6), g] -> (pos (3,), rot (3, 3), opening ()) in m."""
    action = jnp.asarray(action)
    if action.shape != (10,):
        raise ValueError(f"action must have shape (10,) = pos 3 + rot6d 6 + gripper 1, got {action.shape}")
    g = jnp.clip(action[9], 0.0, 1.0)
    return action[:3], rot6d_to_matrix(action[3:9]), robot.GRIPPER_MAX_OPENING * (1.0 - g)


def controller_config(ctrl_dt: float, base: IKConfig = IKConfig()) -> IKConfig:
    """IKConfig whose per-iteration step is the joint-velocity limit over one control period."""
    return base._replace(max_step=tuple(float(v) for v in robot.QD_MAX * ctrl_dt))


def controller_ctrl(model, qpos7, action, ctrl_dt: float, iters: int = 2,
                    config: IKConfig | None = None) -> jax.Array:
    """(7,) current arm joints + (10,) action -> (8,) ctrl (7 joint targets in rad, opening in m).

    Runs `iters` DLS iterations from qpos7; the total joint motion over the call is capped at
    QD_MAX * ctrl_dt per joint (the joint-velocity limit) and the result clamped to the joint limits.
    Pass the previous ctrl[:7] as qpos7 for a smooth commanded trajectory, or the measured joints
    for feedback.
    """
    model = prepare(model)
    config = config or controller_config(ctrl_dt)
    qpos7 = jnp.asarray(qpos7)
    pos, rot, opening = action_to_pose(action)
    pos, rot = pos.astype(qpos7.dtype), rot.astype(qpos7.dtype)
    limit = jnp.asarray(config.max_step, qpos7.dtype)

    def body(_, q):
        dq, _, _ = _dls_step(model, q, pos, rot, config)
        # Cap the cumulative motion from qpos7, not each iteration, to honour the velocity limit.
        total = _limit_step(q + _limit_step(dq, limit) - qpos7, limit)
        return jnp.clip(qpos7 + total, model.q_min, model.q_max)

    q = jax.lax.fori_loop(0, iters, body, qpos7)
    return jnp.concatenate([q, opening[None].astype(q.dtype)])


class Controller:
    """Batched action -> ctrl mapper with the model closed over.

    `Controller(mj_model, ctrl_dt)(qpos7 [..., 7], action [..., 10]) -> ctrl [..., 8]` (jitted, any
    leading batch shape).
    """

    def __init__(self, model, ctrl_dt: float, iters: int = 2, config: IKConfig | None = None,
                 prefix: str = ""):
        self.model = model if isinstance(model, KinematicModel) else prepare(model, prefix)
        self.ctrl_dt = ctrl_dt
        self.iters = iters
        self.config = config or controller_config(ctrl_dt)
        single = lambda q, a: controller_ctrl(self.model, q, a, ctrl_dt, iters, self.config)
        self._batched = jax.jit(jax.vmap(single))

    def __call__(self, qpos7: jax.Array, action: jax.Array) -> jax.Array:
        qpos7, action = jnp.asarray(qpos7), jnp.asarray(action)
        if qpos7.shape[-1:] != (7,) or action.shape[-1:] != (10,) or qpos7.shape[:-1] != action.shape[:-1]:
            raise ValueError(f"qpos7 [..., 7] and action [..., 10] with the same batch shape expected, "
                             f"got {qpos7.shape} and {action.shape}")
        batch = qpos7.shape[:-1]
        ctrl = self._batched(qpos7.reshape(-1, 7), action.reshape(-1, 10))
        return ctrl.reshape(batch + (8,))
