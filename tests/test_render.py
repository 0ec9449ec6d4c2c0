"""Episode videos (coil_jax.data.render): MuJoCo offscreen frames with keypoints and flows drawn in.

No MJX here: the tiny dataset is made with MuJoCo's C engine (a sampled scene, a few frames of qpos with
the arm and one object moving, keypoints on that object from its body pose), so nothing compiles.
MuJoCo-rendering tests skip with the reason when no OpenGL context can be created; the drawing and the
matplotlib fallback are tested either way.
"""
import dataclasses
import os

import imageio.v3 as iio
import mujoco
import numpy as np
import pytest

from coil_jax.data import dataset as ds
from coil_jax.data import render
from coil_jax.sim import batch_model
from franka_scene import cameras as cam_lib
from franka_scene import scene as scene_lib

W, H = 320, 180  # 16:9, like the scene's cameras


@pytest.fixture(scope="module")
def gl():
    err = render.gl_error()
    if err is not None:
        pytest.skip(f"no OpenGL context for MuJoCo: {err}")


def make_tiny_dataset(root, T=4, M=6, N=16, seed=0):
    """A one-episode dataset of the real slot scene (C MuJoCo, no MJX). Returns (root, keypoints [T, M, 3],
    the episode's MjModel)."""
    cfg = scene_lib.SceneConfig(camera_width=32, camera_height=18)
    template = scene_lib.build_scene_model(cfg)
    layout = scene_lib.scene_layout(template)
    rows = batch_model.field_rows(template, layout.slot_geom_ids, layout.slot_body_ids)
    params = scene_lib.sample_scenes(template, 1, np.random.default_rng(seed), cfg)
    names = batch_model.GEOM_FIELDS + batch_model.BODY_FIELDS + batch_model.DERIVED_GEOM_FIELDS + (
        "body_invweight0", "dof_invweight0")
    fields = batch_model.scene_fields(template, rows, {k: getattr(params, k) for k in names})
    model = render.episode_model(template, rows, fields, 0)
    data = mujoco.MjData(model)
    s = int(np.nonzero(params.active[0])[0][0])
    body, adr = layout.slot_body_ids[s], layout.slot_qpos_adr[s]
    local = params.surface_points[0, s, np.random.default_rng(seed).choice(params.surface_points.shape[2], M, False)]
    qpos, kp = [], []
    for t in range(T):
        q = params.qpos[0].copy()
        q[:7] += 0.1 * t
        q[adr:adr + 3] += np.array([0.0, 0.03, 0.02]) * t
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        kp.append(data.xpos[body] + local @ data.xmat[body].reshape(3, 3).T - scene_lib.BASE_POS)
        qpos.append(q)
    kp = np.asarray(kp, np.float32)
    scene = ds.scene_metadata(dataclasses.asdict(cfg), template.nq, dataclasses.asdict(rows))
    dims = {"T": T, "N": N, "M": M, "C": 2, "S": scene_lib.N_SLOT, **ds.scene_dims(scene)}
    a = ds.empty_arrays(1, dims, list(ds.FIELDS) + list(ds.SCENE_FIELDS))
    a["length"][:] = T
    a["keypoints"][0] = kp
    a["visibility"][0] = True
    a["visibility"][0, :, 0] = False          # keypoint 0 occluded in every camera: drawn hollow
    a["keypoint_slot"][0] = s
    a["points"][0] = kp[:, :1].astype(np.float16)
    a["points_mask"][0] = True
    a["actions"][0, :, :3] = kp[:, 0] + [0.0, 0.0, 0.1]
    a["qpos"][0] = np.asarray(qpos, np.float32)
    for k in ds.SCENE_ROW_FIELDS:
        a[ds.SCENE_PREFIX + k][0] = fields[k][0]
    meta = ds.make_metadata(dims, cameras={}, config={"kind": "test_render"}, seed=seed,
                            extra={"scene": scene, "ctrl_dt": 0.05})
    ds.write_shards(str(root), meta, 1, lambda i: (a, {}))
    return str(root), kp, model


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_tiny_dataset(tmp_path_factory.mktemp("tiny_render"))


