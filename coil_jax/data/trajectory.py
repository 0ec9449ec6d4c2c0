"""Trajectory math for the scripted primitives: C1 piecewise-cubic Bezier curves through waypoints,
quaternion SLERP, and small quaternion helpers. Pure jax.numpy, batched over any leading axes.

Quaternions are MuJoCo's (w, x, y, z).

Bezier: a curve through points P_0..P_n (P_0 = start, then n <= W waypoints; unused slots padded) is n cubic
Bezier segments. Segment i spans the curve parameter s in [s_i, s_{i+1}], the knots s_i being the normalised
cumulative chord length (so the speed is roughly even). Its control points are
    B0 = P_i,  B1 = P_i + h_i m_i / 3,  B2 = P_{i+1} - h_i m_{i+1} / 3,  B3 = P_{i+1}
with h_i = s_{i+1} - s_i and tangents (dP/ds) m_i = (P_{i+1} - P_{i-1}) / (s_{i+1} - s_{i-1}) (non-uniform
Catmull-Rom) at interior points and m = 0 at both ends (start and stop at rest). The curve therefore passes
through every P_i and dP/ds is continuous at the knots (C1).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from coil_jax.control.ik import quat_to_matrix

_EPS = 1e-9


def bezier_through(points: jax.Array, num_valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Knots and control points of the C1 curve through `points[..., :num_valid]`.

    Args:
      points: [..., P, 3] P_0..P_{P-1}; entries at index >= num_valid are ignored.
      num_valid: [...] int, 2 <= num_valid <= P (start + at least one waypoint).
    Returns:
      knots [..., P] (0 = start, 1 at and after the last valid point), ctrl [..., P-1, 4, 3].
    """
    num_pts = points.shape[-2]
    idx = jnp.arange(num_pts)
    valid = idx < num_valid[..., None]                                     # [..., P]
    # Padding repeats the last valid point so padded segments have zero length.
    last = jnp.take_along_axis(points, (num_valid - 1)[..., None, None].astype(jnp.int32), axis=-2)
    pts = jnp.where(valid[..., None], points, last)
    chord = jnp.linalg.norm(pts[..., 1:, :] - pts[..., :-1, :], axis=-1)   # [..., P-1]
    cum = jnp.concatenate([jnp.zeros_like(chord[..., :1]), jnp.cumsum(chord, -1)], -1)
    knots = cum / jnp.maximum(cum[..., -1:], _EPS)
    # Interior tangents (Catmull-Rom on the knots); zero at the first and the last valid point.
    prev_p, next_p = pts[..., :-2, :], pts[..., 2:, :]
    ds = (knots[..., 2:] - knots[..., :-2])[..., None]
    m_inner = (next_p - prev_p) / jnp.maximum(ds, _EPS)
    zero = jnp.zeros_like(pts[..., :1, :])
    tangents = jnp.concatenate([zero, m_inner, zero], -2)
    interior = (idx > 0) & (idx < (num_valid - 1)[..., None])
    tangents = jnp.where(interior[..., None], tangents, 0.0)
    h = (knots[..., 1:] - knots[..., :-1])[..., None]                     # [..., P-1, 1]
    b0, b3 = pts[..., :-1, :], pts[..., 1:, :]
    b1 = b0 + h * tangents[..., :-1, :] / 3.0
    b2 = b3 - h * tangents[..., 1:, :] / 3.0
    return knots, jnp.stack([b0, b1, b2, b3], -2)


