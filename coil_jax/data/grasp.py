"""Grasp planning from an object's geometry (one env; vmap over the batch).

The asset library annotates every object and tool with a grasp region (franka_scene.assets.GraspRegion,
body frame): a segment `center +- half_length * axis` along which the fingers may close along `close_dir`,
the object being `width` wide there (antipodal: the two pad contacts face each other across the object,
and `width` fits the stroke). We sample a point on that segment, close the fingers along the world image of
`close_dir`, and approach along the direction orthogonal to it that is closest to straight down (the
least obstructed side on a table or inside an open container). The TCP frame (franka_scene.robot) has z =
approach direction and y = finger closing direction.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from coil_jax.data import trajectory as tr

PAD_HALF_LENGTH = 0.019   # m, franka_scene.robot.PAD_HALF[2]: the pads reach this far past the TCP
TABLE_CLEARANCE = 0.002   # m between the pad tips and the table at the grasp (target; tracking adds ~5 mm)


def frame_from_axes(z: jax.Array, y: jax.Array) -> jax.Array:
    """Rotation [3, 3] with columns (x, y, z), z given, y orthogonalised against z. z, y [3]."""
    z = z / jnp.linalg.norm(z)
    y = y - jnp.dot(y, z) * z
    y = y / jnp.maximum(jnp.linalg.norm(y), 1e-9)
    return jnp.stack([jnp.cross(y, z), y, z], -1)


def plan_grasp(key: jax.Array, obj_pos: jax.Array, obj_rot: jax.Array, center: jax.Array, axis: jax.Array,
               half_length: jax.Array, close_dir: jax.Array, width: jax.Array, home_rot: jax.Array, *,
               table_z: float, stroke: float, slide_frac: float = 0.6, pregrasp_dist: float = 0.1
               ) -> dict:
    """A top-biased antipodal grasp of one object.

    obj_pos [3], obj_rot [3, 3] (world pose of the slot body); center, axis, close_dir [3], half_length,
    width [] (body-frame grasp region); home_rot [3, 3] (TCP orientation at home: of the two mirror
    grasps we take the one with the smaller wrist yaw change).
    Returns dict: pos [3], quat [4] (TCP at the grasp), pre_pos [3] (pregrasp_dist back along the approach),
    approach [3] (unit), ok [] bool (width fits the stroke and the approach points downwards).
    """
    s = jax.random.uniform(key, (), minval=-slide_frac, maxval=slide_frac)
    c_w = obj_pos + obj_rot @ (center + s * half_length * axis)
    n_w = obj_rot @ close_dir
    n_w = n_w / jnp.maximum(jnp.linalg.norm(n_w), 1e-9)
    down = jnp.array([0.0, 0.0, -1.0])
    a = down - jnp.dot(down, n_w) * n_w
    # Closing direction vertical (object lying so): no downward approach exists; approach along the
    # grasp axis' horizontal normal instead and flag the grasp as not ok.
    a_norm = jnp.linalg.norm(a)
    ok_dir = a_norm > 0.5                                          # approach within 60 deg of vertical
    fallback = jnp.cross(n_w, obj_rot @ axis)
    a = jnp.where(a_norm > 1e-3, a / jnp.maximum(a_norm, 1e-9), fallback / jnp.maximum(jnp.linalg.norm(fallback), 1e-9))
    y = jnp.where(jnp.dot(n_w, home_rot[:, 1]) < 0, -n_w, n_w)
    rot = frame_from_axes(a, y)
    # Keep the pad tips above the table: TCP height >= pad half length along the approach + clearance.
    min_z = table_z + PAD_HALF_LENGTH * jnp.abs(a[2]) + TABLE_CLEARANCE
    pos = c_w.at[2].set(jnp.maximum(c_w[2], min_z))
    ok = ok_dir & (width > 0) & (width < stroke - 0.005)
    return {"pos": pos, "quat": tr.mat_to_quat(rot), "pre_pos": pos - pregrasp_dist * a, "approach": a,
            "ok": ok}