def pinhole(p, cam):
    """The textbook projection, written out: p_cam = R^T (p - t), u = fx x / z + cx, v = fy y / z + cy."""
    R, t = cam.T_base_cam[:3, :3], cam.T_base_cam[:3, 3]
    x, y, z = R.T @ (np.asarray(p, float) - t)
    return np.array([cam.K[0, 0] * x / z + cam.K[0, 2], cam.K[1, 1] * y / z + cam.K[1, 2]])


def centroid(mask):
    jj, ii = np.nonzero(mask)
    return np.array([ii.mean() + 0.5, jj.mean() + 0.5])  # pixel (i, j) covers [i, i + 1) x [j, j + 1)


# ---------------------------------------------------------------------------------------------- drawing
def test_keypoint_is_drawn_where_the_pinhole_projection_puts_it():
    cam = cam_lib.make_cameras(W, H)[0]
    p = np.array([0.52, -0.07, 0.09])
    uv = pinhole(p, cam)
    img = np.zeros((H, W, 3), np.uint8)
    render.draw_dataset_overlay(img, cam, p[None, None], 0, keypoint_slot=[2], radius=3.0)
    colour = render.SLOT_COLOURS[2]
    assert np.array_equal(img[int(uv[1]), int(uv[0])], colour)
    assert np.linalg.norm(centroid(np.all(img == colour, -1)) - uv) < 0.5
    # occluded in every camera: a ring around the same pixel, centre left empty
    img[:] = 0
    render.draw_dataset_overlay(img, cam, p[None, None], 0, keypoint_slot=[2], visibility=np.zeros((1, 1, 2), bool))
    ring = np.all(img == colour, -1)
    assert not ring[int(uv[1]), int(uv[0])] and np.linalg.norm(centroid(ring) - uv) < 0.5
    # the flow: a polyline through the next frames' projections
    q = p + np.array([0.0, 0.12, 0.0])
    img[:] = 0
    render.draw_dataset_overlay(img, cam, np.stack([p, q])[:, None], 0, keypoint_slot=[2])
    mid = (uv + pinhole(q, cam)) / 2
    assert np.any(np.all(img[int(mid[1]) - 1:int(mid[1]) + 2, int(mid[0]) - 1:int(mid[0]) + 2] == colour, -1))


def test_eval_overlay_draws_spec_and_executed_flows_in_their_colours():
    cam = cam_lib.make_cameras(W, H)[1]
    spec = np.array([[[0.45, 0.0, 0.05]], [[0.5, 0.1, 0.1]], [[0.55, 0.2, 0.05]]])   # [H, K, 3]
    executed = np.array([[[0.4, -0.1, 0.03]], [[0.42, -0.12, 0.04]]])                 # [T, K, 3]
    img = np.zeros((H, W, 3), np.uint8)
    render.draw_eval_overlay(img, cam, spec, executed, 1)
    s_uv, x_uv = pinhole(spec[1, 0], cam), pinhole(executed[1, 0], cam)
    assert np.array_equal(img[int(s_uv[1]), int(s_uv[0])], render.SPEC_COLOUR)
    assert np.array_equal(img[int(x_uv[1]), int(x_uv[0])], render.EXECUTED_COLOUR)


def test_points_behind_the_camera_are_not_drawn():
    cam = cam_lib.make_cameras(W, H)[0]
    behind = cam.T_base_cam[:3, 3] - 0.5 * cam.T_base_cam[:3, 2]
    img = np.zeros((H, W, 3), np.uint8)
    render.draw_dataset_overlay(img, cam, np.stack([behind, behind + 0.01])[:, None], 0)
    assert img.max() == 0