def _segment(knots: jax.Array, s: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Segment index i with s in [s_i, s_{i+1}), local parameter u in [0, 1] and h_i. knots [..., P], s [...]."""
    s = jnp.clip(s, 0.0, 1.0)
    num_seg = knots.shape[-1] - 1
    # The last segment with knot <= s and positive length (padded segments have h = 0).
    h_all = knots[..., 1:] - knots[..., :-1]
    ok = (knots[..., :-1] <= s[..., None]) & (h_all > _EPS)
    i = jnp.max(jnp.where(ok, jnp.arange(num_seg), 0), axis=-1)
    k0 = jnp.take_along_axis(knots, i[..., None], -1)[..., 0]
    h = jnp.take_along_axis(h_all, i[..., None], -1)[..., 0]
    u = jnp.clip((s - k0) / jnp.maximum(h, _EPS), 0.0, 1.0)
    return i, u, h


def bezier_eval(knots: jax.Array, ctrl: jax.Array, s: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Position and dP/ds at curve parameter s. knots [..., P], ctrl [..., P-1, 4, 3], s [...] -> [..., 3] x2."""
    i, u, h = _segment(knots, s)
    c = jnp.take_along_axis(ctrl, i[..., None, None, None], -3)[..., 0, :, :]   # [..., 4, 3]
    u = u[..., None]
    w = jnp.concatenate([(1 - u) ** 3, 3 * u * (1 - u) ** 2, 3 * u ** 2 * (1 - u), u ** 3], -1)
    pos = jnp.einsum("...k,...kd->...d", w, c)
    dw = jnp.concatenate([-3 * (1 - u) ** 2, 3 * (1 - u) ** 2 - 6 * u * (1 - u), 6 * u * (1 - u) - 3 * u ** 2,
                          3 * u ** 2], -1)
    vel = jnp.einsum("...k,...kd->...d", dw, c) / jnp.maximum(h, _EPS)[..., None]
    return pos, vel


def min_jerk(t: jax.Array) -> jax.Array:
    """Minimum-jerk time scaling 10t^3 - 15t^4 + 6t^5 on [0, 1] (zero velocity and acceleration at ends)."""
    t = jnp.clip(t, 0.0, 1.0)
    return t ** 3 * (10.0 - 15.0 * t + 6.0 * t ** 2)


# ---------------------------------------------------------------------------------------------- quaternions

def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product a * b, [..., 4] wxyz."""
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack([aw * bw - ax * bx - ay * by - az * bz,
                      aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx,
                      aw * bz + ax * by - ay * bx + az * bw], -1)


def quat_conj(q: jax.Array) -> jax.Array:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def quat_normalize(q: jax.Array) -> jax.Array:
    return q / jnp.maximum(jnp.linalg.norm(q, axis=-1, keepdims=True), _EPS)


def axis_angle_to_quat(axis_angle: jax.Array) -> jax.Array:
    """Rotation vector [..., 3] (axis * angle, rad) -> quaternion [..., 4]."""
    angle = jnp.linalg.norm(axis_angle, axis=-1, keepdims=True)
    axis = axis_angle / jnp.maximum(angle, _EPS)
    return jnp.concatenate([jnp.cos(angle / 2), axis * jnp.sin(angle / 2)], -1)


# [..., 4] wxyz -> [..., 3, 3]: the controller's (one implementation for the JAX side)
quat_to_mat = quat_to_matrix


def mat_to_quat(r: jax.Array) -> jax.Array:
    """[..., 3, 3] rotation matrix -> [..., 4] wxyz with w >= 0 (branch-free Shepperd's method)."""
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    tr = m00 + m11 + m22
    cands = jnp.stack([
        jnp.stack([1 + tr, r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1),
        jnp.stack([r[..., 2, 1] - r[..., 1, 2], 1 + m00 - m11 - m22, r[..., 0, 1] + r[..., 1, 0],
                   r[..., 0, 2] + r[..., 2, 0]], -1),
        jnp.stack([r[..., 0, 2] - r[..., 2, 0], r[..., 0, 1] + r[..., 1, 0], 1 - m00 + m11 - m22,
                   r[..., 1, 2] + r[..., 2, 1]], -1),
        jnp.stack([r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1],
                   1 - m00 - m11 + m22], -1)], -2)                                  # [..., 4, 4]
    # Pick the candidate with the largest diagonal term (numerically stable branch).
    diag = jnp.stack([tr, m00, m11, m22], -1)
    k = jnp.argmax(diag, -1)
    q = jnp.take_along_axis(cands, k[..., None, None], -2)[..., 0, :]
    q = quat_normalize(q)
    return q * jnp.where(q[..., :1] < 0, -1.0, 1.0)


def slerp(q0: jax.Array, q1: jax.Array, t: jax.Array) -> jax.Array:
    """Spherical linear interpolation along the shorter arc. q0, q1 [..., 4], t [...] -> [..., 4] unit."""
    q0, q1 = quat_normalize(q0), quat_normalize(q1)
    dot = jnp.sum(q0 * q1, -1)
    q1 = jnp.where(dot[..., None] < 0, -q1, q1)          # q and -q are the same rotation: take the short arc
    dot = jnp.abs(dot)
    t = t[..., None]
    theta = jnp.arccos(jnp.clip(dot, -1.0, 1.0))[..., None]
    sin = jnp.sin(theta)
    near = sin < 1e-4                                     # nearly equal: sin(t theta)/sin(theta) -> t
    safe = jnp.where(near, 1.0, sin)
    w0 = jnp.where(near, 1.0 - t, jnp.sin((1.0 - t) * theta) / safe)
    w1 = jnp.where(near, t, jnp.sin(t * theta) / safe)
    return quat_normalize(w0 * q0 + w1 * q1)


def piecewise_slerp(quats: jax.Array, knots: jax.Array, s: jax.Array) -> jax.Array:
    """Orientation at s: SLERP between successive keyframe quaternions on the Bezier knots.

    quats [..., P, 4] (keyframe i at knot s_i), knots [..., P], s [...] -> [..., 4].
    """
    i, u, _ = _segment(knots, s)
    qa = jnp.take_along_axis(quats, i[..., None, None], -2)[..., 0, :]
    qb = jnp.take_along_axis(quats, (i + 1)[..., None, None], -2)[..., 0, :]
    return slerp(qa, qb, u)


def rotate(q: jax.Array, v: jax.Array) -> jax.Array:
    """Rotate vectors v [..., 3] by quaternions q [..., 4]."""
    return jnp.einsum("...ij,...j->...i", quat_to_mat(q), v)


def quat_to_axis_angle(q: jax.Array) -> jax.Array:
    """Quaternion [..., 4] -> rotation vector [..., 3] (angle in [0, pi], shorter rotation)."""
    q = quat_normalize(q)
    q = jnp.where(q[..., :1] < 0, -q, q)
    s = jnp.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * jnp.arctan2(s, q[..., :1])
    # angle / sin(angle / 2) -> 2 as s -> 0
    scale = jnp.where(s > 1e-7, angle / jnp.maximum(s, 1e-12), 2.0)
    return q[..., 1:] * scale
