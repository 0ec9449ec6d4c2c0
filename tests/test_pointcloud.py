"""Ray-cast point clouds, keypoint tracks and visibility on a hand-made scene (box on a plane)."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from coil_jax.data import labels, pointcloud
from coil_jax.data import trajectory as tr
from franka_scene.cameras import Camera

BASE_POS = np.array([0.1, -0.05, 0.2])
BASE_YAW = np.deg2rad(30.0)
BOX_POS = np.array([0.4, 0.05, 0.05])   # world; half size 0.05: top face at z = 0.1
BOX_HALF = 0.05
XML = f"""
<mujoco>
  <asset><material name="mat" rgba="0.8 0.8 0.8 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1" material="mat"/>
    <body name="base" pos="{' '.join(map(str, BASE_POS))}" quat="{np.cos(BASE_YAW / 2)} 0 0 {np.sin(BASE_YAW / 2)}">
      <geom type="sphere" size="0.01" material="mat" group="3"/>
    </body>
    <body name="box" pos="{' '.join(map(str, BOX_POS))}">
      <freejoint/>
      <geom name="box" type="box" size="{BOX_HALF} {BOX_HALF} {BOX_HALF}" material="mat"/>
    </body>
  </worldbody>
</mujoco>"""
W, H = 16, 12
K = np.array([[14.0, 0, W / 2], [0, 14.0, H / 2], [0, 0, 1]])


def rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def look_at(eye_w, target_w):
    """T_base_cam (OpenCV axes) for a camera at eye looking at target (world points)."""
    z = target_w - eye_w
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0, 0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_w = np.stack([x, y, z], 1)
    Rb = rz(BASE_YAW)
    T = np.eye(4)
    T[:3, :3] = Rb.T @ R_w
    T[:3, 3] = Rb.T @ (eye_w - BASE_POS)
    return T


CAMS = np.stack([look_at(np.array([0.4, 0.05, 1.0]) + [1e-3, 0, 0], np.array([0.4, 0.05, 0.0])),
                 look_at(np.array([1.2, 0.6, 0.5]), np.array([0.4, 0.05, 0.05]))])


def setup():
    mj = mujoco.MjModel.from_xml_string(XML)
    m = mjx.put_model(mj)
    d = mjx.forward(m, mjx.make_data(m))
    return mj, m, d


def np_hit(origin, vec):
    """float64 reference: first hit t (origin + t vec) with the plane z = 0 and the axis-aligned box."""
    ts = []
    if vec[2] < 0:
        t = -origin[2] / vec[2]
        if np.all(np.abs(origin[:2] + t * vec[:2]) <= 2.0):  # the plane is 2 x 2 m half-size (finite)
            ts.append(t)
    lo, hi = BOX_POS - BOX_HALF, BOX_POS + BOX_HALF
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - origin) / vec, (hi - origin) / vec
    tmin, tmax = np.nanmax(np.minimum(t1, t2)), np.nanmin(np.maximum(t1, t2))
    if tmax >= max(tmin, 0):
        ts.append(tmin)
    return min(ts) if ts else np.inf


def test_raycast_depth_and_backprojection_match_analytic_geometry():
    mj, m, d = setup()
    dirs = pointcloud.pixel_dirs(K, W, H)
    base = mj.body("base").id
    depth, geom = jax.jit(lambda d: pointcloud.depth_images(m, d, jnp.asarray(CAMS, jnp.float32),
                                                            jnp.asarray(dirs), base))(d)
    pts = np.asarray(pointcloud.backproject(depth, jnp.asarray(dirs), jnp.asarray(CAMS, jnp.float32)))
    depth = np.asarray(depth)
    Rb = rz(BASE_YAW)
    n_box = 0
    for c in range(2):
        eye_w = BASE_POS + Rb @ CAMS[c, :3, 3]
        R_w = Rb @ CAMS[c, :3, :3]
        for p in range(W * H):
            ref_t = np_hit(eye_w, R_w @ dirs[p].astype(np.float64))   # dir has camera z = 1: t = depth
            assert np.isclose(depth[c, p], ref_t, atol=2e-4), (c, p, depth[c, p], ref_t)
            if not np.isfinite(ref_t):
                assert not np.all(np.isfinite(pts[c, p]))
                continue
            hit_base = Rb.T @ (eye_w + ref_t * (R_w @ dirs[p]) - BASE_POS)
            np.testing.assert_allclose(pts[c, p], hit_base, atol=5e-4)
            n_box += int(np.asarray(geom)[c, p] == mj.geom("box").id)
    assert n_box >= 6  # the box is really in view, not only the floor


def test_sample_points_and_crop():
    pts = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (200, 3)), jnp.float32)
    bounds = jnp.array([[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]])
    valid = pointcloud.crop_mask(pts, bounds)
    n_valid = int(valid.sum())
    out, mask = pointcloud.sample_points(pts, valid, 64, jax.random.key(0))
    assert int(mask.sum()) == min(64, n_valid)
    assert np.all(np.abs(np.asarray(out)[np.asarray(mask)]) <= 0.5)
    # Fewer valid points than N: all of them, the rest masked.
    out, mask = pointcloud.sample_points(pts, valid, 100, jax.random.key(1))
    assert int(mask.sum()) == n_valid < 100
    got = {tuple(np.round(p, 5)) for p in np.asarray(out)[np.asarray(mask)]}
    assert got == {tuple(np.round(p, 5)) for p in np.asarray(pts)[np.asarray(valid)]}
    inf_pts = pts.at[0].set(jnp.inf)
    assert not bool(pointcloud.crop_mask(inf_pts, jnp.array([[-9.0] * 3, [9.0] * 3]))[0])


def test_weighted_sample_points_draws_in_proportion_to_weights():
    # 400 points of weight 1 and 400 of weight 3, draws of 40: the share of heavy points in a draw is
    # ~0.75 (sequential draws without replacement barely deplete the pools); without weights, 0.5.
    idx = jnp.arange(800)
    pts = jnp.stack([idx, idx, idx], -1).astype(jnp.float32)   # a point's coordinates are its index
    valid = jnp.ones(800, bool).at[::10].set(False)
    w = jnp.where(idx >= 400, 3.0, 1.0)
    keys = jax.random.split(jax.random.key(0), 500)
    for weights, share in ((w, 0.75), (None, 0.5)):
        out, mask = jax.jit(jax.vmap(lambda k: pointcloud.sample_points(pts, valid, 40, k, weights)))(keys)
        picked = np.asarray(out[..., 0]).astype(int)
        assert np.asarray(mask).all() and np.all(np.asarray(valid)[picked])
        assert all(len(set(p)) == 40 for p in picked)                  # without replacement
        assert abs(float(np.mean(picked >= 400)) - share) < 0.02


@pytest.mark.parametrize("num_rays", [None, 500])
def test_cell_rays_cover_the_marked_cells_uniformly(num_rays):
    nx, ny = 16, 9
    cells = np.zeros((2, ny, nx), bool)
    cells[0, 2:4, 5:9] = True          # 8 cells
    cells[1] = True                    # the whole image
    Wc, Hc = 32, 18
    R = Wc * Hc if num_rays is None else num_rays   # default: one ray per pixel's worth
    Ks = jnp.asarray(np.stack([K, K]), jnp.float32)
    dirs, area = pointcloud.cell_rays(jnp.asarray(cells), Ks, Wc, Hc, jax.random.key(3), num_rays)
    dirs, area = np.asarray(dirs), np.asarray(area)
    assert dirs.shape == (2, R, 3) and area.shape == (2, R)
    np.testing.assert_allclose(dirs[..., 2], 1.0)
    u = dirs[..., 0] * K[0, 0] + K[0, 2]
    v = dirs[..., 1] * K[1, 1] + K[1, 2]
    ci, cj = np.floor(u / (Wc / nx)).astype(int), np.floor(v / (Hc / ny)).astype(int)
    for c in range(2):
        assert np.all(cells[c, cj[c], ci[c]])                          # every ray inside a marked cell
        counts = np.zeros((ny, nx))
        np.add.at(counts, (cj[c], ci[c]), 1)
        n = cells[c].sum()
        assert set(np.unique(counts[cells[c]])) <= {R // n, R // n + 1}
        # each ray's area is its cell's area over the cell's ray count: the areas sum to the marked area
        np.testing.assert_allclose(area[c].sum(), n * (Wc / nx) * (Hc / ny), rtol=1e-5)
    # uniform over the marked area: the area-weighted mean position of the whole-image camera's rays is the
    # image centre (cells holding one ray more than others weigh each of theirs less)
    w = area[1] / area[1].sum()
    np.testing.assert_allclose([w @ u[1], w @ v[1]], [Wc / 2, Hc / 2], atol=0.5)


CROP_LO = np.array([0.1, -0.3, -0.19])   # base frame: around the box, above the floor (z = -0.2), off the base
CROP_HI = np.array([0.6, 0.3, 0.1])


def _rig(mj, roi, scale=1, **kw):
    cams = [Camera(f"c{i}", W * scale, H * scale, np.diag([scale, scale, 1.0]) @ K, T) for i, T in enumerate(CAMS)]
    return pointcloud.make_rig(mj, cams, crop_low=CROP_LO, crop_high=CROP_HI, num_points=64,
                               base_body=mj.body("base").id, roi=roi, **kw)


def test_rig_roi_options_are_checked():
    mj, _, _ = setup()
    assert _rig(mj, True).roi_cells == (W // pointcloud.ROI_CELL_PIXELS, H // pointcloud.ROI_CELL_PIXELS)
    assert _rig(mj, True, roi_rays=100).num_rays == 200 and _rig(mj, True).num_rays == 2 * W * H
    assert pointcloud.roi_options((), 0) == {"roi_cells": None, "roi_rays": None}
    assert pointcloud.roi_options([4, 3], 64) == {"roi_cells": (4, 3), "roi_rays": 64}
    for kw, field in (({"roi_rays": 0}, "roi_rays"), ({"roi_cells": (0, 3)}, "roi_cells"),
                      ({"roi_cells": (W + 1, 3)}, "roi_cells"), ({"roi_cells": (4,)}, "roi_cells"),
                      ({"roi_rays": 20}, "num_points")):
        with pytest.raises(ValueError, match=field):
            _rig(mj, True, **kw)
    with pytest.raises(ValueError, match="roi_rays"):
        _rig(mj, False, roi_rays=100)


@pytest.mark.parametrize("roi_cells,roi_rays", [((16, 9), None), (None, None), (None, 80)])
def test_roi_point_cloud_lies_on_the_box_and_its_cells_hold_every_valid_pixel(roi_cells, roi_rays):
    mj, m, d = setup()
    roi, full = _rig(mj, True, roi_cells=roi_cells, roi_rays=roi_rays), _rig(mj, False)
    assert roi.roi_geoms is not None and mj.geom("floor").id not in roi.roi_geoms
    # a dense (6x) full-image cast: every pixel whose hit is inside the crop lies in a marked cell
    S = 6
    dense = _rig(mj, False, scale=S)
    dirs, _ = pointcloud.rays(m, d, dense, None)
    Tb = jnp.asarray(dense.T_base_cam)
    depth, _ = pointcloud.depth_images(m, d, Tb, dirs, dense.base_body)
    valid = np.asarray(pointcloud.crop_mask(pointcloud.backproject(depth, dirs, Tb), jnp.asarray(dense.bounds)))
    cells = np.asarray(pointcloud.roi_cells(m, d, roi))
    nx, ny = roi.roi_cells
    assert cells.shape == (2, ny, nx)
    for c in range(2):
        vv, uu = np.divmod(np.flatnonzero(valid[c]), W * S)
        assert len(vv) > 50
        ci, cj = ((uu + 0.5) / S / (W / nx)).astype(int), ((vv + 0.5) / S / (H / ny)).astype(int)
        assert np.all(cells[c, cj, ci])
        assert cells[c].mean() < 0.6          # and the ROI is a real cut, not the whole image
    # every sampled point lies on the box's surface (float64 geometry), and the ROI finds more of them
    Rb = rz(BASE_YAW)
    got = {}
    for name, rig in (("roi", roi), ("full", full)):
        pts, mask = jax.jit(lambda d, k: pointcloud.point_cloud(m, d, k, rig))(d, jax.random.key(1))
        pts, mask = np.asarray(pts, np.float64), np.asarray(mask)
        w = BASE_POS + pts[mask] @ Rb.T - BOX_POS                       # box frame (the box is not rotated)
        assert np.all(np.abs(w) <= BOX_HALF + 1e-3)
        np.testing.assert_allclose(np.abs(w).max(-1), BOX_HALF, atol=1e-3)
        assert np.all((pts[mask] >= CROP_LO - 1e-6) & (pts[mask] <= CROP_HI + 1e-6))
        got[name] = int(mask.sum())
    if roi_rays is None:  # the same rays as the full image's, all inside the ROI
        assert got["roi"] > 2 * got["full"], got
    else:                 # 80 rays a camera instead of 192 still find more of the box
        assert got["roi"] > got["full"], got


def test_a_finer_roi_grid_marks_a_subset_of_a_coarser_one():
    # (8, 6) refines (4, 3): every marked fine cell lies in a marked coarse cell, and the fine grid is tighter
    mj, m, d = setup()
    fine = np.asarray(pointcloud.roi_cells(m, d, _rig(mj, True, roi_cells=(8, 6))))
    coarse = np.asarray(pointcloud.roi_cells(m, d, _rig(mj, True, roi_cells=(4, 3))))
    up = coarse.repeat(2, 1).repeat(2, 2)
    assert fine.any() and np.all(up[fine]) and fine.mean() < coarse.mean()


def test_keypoint_tracks_equal_rigid_transform():
    mj, m, d = setup()
    rng = np.random.default_rng(0)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    x = np.array([0.2, -0.1, 0.3])
    qpos = np.concatenate([x, q])
    d = mjx.forward(m, d.replace(qpos=jnp.asarray(qpos, jnp.float32)))
    local = rng.uniform(-BOX_HALF, BOX_HALF, (6, 3))
    slot_body = jnp.array([mj.body("box").id, 0])
    base = mj.body("base").id
    got = labels.track(d.xpos, d.xmat, slot_body, jnp.zeros(6, jnp.int32), jnp.asarray(local, jnp.float32),
                       *pointcloud.base_pose(d, base))
    R = np.asarray(tr.quat_to_mat(jnp.asarray(q)), np.float64)
    ref = (x + local @ R.T - BASE_POS) @ rz(BASE_YAW)
    np.testing.assert_allclose(np.asarray(got), ref, atol=1e-5)


def test_visibility_flags_occlusion_and_image_bounds():
    mj, m, d = setup()
    base = mj.body("base").id
    Rb = rz(BASE_YAW)
    to_base = lambda pw: (np.asarray(pw, np.float64) - BASE_POS) @ Rb
    kps_w = np.array([
        [0.4, 0.05, 0.1],        # 0: centre of the box top: visible from above
        [0.4, 0.05, 0.0],        # 1: floor under the box: occluded in both cameras
        [0.311, -0.011, 0.0],    # 2: floor beside the box (top camera sees it; side camera: behind the box)
        [0.4, 0.05 - BOX_HALF + 0.02, 0.0 + 1e-4],  # 3: floor under the box again
        [3.0, 3.0, 0.0],         # 4: outside both images
        [0.4, 0.05, BOX_HALF],   # 5: centre of the box: inside the solid -> occluded by its own faces
    ])
    vis = jax.jit(lambda d, p: labels.visibility(m, d, p, K=jnp.asarray(np.stack([K, K]), jnp.float32),
                                                 T_base_cam=jnp.asarray(CAMS, jnp.float32), width=W, height=H,
                                                 base_body=base))(d, jnp.asarray(to_base(kps_w), jnp.float32))
    vis = np.asarray(vis)
    assert vis.shape == (6, 2)
    assert vis[0, 0] and not vis[1, 0] and not vis[1, 1] and not vis[3, 0] and not vis[3, 1]
    assert vis[2, 0] and not vis[2, 1]
    assert not vis[4].any() and not vis[5].any()
    # Removing the box (moving it away) makes the floor point under it visible from above.
    d2 = mjx.forward(m, d.replace(qpos=d.qpos.at[:3].set(jnp.array([5.0, 5.0, 0.05]))))
    vis2 = np.asarray(labels.visibility(m, d2, jnp.asarray(to_base(kps_w[1:2]), jnp.float32),
                                        K=jnp.asarray(np.stack([K, K]), jnp.float32),
                                        T_base_cam=jnp.asarray(CAMS, jnp.float32), width=W, height=H,
                                        base_body=base))
    assert vis2[0, 0]


def test_sample_keypoints_focus_and_active():
    active = jnp.array([True, True, False, True, False])
    focus = jnp.array([False, True, False, False, False])
    slot, idx = labels.sample_keypoints(jax.random.key(0), active, focus, 64, 10)
    slot, idx = np.asarray(slot), np.asarray(idx)
    assert np.all(slot[:32] == 1)
    assert set(slot[32:]) <= {0, 1, 3} and len(set(slot[32:])) == 3
    assert idx.min() >= 0 and idx.max() < 10