# ---------------------------------------------------------------------------------------------- MuJoCo
def _sphere_model(pos, radius=0.015):
    spec = mujoco.MjSpec()
    spec.visual.headlight.ambient = [0, 0, 0]
    spec.visual.headlight.diffuse = [0, 0, 0]
    spec.visual.headlight.specular = [0, 0, 0]
    cam_lib.add_mujoco_cameras(spec, cam_lib.make_cameras(W, H))
    spec.add_material(name="glow", rgba=[1, 1, 1, 1], emission=1.0)
    g = spec.worldbody.add_body(name="ball", pos=pos).add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE,
                                                                size=[radius, 0, 0], rgba=[1, 1, 1, 1])
    g.material = "glow"
    return spec.compile()


@pytest.mark.parametrize("pos", [(0.55, 0.08, 0.12), (0.35, -0.2, 0.02)])
def test_mujoco_image_agrees_with_the_numpy_projection(gl, pos):
    model = _sphere_model(pos)
    for i, name in enumerate(cam_lib.CAMERA_NAMES + (render.OVERVIEW,)):
        with render.FrameRenderer(model, W, H, name) as fr:
            img = fr.render(np.zeros(model.nq))
            view = fr.view
        bright = img.mean(-1) > 128
        assert 10 < bright.sum() < 500, (name, bright.sum())
        if name != render.OVERVIEW:
            cam = cam_lib.make_cameras(W, H)[i]      # the scene camera's own intrinsics / extrinsics
            np.testing.assert_allclose(view.K, cam.K, atol=1e-9)
            np.testing.assert_allclose(view.T_base_cam, cam.T_base_cam, atol=1e-6)
            uv = pinhole(pos, cam)
        else:
            uv = pinhole(pos, view)                  # the free camera's view, derived from MuJoCo's GL camera
        assert np.linalg.norm(centroid(bright) - uv) < 2.0, (name, centroid(bright), uv)


def test_render_dataset_episode(gl, tiny, tmp_path):
    root, kp, model = tiny
    out = render.render_episode(root, 0, str(tmp_path / "ep.gif"), frames=[0, 1, 3], camera="cam_left",
                                width=W, height=H, backend="mujoco")
    frames = iio.imread(out)
    assert frames.shape == (3, H, W, 3)
    for f in frames:
        assert f.std() > 20 and len(np.unique(f.reshape(-1, 3), axis=0)) > 30   # not blank
    assert np.abs(frames[0].astype(int) - frames[2].astype(int)).mean() > 1     # the arm moved
    # one frame without the GIF's palette: the keypoint lands on its projection, the scene is behind it
    cam = cam_lib.make_cameras(W, H)[0]
    with render.FrameRenderer(model, W, H, "cam_left") as fr:
        img = fr.render(ds.Dataset(root).episode(0)["qpos"][1])
        plain = img.copy()
        render.draw_dataset_overlay(img, fr.view, kp[:, 1:2], 1, keypoint_slot=[4])
    uv = pinhole(kp[1, 1], cam)
    assert np.array_equal(img[int(uv[1]), int(uv[0])], render.SLOT_COLOURS[4])
    assert plain.std() > 20


def test_overview_camera_and_cli(gl, tiny, tmp_path):
    from experiments import render_episode as cli

    root, _, _ = tiny
    out = str(tmp_path / "cli.gif")
    cli.main(["--data", root, "--episode", "0", "--out", out, "--width", "160", "--height", "90", "--stride", "2",
              "--backend", "mujoco"])
    assert iio.imread(out).shape == (2, 90, 160, 3)
    a = cli.parse_args([root, "0", out])
    assert (a.data, a.episode, a.out, a.camera) == (root, 0, out, "overview")


