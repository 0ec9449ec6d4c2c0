"""Point clouds as the policy sees them: depth by ray casting (mujoco.mjx.ray), back-projected into the
robot base frame, cropped to the workspace and sampled to a fixed N points with a validity mask.

Camera convention (OpenCV, as franka_scene.cameras): camera frame x right, y down, z forward (optical
axis); pixel (u, v) has its centre at (u + 0.5, v + 0.5); `T_base_cam` [4, 4] maps camera-frame points to
the base frame. Depth is the z coordinate in the camera frame (not the ray length).

All functions here are for ONE env; the collector vmaps them over the env batch (the mjx.Model may carry
a batch axis on its randomised fields, so vmap with the env's model in_axes).
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx


def pixel_dirs(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Camera-frame ray directions with z = 1 for every pixel, row-major (v, u). -> [H*W, 3] float32.

    With z = 1, the ray parameter of a hit equals its depth.
    """
    K = np.asarray(K, np.float64)
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], -1).reshape(-1, 3).astype(np.float32)


def base_pose(d: mjx.Data, base_body: int) -> tuple[jax.Array, jax.Array]:
    """World position [3] and rotation [3, 3] of the robot base body."""
    return d.xpos[base_body], d.xmat[base_body]


def cast_rays(m: mjx.Model, d: mjx.Data, origin_w: jax.Array, dirs_w: jax.Array,
              geomgroup: Sequence[int] = ()) -> tuple[jax.Array, jax.Array]:
    """Ray parameter t (hit = origin + t * dir; -1 = no hit) and geom id for a bundle of rays.

    origin_w [3], dirs_w [R, 3] (need not be unit) -> t [R], geom [R].
    """
    return jax.vmap(lambda v: mjx.ray(m, d, origin_w, v, geomgroup=tuple(geomgroup)))(dirs_w)


def camera_world(T_base_cam: jax.Array, base_pos_w: jax.Array, base_rot_w: jax.Array
                 ) -> tuple[jax.Array, jax.Array]:
    """Camera centre [3] and rotation cam->world [3, 3] from T_base_cam [4, 4] and the base pose."""
    rot = base_rot_w @ T_base_cam[:3, :3]
    pos = base_pos_w + base_rot_w @ T_base_cam[:3, 3]
    return pos, rot


def depth_images(m: mjx.Model, d: mjx.Data, T_base_cam: jax.Array, dirs_cam: jax.Array, base_body: int,
                 geomgroup: Sequence[int] = ()) -> tuple[jax.Array, jax.Array]:
    """Ray-cast depth of every pixel of every camera.

    T_base_cam [C, 4, 4], dirs_cam [P, 3] (z = 1, from `pixel_dirs`) -> depth [C, P] (m, camera z; inf where
    nothing is hit), geom id [C, P] (-1 where nothing is hit).
    """
    bpos, brot = base_pose(d, base_body)

    def one(T):
        pos, rot = camera_world(T, bpos, brot)
        t, g = cast_rays(m, d, pos, dirs_cam @ rot.T, geomgroup)
        return jnp.where(t < 0, jnp.inf, t), g

    return jax.vmap(one)(T_base_cam)


def backproject(depth: jax.Array, dirs_cam: jax.Array, T_base_cam: jax.Array) -> jax.Array:
    """Pixels to base-frame points. depth [C, P], dirs_cam [P, 3], T_base_cam [C, 4, 4] -> [C, P, 3].

    Pixels without a hit (inf depth) give non-finite points; mask them with `jnp.isfinite(depth)`.
    """
    p_cam = dirs_cam[None] * depth[..., None]
    return jnp.einsum("cij,cpj->cpi", T_base_cam[:, :3, :3], p_cam) + T_base_cam[:, None, :3, 3]


def crop_mask(points: jax.Array, bounds: jax.Array) -> jax.Array:
    """Inside the workspace box. points [..., 3], bounds [2, 3] (min, max; base frame) -> [...] bool."""
    finite = jnp.all(jnp.isfinite(points), -1)
    safe = jnp.where(finite[..., None], points, 0.0)
    return finite & jnp.all((safe >= bounds[0]) & (safe <= bounds[1]), -1)


def sample_points(points: jax.Array, valid: jax.Array, num: int, key: jax.Array
                  ) -> tuple[jax.Array, jax.Array]:
    """Uniform random subset of the valid points, without replacement, padded with zeros.

    points [Q, 3], valid [Q], num N -> points [N, 3] (zeros where masked), mask [N].
    The N largest of uniform scores among valid points = a uniform subset; invalid points score -1.
    """
    if num > points.shape[0]:
        raise ValueError(f"coil_jax/data/pointcloud.py: num_points={num} exceeds the {points.shape[0]} pixels "
                         "of the cameras; raise the camera resolution or lower num_points")
    score = jnp.where(valid, jax.random.uniform(key, valid.shape), -1.0)
    _, idx = jax.lax.top_k(score, num)
    mask = valid[idx]
    pts = jnp.where(mask[:, None], points[idx], 0.0)
    return pts, mask


def point_cloud(m: mjx.Model, d: mjx.Data, key: jax.Array, *, T_base_cam: jax.Array, dirs_cam: jax.Array,
                base_body: int, bounds: jax.Array, num_points: int, geomgroup: Sequence[int] = ()
                ) -> tuple[jax.Array, jax.Array]:
    """The fused, cropped, sampled point cloud of all cameras for one env -> points [N, 3] base, mask [N]."""
    depth, _ = depth_images(m, d, T_base_cam, dirs_cam, base_body, geomgroup)
    pts = backproject(depth, dirs_cam, T_base_cam).reshape(-1, 3)
    valid = crop_mask(pts, bounds)
    return sample_points(pts, valid, num_points, key)
