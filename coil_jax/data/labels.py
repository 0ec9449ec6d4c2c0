"""Hindsight correspondence labels: keypoints sampled on object surfaces at the start of an episode, their
ground-truth tracks (world pose of the slot body composed with the body-frame surface point) and
per-camera visibility (projects inside the image and is not occluded along the camera ray).

All functions are for ONE env (vmap over the batch). Slots are indexed 0..S-1 as in
franka_scene.scene.SceneParams (objects first, then containers); `slot_body [S]` maps them to body ids.
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
from mujoco import mjx

from coil_jax.data import pointcloud


def sample_keypoints(key: jax.Array, active: jax.Array, focus: jax.Array, num: int, num_surface: int,
                     focus_frac: float = 0.5) -> tuple[jax.Array, jax.Array]:
    """Which surface points become the episode's M keypoints.

    active [S] bool (slots present in the scene), focus [S] bool (the manipulated object, and the tool in
    tool use), num = M, num_surface = P points per slot.
    -> slot [M] int32, point index into the slot's P surface points [M] int32.

    The first round(focus_frac * M) keypoints lie on focus slots (uniform over them), the rest on any active
    slot (static ones included), so every episode labels both the moved object and its surroundings.
    """
    k_slot_f, k_slot_o, k_pt = jax.random.split(key, 3)
    n_focus = int(round(focus_frac * num))
    focus = focus & active
    focus = jnp.where(jnp.any(focus), focus, active)
    logits_f = jnp.where(focus, 0.0, -jnp.inf)
    logits_o = jnp.where(active, 0.0, -jnp.inf)
    slot_f = jax.random.categorical(k_slot_f, logits_f, shape=(n_focus,))
    slot_o = jax.random.categorical(k_slot_o, logits_o, shape=(num - n_focus,))
    slot = jnp.concatenate([slot_f, slot_o]).astype(jnp.int32)
    idx = jax.random.randint(k_pt, (num,), 0, num_surface).astype(jnp.int32)
    return slot, idx


def track(xpos: jax.Array, xmat: jax.Array, slot_body: jax.Array, slot: jax.Array, local: jax.Array,
          base_pos: jax.Array, base_rot: jax.Array) -> jax.Array:
    """Keypoints in the base frame: R_base^T (x_body + R_body p_local - x_base).

    xpos [nbody, 3], xmat [nbody, 3, 3] (mjx.Data), slot_body [S], slot [M], local [M, 3] body-frame points
    -> [M, 3].
    """
    body = slot_body[slot]
    p_w = xpos[body] + jnp.einsum("mij,mj->mi", xmat[body], local)
    return (p_w - base_pos) @ base_rot


def project(points_base: jax.Array, K: jax.Array, T_base_cam: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Pixel coordinates (u, v) [C, M, 2] and camera depth [C, M] of base-frame points [M, 3].

    K [C, 3, 3], T_base_cam [C, 4, 4].
    """
    R, t = T_base_cam[:, :3, :3], T_base_cam[:, :3, 3]
    p_cam = jnp.einsum("cji,cmj->cmi", R, points_base[None] - t[:, None])   # R^T (p - t)
    z = p_cam[..., 2]
    safe_z = jnp.where(jnp.abs(z) < 1e-9, 1e-9, z)
    u = K[:, None, 0, 0] * p_cam[..., 0] / safe_z + K[:, None, 0, 2]
    v = K[:, None, 1, 1] * p_cam[..., 1] / safe_z + K[:, None, 1, 2]
    return jnp.stack([u, v], -1), z


def visibility(m: mjx.Model, d: mjx.Data, points_base: jax.Array, *, K: jax.Array, T_base_cam: jax.Array,
               width: int, height: int, base_body: int,
               geomgroup: Sequence[int] = pointcloud.RAY_GEOMGROUP, tol: float = 0.01,
               near: float = 0.05) -> jax.Array:
    """Per camera: inside the image and not occluded. points_base [M, 3] -> [M, C] bool.

    Occlusion: one ray from the camera centre towards each keypoint; the keypoint is visible when the first
    hit lies no more than `tol` (m) before it (the keypoint sits on a surface, so its own surface is hit at
    ~its distance; a surface facing away or another object in front is hit earlier).
    """
    uv, z = project(points_base, K, T_base_cam)
    inside = (z > near) & (uv[..., 0] >= 0) & (uv[..., 0] < width) & (uv[..., 1] >= 0) & (uv[..., 1] < height)
    bpos, brot = pointcloud.base_pose(d, base_body)
    p_w = bpos + points_base @ brot.T

    def one(T):
        cam_pos, _ = pointcloud.camera_world(T, bpos, brot)
        vec = p_w - cam_pos                                      # t = 1 at the keypoint
        t, _ = pointcloud.cast_rays(m, d, cam_pos, vec, geomgroup)
        dist = jnp.linalg.norm(vec, axis=-1)
        return (t < 0) | (t * dist >= dist - tol)

    unoccluded = jax.vmap(one)(T_base_cam)                        # [C, M]
    return (inside & unoccluded).T
