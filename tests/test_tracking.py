"""Multi-view tracking fusion with synthetic cameras and a synthetic tracker."""
import numpy as np
import pytest

from coil_jax.tracking import (CameraView, MultiViewTracker, OnlineTrackerAdapter, SyntheticTracker, backproject,
                               project, sample_depth, splat_depth, tapir_confidence)

IMG = (96, 128)  # H, W
K_CAM = np.array([[150.0, 0, 63.5], [0, 150.0, 47.5], [0, 0, 1]])


def look_at(eye, target):
    """T_base_cam for an OpenCV camera at eye looking at target, image 'up' towards base +z."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


CAMS = [look_at([0.9, 0.45, 0.55], [0.5, 0.0, 0.05]), look_at([0.9, -0.45, 0.55], [0.5, 0.0, 0.05])]


def plane_depth(T, height, top_center, half):
    """Exact depth map of the table (z = 0) with a horizontal square (z = height) around top_center."""
    rows, cols = np.mgrid[0:IMG[0], 0:IMG[1]]
    uv = np.stack([cols.ravel(), rows.ravel()], -1).astype(float)
    ray = backproject(uv, np.ones(len(uv)), K_CAM, T) - T[:3, 3]  # base-frame ray for camera z = 1
    depth = np.full(len(uv), 0.0)
    for zp, bounded in ((0.0, False), (height, True)):
        s = (zp - T[2, 3]) / ray[:, 2]  # camera z of the hit (ray has camera z = 1)
        hit = T[:3, 3] + s[:, None] * ray
        ok = s > 0
        if bounded:
            ok &= np.all(np.abs(hit[:, :2] - top_center[:2]) <= half, axis=1)
        depth = np.where(ok & ((depth == 0) | (s < depth)), s, depth)
    return depth.reshape(IMG)


def test_project_backproject_match_pinhole():
    T = np.eye(4)
    uv, z = project(np.array([[0.1, 0.2, 1.0], [0.0, 0.0, -1.0]]), K_CAM, T)
    np.testing.assert_allclose(uv[0], [150 * 0.1 + 63.5, 150 * 0.2 + 47.5])
    assert z[0] == 1.0 and np.isnan(uv[1]).all()  # behind the camera
    rng = np.random.default_rng(0)
    p = rng.uniform([0.3, -0.2, 0.0], [0.7, 0.2, 0.2], size=(50, 3))
    for T in CAMS:
        uv, z = project(p, K_CAM, T)
        np.testing.assert_allclose(backproject(uv, z, K_CAM, T), p, atol=1e-12)
        # Independent check of the extrinsics convention: camera-frame z is the distance along the optical axis.
        np.testing.assert_allclose(z, (p - T[:3, 3]) @ T[:3, 2], atol=1e-12)
    # The image centre looks at the target point.
    uv, _ = project(np.array([[0.5, 0.0, 0.05]]), K_CAM, CAMS[0])
    np.testing.assert_allclose(uv[0], [63.5, 47.5], atol=1e-9)


def test_sample_depth_bilinear_on_surfaces_nearest_at_edges():
    d = np.tile(np.arange(10, dtype=float) * 0.001 + 1.0, (6, 1))  # a smooth ramp in u
    d[:, 7:] = 2.0  # a depth edge at u = 6.5
    d[0, 0] = 0.0  # a hole
    got = sample_depth(d, np.array([[2.25, 3.0], [6.4, 3.0], [0.2, 0.2], [-0.6, 2.0], [3.0, 5.4]]))
    np.testing.assert_allclose(got[0], 1.00225)  # bilinear
    np.testing.assert_allclose(got[1], 1.006)  # nearest (the 4 neighbours straddle the edge)
    assert np.isnan(got[2]) and np.isnan(got[3])  # hole, outside
    np.testing.assert_allclose(got[4], 1.003)


def test_splat_depth_is_a_z_buffer():
    near = np.array([[0.5, 0.0, 0.05]])
    uv, z = project(near, K_CAM, CAMS[0])
    behind = backproject(uv, z + 0.2, K_CAM, CAMS[0])  # same pixel, 20 cm farther
    d = splat_depth(np.concatenate([behind, near]), K_CAM, CAMS[0], IMG, radius_px=1)
    r, c = int(round(uv[0, 1])), int(round(uv[0, 0]))
    np.testing.assert_allclose(d[r - 1:r + 2, c - 1:c + 2], z[0])
    assert (d > 0).sum() == 9


def _make_tracker(cam, tracks, occluded, conf, noise=0.0, seed=0):
    return SyntheticTracker(K_CAM, CAMS[cam], IMG, lambda t: (tracks[min(t, len(tracks) - 1)],
                                                              occluded[min(t, len(tracks) - 1)]),
                            pixel_noise=noise, visible_confidence=conf, seed=seed)


@pytest.mark.parametrize("depth_noise", [0.0, 0.002])
def test_occlusion_hands_keypoint_to_other_view(depth_noise):
    rng = np.random.default_rng(1)
    t_len, height, half = 30, 0.05, 0.04
    center = np.stack([np.linspace(0.45, 0.55, t_len), np.linspace(-0.05, 0.05, t_len), np.full(t_len, height)], -1)
    tracks = np.stack([center, center + [0.02, 0.01, 0.0]], 1)  # two keypoints on the moving top face
    occ_a = np.zeros((t_len, 2), bool)
    occ_a[12:, 0] = True  # keypoint 0 disappears from camera 0 at frame 12
    occ_b = np.zeros((t_len, 2), bool)
    occ_b[22:, 0] = True  # ... and from camera 1 at frame 22: nobody sees it
    views = lambda t: [CameraView(None, plane_depth(T, height, center[t], half)
                                  + depth_noise * rng.standard_normal(IMG), K_CAM, T) for T in CAMS]
    fusion = MultiViewTracker([_make_tracker(0, tracks, occ_a, 0.95, noise=0.02),
                               _make_tracker(1, tracks, occ_b, 0.9, noise=0.02, seed=1)], depth_threshold=0.01)
    init = fusion.init(views(0), tracks[0])
    assert fusion.init_mask.all()
    np.testing.assert_array_equal(init.points, tracks[0])
    tol = 1e-3 + 3 * depth_noise  # 0.02 px is ~0.1 mm at 0.8 m (f = 150 px), more on the oblique face; plus the depth noise
    prev = init.points
    for t in range(1, t_len):
        f = fusion.step(views(t))
        if t < 22:
            assert f.visible.all()
            assert f.camera[0] == (0 if t < 12 else 1) and f.camera[1] == 0
            np.testing.assert_allclose(f.points, tracks[t], atol=tol)
            # No jump at the hand-off beyond the noise: the fused step equals the true step.
            jump = np.linalg.norm((f.points[0] - prev[0]) - (tracks[t, 0] - tracks[t - 1, 0]))
            assert jump <= 2 * tol, (t, jump)
        else:
            assert not f.visible[0] and f.camera[0] == -1 and f.confidence[0] == 0
            np.testing.assert_array_equal(f.points[0], held)  # last fused position held
            assert f.visible[1]
        if t == 21:
            held = f.points[0].copy()
        prev = f.points


def test_init_needs_image_bounds_and_agreeing_depth():
    height, half = 0.05, 0.08  # a plate wide enough to hide the table below its centre from both cameras
    top = np.array([0.5, 0.0, height])
    kp = np.array([[0.5, 0.0, height],  # on the top face: both cameras
                   [0.5, 0.0, 0.0],  # under the plate: measured depth is the plate's, too near
                   [0.5, 1.5, 0.0],  # far outside both images
                   [0.52, 0.02, height]])
    depths = [plane_depth(T, height, top, half) for T in CAMS]
    uv3, _ = project(kp[3:], K_CAM, CAMS[1])
    r, c = int(round(uv3[0, 1])), int(round(uv3[0, 0]))
    depths[1][r - 2:r + 3, c - 2:c + 3] = 0.0  # a hole in camera 1's depth at keypoint 3
    views = [CameraView(None, d, K_CAM, T) for d, T in zip(depths, CAMS)]
    tracks = np.repeat(kp[None], 3, 0)
    fusion = MultiViewTracker([_make_tracker(c, tracks, np.zeros((3, 4), bool), 0.9) for c in range(2)])
    f = fusion.init(views, kp)
    np.testing.assert_array_equal(fusion.init_mask, [[1, 1], [0, 0], [0, 0], [1, 0]])
    np.testing.assert_array_equal(f.visible, [1, 0, 0, 1])
    f = fusion.step(views)
    np.testing.assert_array_equal(f.visible, [1, 0, 0, 1])
    np.testing.assert_array_equal(f.camera, [0, -1, -1, 0])
    np.testing.assert_allclose(f.points[[0, 3]], kp[[0, 3]], atol=1e-4)
    np.testing.assert_array_equal(f.points[[1, 2]], kp[[1, 2]])  # never seen: held at the spec's start


def test_confident_camera_without_depth_falls_back():
    height, half = 0.05, 0.04
    kp = np.array([[0.5, 0.0, height]])
    top = kp[0]
    depths = [plane_depth(T, height, top, half) for T in CAMS]
    views = [CameraView(None, d, K_CAM, T) for d, T in zip(depths, CAMS)]
    tracks = np.repeat(kp[None], 3, 0)
    occ = np.zeros((3, 1), bool)
    fusion = MultiViewTracker([_make_tracker(0, tracks, occ, 0.99), _make_tracker(1, tracks, occ, 0.6)])
    fusion.init(views, kp)
    depths[0][:] = 0.0  # camera 0's depth drops out after init
    f = fusion.step(views)
    assert f.visible[0] and f.camera[0] == 1 and abs(f.confidence[0] - 0.6) < 1e-12
    np.testing.assert_allclose(f.points[0], kp[0], atol=1e-4)


def test_online_adapter_and_tapir_confidence():
    np.testing.assert_allclose(tapir_confidence([0.0, -10.0, 10.0], [0.0, -10.0, 0.0]),
                               [0.25, (1 - 1 / (1 + np.exp(10))) ** 2, (1 - 1 / (1 + np.exp(-10))) * 0.5])

    def init_fn(image, q):
        return {"uv": q.copy()}

    def step_fn(state, image):
        state = {"uv": state["uv"] + [1.0, 0.5]}  # constant image motion
        return state, state["uv"], np.full(len(state["uv"]), 1.2)  # confidence is clipped to 1

    tr = OnlineTrackerAdapter(init_fn, step_fn)
    with pytest.raises(RuntimeError, match="before init"):
        tr.step(None)
    tr.init(None, np.array([[10.0, 20.0], [30.0, 40.0]]))
    tr.step(None)
    pts, conf = tr.step(None)
    np.testing.assert_allclose(pts, [[12.0, 21.0], [32.0, 41.0]])
    np.testing.assert_allclose(conf, [1.0, 1.0])
    with pytest.raises(ValueError, match=r"queries: expected pixel queries of shape \[Q, 2\]"):
        tr.init(None, np.zeros((3, 3)))