def test_render_eval_episode(gl, tiny, tmp_path):
    root, kp, _ = tiny
    ep = ds.Dataset(root).episode(0)
    meta = ds.Dataset(root).metadata
    template, rows = render.template_from_metadata(meta)
    record = eval_record(ep, kp)
    out = render.render_eval_episode(str(tmp_path / "ev.gif"), record, 0, template, rows, camera="cam_right",
                                     stride=1, width=W, height=H, backend="mujoco")
    frames = iio.imread(out)
    assert frames.shape == (len(kp), H, W, 3) and frames[0].std() > 20


def eval_record(ep, kp, k_bucket=8, h_bucket=4):
    """An evaluation record of one env as Evaluator.run_policy returns it (padded spec, batch axis E = 1)."""
    T, M = kp.shape[:2]
    targets = np.zeros((1, h_bucket, k_bucket, 3), np.float32)
    targets[0, :3, :M] = kp[[0, T // 2, T - 1]]
    keypoints = np.zeros((1, T, k_bucket, 3), np.float32)
    keypoints[0, :, :M] = kp
    return {"spec_targets": targets, "spec_step_mask": np.arange(h_bucket)[None] < 3,
            "spec_keypoint_mask": np.arange(k_bucket)[None] < M, "keypoints": keypoints,
            "tracked": keypoints + 0.005, "tcp": kp[None, :, 0] + 0.1, "qpos": ep["qpos"][None],
            "scene_fields": {k: v[None] for k, v in ds.episode_scene_fields(ep).items()}}


# ---------------------------------------------------------------------------------------------- fallbacks
def test_fallback_without_opengl(tiny, tmp_path, monkeypatch):
    root, kp, _ = tiny
    monkeypatch.setattr(render, "gl_error", lambda: "EGLError: test (no display)")
    with pytest.warns(UserWarning, match=r"no OpenGL context \(EGLError: test"):
        out = render.render_episode(root, 0, str(tmp_path / "pc.gif"), stride=2)
    frames = iio.imread(out)
    assert frames.shape[0] == 2 and frames.ndim == 4 and frames[0].std() > 5
    with pytest.raises(render.NoGLError, match="no OpenGL context"):
        render.render_episode(root, 0, str(tmp_path / "x.gif"), backend="mujoco")
    template, rows = render.template_from_metadata(ds.Dataset(root).metadata)
    with pytest.warns(UserWarning, match="no OpenGL context"):
        out = render.render_eval_episode(str(tmp_path / "ev.gif"), eval_record(ds.Dataset(root).episode(0), kp), 0,
                                         template, rows)
    assert iio.imread(out).shape[0] == 2


def test_dataset_without_scene_fields_falls_back(tmp_path):
    from coil_jax.data.synthetic import make_synthetic_dataset

    root = make_synthetic_dataset(str(tmp_path / "syn"), num_episodes=1, episodes_per_shard=1, T=6, N=16, M=4)
    with pytest.warns(UserWarning, match="no qpos / scene fields"):
        out = render.render_episode(root, 0, str(tmp_path / "syn.gif"), stride=3)
    assert iio.imread(out).ndim == 4


def test_bad_output_names_are_refused_before_rendering(tiny, tmp_path):
    root, _, _ = tiny
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        render.render_episode(root, 0, str(tmp_path / "ep.png"))
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        with pytest.raises(ValueError, match="imageio-ffmpeg"):
            render.render_episode(root, 0, str(tmp_path / "ep.mp4"))


def test_gl_default_is_left_alone_without_an_egl_loader(monkeypatch):
    """A host without libEGL (a bare CUDA image) must keep MuJoCo's default: MUJOCO_GL=egl there would
    make `import mujoco` itself fail."""
    import ctypes.util

    from coil_jax import _platform

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("LIBGL_ALWAYS_SOFTWARE", raising=False)
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: None)
    _platform._configure_gl()
    assert "MUJOCO_GL" not in os.environ
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: "libEGL.so.1")
    monkeypatch.setattr(_platform.sys, "platform", "linux")
    _platform._configure_gl()
    assert os.environ["MUJOCO_GL"] == "egl"
