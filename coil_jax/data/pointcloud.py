"""Point clouds as the policy sees them: depth by ray casting (mujoco.mjx.ray), back-projected into the
robot base frame, cropped to the workspace and sampled to a fixed N points with a validity mask.

Camera convention (OpenCV, as franka_scene.cameras): camera frame x right, y down, z forward (optical
axis); pixel (u, v) has its centre at (u + 0.5, v + 0.5); `T_base_cam` [4, 4] maps camera-frame points to
the base frame. Depth is the z coordinate in the camera frame (not the ray length).

Region of interest (`Rig.roi_geoms`). A real camera sees the scene at 1280 x 720 and the policy gets N
points sampled uniformly from the valid (cropped) pixels of both cameras. One ray per pixel of a small
image wastes most rays on the table, which the crop drops: at 96 x 54 only ~2% of the rays hit something
inside the workspace, so a 1024-point cloud was mostly padding. With an ROI, each camera casts its W x H
rays (or `roi_rays`) only into the cells of a coarse image grid (`Rig.roi_cells`; by default one cell per
ROI_CELL_PIXELS x ROI_CELL_PIXELS pixels) that may see a point inside the crop box - the cells overlapped
by the projection of each non-plane geom's box clipped to the crop - at random points of those cells, and
the sampler weighs each hit by the pixel area its ray stands for. No valid pixel lies outside the marked
cells, so the result is a uniform sample of the valid pixels of both cameras, as from a denser camera, at
the same ray count. Finer cells fit the objects' outlines more tightly, so more rays land inside the crop:
at 96 x 54 over 32 settled collection scenes, a median 22% of the rays gave valid points with 16 x 9 cells
and 41% with 48 x 27 (2 x 2 pixel) cells, which lets a rig cast fewer rays (`roi_rays`) for the same N.

All functions here are for ONE env; the collector vmaps them over the env batch (the mjx.Model may carry
a batch axis on its randomised fields, so vmap with the env's model in_axes).
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

# ROI corners closer than this to a camera's image plane (or behind it) make that camera cast over its
# whole image: a perspective projection of such a corner is unbounded.
ROI_NEAR = 0.02  # m
ROI_CELL_PIXELS = 2  # default ROI cell size (pixels a side): the grid is ceil(W / 2) x ceil(H / 2) cells


# Geom groups the rays see (mjx.ray's mask): all but group 2, MuJoCo's group of visual-only geoms (Menagerie's
# arm meshes, franka_scene.robot.VISUAL_GROUP): mjx.ray tests a mesh triangle by triangle, so its thousands of
# faces would cost more than the whole scene; the collision geometry (capsules, boxes) stands in for them.
RAY_GEOMGROUP = (1, 1, 0, 1, 1, 1)


@dataclasses.dataclass(frozen=True)
class Rig:
    """The cameras, the crop and the sampling of a point cloud (static: numpy, closed over by jit).

    K [C, 3, 3], T_base_cam [C, 4, 4] (OpenCV camera -> base frame), width x height: pixels of each camera;
    bounds [2, 3] crop box (base frame); roi_geoms [G] geom ids that can be inside the crop (None: cast one
    ray per pixel of the whole image); geomgroup: as mjx.ray (default RAY_GEOMGROUP); roi_rays: rays each camera
    casts into its ROI (None: width * height).
    """
    K: np.ndarray
    T_base_cam: np.ndarray
    width: int
    height: int
    bounds: np.ndarray
    num_points: int
    base_body: int
    roi_geoms: np.ndarray | None = None
    geomgroup: tuple = RAY_GEOMGROUP
    roi_rays: int | None = None
    roi_cells: tuple = (1, 1)  # (nx, ny) image cells per camera that the ROI marks (make_rig sets them)

    @property
    def rays_per_camera(self) -> int:
        return self.width * self.height if self.roi_rays is None else self.roi_rays

    @property
    def num_rays(self) -> int:
        return self.K.shape[0] * self.rays_per_camera


def make_rig(mj_model: mujoco.MjModel, cams: Sequence, *, crop_low, crop_high, num_points: int, base_body: int,
             roi: bool = True, geomgroup: Sequence[int] = RAY_GEOMGROUP, roi_rays: int | None = None,
             roi_cells: Sequence[int] | None = None) -> Rig:
    """A Rig from franka_scene.cameras.Camera objects (all of one size). roi: see the module docstring.

    Every non-plane geom the rays can hit defines the ROI (planes are unbounded; the table's plane and
    top face lie below the crop anyway). roi_rays: rays per camera into the ROI (None: one per pixel's
    worth, width * height); the ROI's rays land at random points of its cells, so their number is free of
    the resolution, which sets only the intrinsics. roi_cells: (nx, ny) grid of the ROI per camera (None:
    cells of ROI_CELL_PIXELS x ROI_CELL_PIXELS pixels). Raises ValueError if num_points exceeds the rays cast.
    """
    sizes = {(c.width, c.height) for c in cams}
    if len(sizes) != 1:
        raise ValueError(f"make_rig: all cameras must have one size, got {sorted(sizes)}")
    (width, height), = sizes
    bounds = np.asarray([crop_low, crop_high], np.float32)
    if bounds.shape != (2, 3) or np.any(bounds[0] >= bounds[1]):
        raise ValueError(f"crop_low/crop_high must be 3-vectors with low < high, got {bounds.tolist()}")
    roi_geoms = None
    if roi:
        keep = mj_model.geom_type != mujoco.mjtGeom.mjGEOM_PLANE
        if len(geomgroup):
            keep &= np.isin(mj_model.geom_group, np.flatnonzero(np.asarray(geomgroup)))
        roi_geoms = np.flatnonzero(keep).astype(np.int32)
    if roi_rays is not None and (not roi or int(roi_rays) < 1):
        raise ValueError(f"roi_rays={roi_rays}: expected a positive ray count per camera, with roi=True "
                         "(without an ROI every pixel casts one ray)")
    if roi_cells is None:
        roi_cells = (-(-int(width) // ROI_CELL_PIXELS), -(-int(height) // ROI_CELL_PIXELS))
    roi_cells = tuple(int(n) for n in roi_cells)
    if len(roi_cells) != 2 or min(roi_cells) < 1 or roi_cells[0] > width or roi_cells[1] > height:
        raise ValueError(f"roi_cells={roi_cells}: expected (nx, ny) with 1 <= nx <= width={width} and "
                         f"1 <= ny <= height={height}")
    rig = Rig(K=np.stack([c.K for c in cams]).astype(np.float32),
              T_base_cam=np.stack([c.T_base_cam for c in cams]).astype(np.float32), width=int(width),
              height=int(height), bounds=bounds, num_points=int(num_points), base_body=int(base_body),
              roi_geoms=roi_geoms, geomgroup=tuple(geomgroup), roi_rays=None if roi_rays is None else int(roi_rays),
              roi_cells=roi_cells)
    if num_points > rig.num_rays:
        raise ValueError(f"num_points={num_points} exceeds the {rig.num_rays} rays of {len(cams)} cameras "
                         f"({rig.rays_per_camera} each); raise the camera resolution or roi_rays, or lower num_points")
    return rig


def roi_options(roi_cells=(), roi_rays=0) -> dict:
    """make_rig's roi_cells / roi_rays from config values, where () and 0 mean the defaults (configs hold no
    None: ml_collections could not type a command-line override of it)."""
    return {"roi_cells": tuple(roi_cells) if len(roi_cells) else None, "roi_rays": int(roi_rays) or None}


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
              geomgroup: Sequence[int] = RAY_GEOMGROUP) -> tuple[jax.Array, jax.Array]:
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
                 geomgroup: Sequence[int] = RAY_GEOMGROUP) -> tuple[jax.Array, jax.Array]:
    """Ray-cast depth of every ray of every camera.

    T_base_cam [C, 4, 4], dirs_cam [P, 3] (shared) or [C, P, 3] (per camera), with z = 1 (`pixel_dirs`,
    `cell_rays`) -> depth [C, P] (m, camera z; inf where nothing is hit), geom id [C, P] (-1: no hit).
    """
    bpos, brot = base_pose(d, base_body)
    dirs_cam = jnp.broadcast_to(dirs_cam, (T_base_cam.shape[0],) + dirs_cam.shape[-2:])

    def one(T, dirs):
        pos, rot = camera_world(T, bpos, brot)
        t, g = cast_rays(m, d, pos, dirs @ rot.T, geomgroup)
        return jnp.where(t < 0, jnp.inf, t), g

    return jax.vmap(one)(T_base_cam, dirs_cam)


def backproject(depth: jax.Array, dirs_cam: jax.Array, T_base_cam: jax.Array) -> jax.Array:
    """Rays to base-frame points. depth [C, P], dirs_cam [P, 3] or [C, P, 3], T_base_cam [C, 4, 4] -> [C, P, 3].

    Rays without a hit (inf depth) give non-finite points; mask them with `jnp.isfinite(depth)`.
    """
    p_cam = dirs_cam * depth[..., None]
    return jnp.einsum("cij,cpj->cpi", T_base_cam[:, :3, :3], p_cam) + T_base_cam[:, None, :3, 3]


def crop_mask(points: jax.Array, bounds: jax.Array) -> jax.Array:
    """Inside the workspace box. points [..., 3], bounds [2, 3] (min, max; base frame) -> [...] bool."""
    finite = jnp.all(jnp.isfinite(points), -1)
    safe = jnp.where(finite[..., None], points, 0.0)
    return finite & jnp.all((safe >= bounds[0]) & (safe <= bounds[1]), -1)


_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.float32)  # [8, 3]


def _project_rects(corners: jax.Array, K: jax.Array, T: jax.Array, width: int, height: int) -> jax.Array:
    """Image rectangles (u0, v0, u1, v1) of point sets: corners [G, 8, 3] base frame -> [G, 4], clipped to
    the image; a set with a point within ROI_NEAR of the image plane or behind it gets the whole image."""
    p = jnp.einsum("gki,ij->gkj", corners - T[:3, 3], T[:3, :3])      # base -> camera: R^T (p - t)
    z = p[..., 2]
    zs = jnp.maximum(z, ROI_NEAR)
    u = K[0, 0] * p[..., 0] / zs + K[0, 2]
    v = K[1, 1] * p[..., 1] / zs + K[1, 2]
    rect = jnp.stack([u.min(-1), v.min(-1), u.max(-1), v.max(-1)], -1)
    full = jnp.array([0.0, 0.0, width, height], jnp.float32)
    rect = jnp.where(jnp.any(z < ROI_NEAR, -1)[:, None], full, rect)
    return jnp.clip(rect, 0.0, jnp.array([width, height, width, height], jnp.float32))


def roi_cells(m: mjx.Model, d: mjx.Data, rig: Rig) -> jax.Array:
    """Per camera, the image cells (rig.roi_cells grid) that may hold a point inside the crop -> [C, ny, nx] bool.

    A geom's part inside the crop lies in two boxes: its own box (geom_aabb in the geom frame) and the
    base-frame box around it clipped to the crop; its image rectangle is the intersection of the two boxes'
    projected rectangles. A cell is marked if a rectangle overlaps it; a camera with no marked cell gets
    every cell.
    """
    nx, ny = rig.roi_cells
    W, H = rig.width, rig.height
    g = rig.roi_geoms
    bpos, brot = base_pose(d, rig.base_body)
    R = jnp.einsum("ji,gjk->gik", brot, d.geom_xmat[g])                 # geom -> base
    aabb = m.geom_aabb[g]
    pos = (d.geom_xpos[g] - bpos) @ brot
    local = aabb[:, None, :3] + (2.0 * _CORNERS - 1.0) * aabb[:, None, 3:]  # [G, 8, 3] own box, geom frame
    own = pos[:, None] + jnp.einsum("gij,gkj->gki", R, local)
    centre = pos + jnp.einsum("gij,gj->gi", R, aabb[:, :3])
    half = jnp.einsum("gij,gj->gi", jnp.abs(R), aabb[:, 3:])              # |R| h: the rotated box's extent
    bounds = jnp.asarray(rig.bounds)
    lo = jnp.maximum(centre - half, bounds[0])
    hi = jnp.minimum(centre + half, bounds[1])
    inside = jnp.all(lo <= hi, -1)                                        # [G]
    clipped = lo[:, None] + _CORNERS * (hi - lo)[:, None]
    u_edges = jnp.linspace(0.0, W, nx + 1)
    v_edges = jnp.linspace(0.0, H, ny + 1)

    def one(K, T):
        ra, ro = _project_rects(clipped, K, T, W, H), _project_rects(own, K, T, W, H)
        r = jnp.concatenate([jnp.maximum(ra[:, :2], ro[:, :2]), jnp.minimum(ra[:, 2:], ro[:, 2:])], -1)
        live = inside & (r[:, 2] > r[:, 0]) & (r[:, 3] > r[:, 1])
        over_u = (r[:, None, 0] < u_edges[None, 1:]) & (r[:, None, 2] > u_edges[None, :-1])  # [G, nx]
        over_v = (r[:, None, 1] < v_edges[None, 1:]) & (r[:, None, 3] > v_edges[None, :-1])  # [G, ny]
        # any over geoms of (over_v x over_u), as a [ny, G] @ [G, nx] product: no [G, ny, nx] intermediate
        cells = jnp.einsum("gy,gx->yx", (live[:, None] & over_v).astype(jnp.float32),
                           over_u.astype(jnp.float32)) > 0
        return jnp.where(jnp.any(cells), cells, True)

    return jax.vmap(one)(jnp.asarray(rig.K), jnp.asarray(rig.T_base_cam))


def cell_rays(cells: jax.Array, K: jax.Array, width: int, height: int, key: jax.Array, num_rays: int | None = None
              ) -> tuple[jax.Array, jax.Array]:
    """R = num_rays (default width * height) rays per camera spread over its marked cells, each at a uniform
    random point of its cell.

    cells [C, ny, nx] bool, K [C, 3, 3] -> dirs [C, R, 3] (z = 1), pixel area per ray [C, R].
    Ray r goes to the (r mod n)-th of the n marked cells (stratified), so a cell holds R // n or R // n + 1
    rays and each ray stands for the cell's area over that count.
    """
    C, ny, nx = cells.shape
    R = width * height if num_rays is None else int(num_rays)
    cw, ch = width / nx, height / ny
    flat = cells.reshape(C, ny * nx)
    n = flat.sum(-1)                                                   # [C] >= 1
    order = jnp.argsort(~flat, axis=-1, stable=True)                  # marked cells first
    r = jnp.arange(R)
    k = r[None] % n[:, None]                                           # [C, R] rank among marked cells
    cell = jnp.take_along_axis(order, k, -1)
    count = R // n[:, None] + (k < (R % n)[:, None])
    jitter = jax.random.uniform(key, (C, R, 2))
    u = (cell % nx + jitter[..., 0]) * cw
    v = (cell // nx + jitter[..., 1]) * ch
    x = (u - K[:, 0, 2, None]) / K[:, 0, 0, None]
    y = (v - K[:, 1, 2, None]) / K[:, 1, 1, None]
    return jnp.stack([x, y, jnp.ones_like(x)], -1), cw * ch / count


def sample_points(points: jax.Array, valid: jax.Array, num: int, key: jax.Array, weights: jax.Array | None = None
                  ) -> tuple[jax.Array, jax.Array]:
    """A random subset of the valid points, without replacement, padded with zeros.

    points [Q, 3], valid [Q], num N, weights [Q] > 0 (None: uniform) -> points [N, 3] (zeros where masked),
    mask [N]. Gumbel top-k: the N largest of log(w) + Gumbel noise are successive draws with probability
    proportional to w (for equal weights, a uniform subset); invalid points score -inf.
    """
    if num > points.shape[0]:
        raise ValueError(f"coil_jax/data/pointcloud.py: num_points={num} exceeds the {points.shape[0]} rays "
                         "of the cameras; raise the camera resolution or lower num_points")
    u = jax.random.uniform(key, valid.shape, minval=jnp.finfo(jnp.float32).tiny)
    score = -jnp.log(-jnp.log(u))
    if weights is not None:
        score = score + jnp.log(weights)
    score = jnp.where(valid, score, -jnp.inf)
    _, idx = jax.lax.top_k(score, num)
    mask = valid[idx]
    pts = jnp.where(mask[:, None], points[idx], 0.0)
    return pts, mask


def rays(m: mjx.Model, d: mjx.Data, rig: Rig, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The rays a rig casts in this state: dirs [C, P, 3] (z = 1) and the pixel area each ray stands for [C, P]."""
    if rig.roi_geoms is None:
        dirs = jnp.asarray(np.stack([pixel_dirs(k, rig.width, rig.height) for k in rig.K]))
        return dirs, jnp.ones(dirs.shape[:2])
    return cell_rays(roi_cells(m, d, rig), jnp.asarray(rig.K), rig.width, rig.height, key, rig.rays_per_camera)


def point_cloud(m: mjx.Model, d: mjx.Data, key: jax.Array, rig: Rig) -> tuple[jax.Array, jax.Array]:
    """The fused, cropped, sampled point cloud of all cameras for one env -> points [N, 3] base, mask [N]."""
    k_rays, k_pick = jax.random.split(key)
    dirs, area = rays(m, d, rig, k_rays)
    T = jnp.asarray(rig.T_base_cam)
    depth, _ = depth_images(m, d, T, dirs, rig.base_body, rig.geomgroup)
    pts = backproject(depth, dirs, T)
    valid = crop_mask(pts, jnp.asarray(rig.bounds))
    return sample_points(pts.reshape(-1, 3), valid.reshape(-1), rig.num_points, k_pick, area.reshape(-1))
