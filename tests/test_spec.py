"""Spec type, builders, planners and plotting (numpy geometry checked independently)."""
import os

import numpy as np
import pytest

from coil_jax.spec import (PlannerObservation, Region, ScriptedPlanner, Spec, SpecError, VLMPlanner, Workspace,
                           dense_spec_from_tracks, resample_keypoints, resample_steps, sample_surface_keypoints,
                           sparse_spec, stack_specs)


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _random_spec(rng, h=5, k=4, dtype=np.float64):
    t = rng.uniform([0.3, -0.2, 0.0], [0.6, 0.2, 0.3], size=(h, k, 3)).astype(dtype)
    return Spec(targets=t, object_ids=np.array([0] * (k // 2) + [3] * (k - k // 2)),
                names=tuple(f"kp{i}" for i in range(k)), meta={"instruction": "test", "n": 3})


# ------------------------------------------------------------------------------------------------ validation
@pytest.mark.parametrize("targets,kwargs,match", [
    (np.zeros((1, 2, 3)), {}, r"targets: expected H >= 2"),
    (np.zeros((3, 0, 3)), {}, r"targets: expected K >= 1"),
    (np.zeros((3, 2)), {}, r"targets: expected shape \[H, K, 3\]"),
    (np.array([[[0.5, 0, 0.1]], [[np.nan, 0, 0.1]]]), {}, r"non-finite value at step 1, keypoint 0"),
    (np.array([[[0.5, 0, 0.1]], [[3.0, 0, 0.1]]]), {}, r"step 1, keypoint 0 .* outside the workspace"),
    (np.array([[[0.5, 0, 0.1], [0.5, 0.0005, 0.1]]] * 2), {}, r"duplicate keypoints 0 and 1: initial positions 0.500 mm"),
    (np.array([[[0.5, 0, 0.1], [0.6, 0, 0.1]]] * 2), {"names": ("a", "a")}, r"names: .*unique.*\['a'\]"),
    (np.array([[[0.5, 0, 0.1], [0.6, 0, 0.1]]] * 2), {"names": ("a",)}, r"names: expected 2 names"),
    (np.array([[[0.5, 0, 0.1], [0.6, 0, 0.1]]] * 2), {"object_ids": [1, 2, 3]}, r"object_ids: expected shape \[2\]"),
    (np.array([[[0.5, 0, 0.1], [0.6, 0, 0.1]]] * 2), {"object_ids": [-1, 2]}, r"object_ids: expected non-negative"),
    (np.array([[[0.5, 0, 0.1], [0.6, 0, 0.1], [0.7, 0, 0.1]]] * 2), {"object_ids": [1, 2, 1]},
     r"object_ids: keypoints are unordered: object 1 reappears at keypoint 2"),
])
def test_validation_names_the_problem(targets, kwargs, match):
    with pytest.raises(SpecError, match=match):
        Spec(targets=targets, **kwargs)


def test_valid_spec_and_workspace_override():
    t = np.array([[[0.5, 0, 0.1], [0.5, 0.0015, 0.1]], [[0.5, 0, 0.2], [0.5, 0.0015, 0.2]]])
    s = Spec(targets=t, object_ids=[2, 2])  # 1.5 mm apart: not duplicates
    assert (s.H, s.K) == (2, 2) and s.object_ids.dtype == np.int64
    np.testing.assert_array_equal(s.initial, t[0])
    np.testing.assert_array_equal(s.goal, t[1])
    far = t + [5.0, 0, 0]
    with pytest.raises(SpecError, match="outside the workspace"):
        Spec(targets=far)
    assert Spec(targets=far, workspace=None).K == 2
    assert Spec(targets=far, workspace=Workspace((4, -1, -1), (6, 1, 1))).H == 2


# ------------------------------------------------------------------------------------------------ I/O
@pytest.mark.parametrize("ext", ["json", "npz"])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_save_load_is_lossless(tmp_path, ext, dtype):
    rng = np.random.default_rng(0)
    s = _random_spec(rng, dtype=dtype)
    path = s.save(tmp_path / f"s.{ext}")
    r = Spec.load(path)
    assert r.targets.dtype == dtype
    assert r.targets.tobytes() == s.targets.tobytes()  # bit-exact
    np.testing.assert_array_equal(r.object_ids, s.object_ids)
    assert r.names == s.names and r.meta == s.meta and r.workspace == s.workspace
    assert r == s
    bare = Spec(targets=s.targets)
    assert Spec.load(bare.save(tmp_path / f"b.{ext}")) == bare


def test_load_rejects_other_schema(tmp_path):
    import json
    s = _random_spec(np.random.default_rng(1))
    d = s.to_dict()
    d["schema_version"] = 99
    (tmp_path / "s.json").write_text(json.dumps(d))
    with pytest.raises(SpecError, match="schema_version: expected 1, got 99"):
        Spec.load(tmp_path / "s.json")
    with pytest.raises(SpecError, match=r"\.json or \.npz"):
        s.save(tmp_path / "s.txt")


# ------------------------------------------------------------------------------------------------ batch
def test_to_batch_pads_and_masks():
    rng = np.random.default_rng(2)
    a, b = _random_spec(rng, h=3, k=2), _random_spec(rng, h=5, k=4)
    batch = stack_specs([a, b], h_bucket=8, k_bucket=6)
    get = (lambda n: batch[n]) if isinstance(batch, dict) else (lambda n: getattr(batch, n))
    t, sm, km = (np.asarray(get(n)) for n in ("targets", "step_mask", "keypoint_mask"))
    assert t.shape == (2, 8, 6, 3) and sm.shape == (2, 8) and km.shape == (2, 6)
    np.testing.assert_array_equal(sm[0], [1, 1, 1, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(km[1], [1, 1, 1, 1, 0, 0])
    np.testing.assert_allclose(t[0, :3, :2], a.targets, rtol=1e-6)
    np.testing.assert_allclose(t[1, :5, :4], b.targets, rtol=1e-6)
    one = a.to_batch(4, 2)
    t1 = np.asarray(one["targets"] if isinstance(one, dict) else one.targets)
    assert t1.shape == (1, 4, 2, 3)
    with pytest.raises(SpecError, match="h_bucket: spec 1 has H=5 steps > bucket 4"):
        stack_specs([a, b], h_bucket=4, k_bucket=6)
    with pytest.raises(SpecError, match="k_bucket"):
        b.to_batch(8, 3)


# ------------------------------------------------------------------------------------------------ builders
def test_sparse_rigid_translation_and_rotation():
    kp = np.array([[0.5, 0.0, 0.02], [0.54, 0.0, 0.02], [0.5, 0.03, 0.02], [0.5, 0.0, 0.06]])
    center = kp.mean(0)
    wps = np.array([center + [0, 0, 0.1], [0.4, 0.2, 0.12]])
    rot = np.array([[0, 0, 0], [0, 0, np.pi / 2]])
    s = sparse_spec(kp, wps, rotations=rot)
    assert s.H == 3 and s.K == 4
    np.testing.assert_array_equal(s.targets[0], kp)
    for h in range(3):
        np.testing.assert_allclose(s.targets[h].mean(0), center if h == 0 else wps[h - 1], atol=1e-12)
    # Independent: rotate the offsets about z by 90 degrees by hand.
    np.testing.assert_allclose(s.targets[2], (kp - center) @ _rot_z(np.pi / 2).T + wps[1], atol=1e-12)
    np.testing.assert_allclose(s.targets[1], kp + [0, 0, 0.1], atol=1e-12)


def test_sparse_interpolation_and_static_keypoints():
    kp = np.array([[0.5, 0.0, 0.02], [0.56, 0.0, 0.02], [0.3, 0.3, 0.02]])
    moving = np.array([True, True, False])
    center = kp[:2].mean(0)
    goal = center + [0.0, 0.2, 0.0]
    s = sparse_spec(kp, goal[None], rotations=np.array([[0, 0, np.pi / 2]]), num_steps=5, moving=moving,
                    object_ids=[0, 0, 1])
    assert s.H == 5
    np.testing.assert_array_equal(s.targets[:, 2], np.repeat(kp[2:3], 5, 0))  # still keypoint stays
    np.testing.assert_allclose(s.targets[0], kp)
    # Mid-step: centroid halfway, rotation halfway (45 degrees).
    np.testing.assert_allclose(s.targets[2, :2].mean(0), (center + goal) / 2, atol=1e-12)
    d = s.targets[2, 1] - s.targets[2, 0]
    np.testing.assert_allclose(np.arctan2(d[1], d[0]), np.pi / 4, atol=1e-9)
    np.testing.assert_allclose(s.targets[-1, :2], (kp[:2] - center) @ _rot_z(np.pi / 2).T + goal, atol=1e-12)
    # Per-keypoint waypoints are taken verbatim.
    s2 = sparse_spec(kp, s.targets[1:])
    np.testing.assert_array_equal(s2.targets, s.targets)
    with pytest.raises(SpecError, match=r"waypoints: expected \[W, 3, 3\]"):
        sparse_spec(kp, np.zeros((2, 4, 3)))


def test_dense_fills_invisible_and_arc_length_resamples():
    t_len = 21
    x = np.concatenate([np.linspace(0.4, 0.5, 6), np.full(10, 0.5), np.linspace(0.5, 0.7, 6)[1:]])  # pause
    tracks = np.stack([np.stack([x, np.zeros(t_len), np.full(t_len, 0.1)], -1),
                       np.stack([x, np.full(t_len, 0.05), np.full(t_len, 0.1)], -1)], 1)
    vis = np.ones((t_len, 2), bool)
    vis[2:4, 0] = False
    noisy = tracks.copy()
    noisy[2:4, 0] = [9.0, 9.0, 9.0]  # garbage where not visible
    s = dense_spec_from_tracks(noisy, visibility=vis)
    np.testing.assert_allclose(s.targets, tracks, atol=1e-12)  # linear gap filling recovers the line
    r = resample_steps(s, 7)
    np.testing.assert_array_equal(r.targets[0], s.targets[0])
    np.testing.assert_array_equal(r.targets[-1], s.targets[-1])
    # Total path 0.3 m in x: 7 steps evenly 0.05 m apart, the pause removed.
    np.testing.assert_allclose(r.targets[:, 0, 0], np.linspace(0.4, 0.7, 7), atol=1e-12)
    with pytest.raises(SpecError, match="keypoint 1 is visible in no frame"):
        dense_spec_from_tracks(tracks, visibility=np.stack([vis[:, 0], np.zeros(t_len, bool)], 1))
    with pytest.raises(SpecError, match="num_steps: expected >= 2"):
        resample_steps(s, 1)
    still = Spec(targets=np.repeat(tracks[:1], 4, 0))
    np.testing.assert_array_equal(resample_steps(still, 3).targets, np.repeat(tracks[:1], 3, 0))


def test_resample_keypoints_down_keeps_extremes_and_objects():
    rng = np.random.default_rng(3)
    corners = np.array([[x, y, z] for x in (0.4, 0.5) for y in (-0.05, 0.05) for z in (0.0, 0.1)])
    inner = rng.uniform([0.42, -0.03, 0.02], [0.48, 0.03, 0.08], size=(20, 3))
    other = np.array([[0.3, 0.3, 0.05], [0.31, 0.3, 0.05]])
    c0 = np.concatenate([inner[:10], corners, inner[10:], other])
    ids = np.array([0] * 28 + [1] * 2)
    spec = Spec(targets=np.stack([c0, c0 + [0, 0, 0.05]]), object_ids=ids)
    r = resample_keypoints(spec, 9)
    assert r.K == 9 and sorted(r.object_ids.tolist()) == [0] * 8 + [1]
    got = {tuple(np.round(p, 6)) for p in r.targets[0, r.object_ids == 0]}
    assert got == {tuple(np.round(p, 6)) for p in corners}  # FPS picks the 8 corners of the box
    np.testing.assert_allclose(r.targets[1] - r.targets[0], np.tile([0, 0, 0.05], (9, 1)), atol=1e-12)


def test_resample_keypoints_up_follows_rigid_motion():
    rng = np.random.default_rng(4)
    surface = rng.uniform([-0.03, -0.03, -0.03], [0.03, 0.03, 0.03], size=(200, 3)) + [0.5, 0, 0.05]
    kp0 = surface[:4]
    rot, trans = _rot_z(0.7), np.array([0.05, 0.1, 0.02])
    center = np.array([0.5, 0, 0.05])
    kp1 = (kp0 - center) @ rot.T + center + trans
    spec = Spec(targets=np.stack([kp0, kp1]))
    r = resample_keypoints(spec, 12, surface_points=surface)
    assert r.K == 12
    np.testing.assert_array_equal(r.targets[:, :4], spec.targets)  # existing kept
    new0 = r.targets[0, 4:]
    assert all(np.isclose(surface, p).all(1).any() for p in new0)  # drawn from the surface
    np.testing.assert_allclose(r.targets[1, 4:], (new0 - center) @ rot.T + center + trans, atol=1e-9)
    with pytest.raises(SpecError, match="surface_points: needed"):
        resample_keypoints(spec, 6)


def test_surface_keypoints_are_uniform_over_area_not_points():
    rng = np.random.default_rng(5)
    # A 10 x 10 cm patch whose left half was seen with 10x the point density (closer to the camera).
    left = rng.uniform([0.40, -0.05], [0.45, 0.05], size=(20000, 2))
    right = rng.uniform([0.45, -0.05], [0.50, 0.05], size=(2000, 2))
    xy = np.concatenate([left, right])
    pts = np.concatenate([xy, np.full((len(xy), 1), 0.1)], 1)
    bg = rng.uniform([0.0, -0.5, 0.0], [1.0, 0.5, 0.0], size=(3000, 3))
    points = np.concatenate([pts, bg])
    seg = np.concatenate([np.full(len(pts), 7), np.full(len(bg), -1)])
    frac_thin, frac_raw = [], []
    for seed in range(40):
        idx = sample_surface_keypoints(points, seg, 7, 16, rng=seed)
        assert (seg[idx] == 7).all() and len(set(idx.tolist())) == 16
        frac_thin.append((points[idx, 0] < 0.45).mean())
        idx_raw = sample_surface_keypoints(points, seg, 7, 16, rng=seed, voxel=1e-5)
        frac_raw.append((points[idx_raw, 0] < 0.45).mean())
    assert abs(np.mean(frac_thin) - 0.5) < 0.07  # area-uniform
    assert np.mean(frac_raw) > 0.8  # naive point sampling follows the camera's density
    fps = sample_surface_keypoints(points, seg, 7, 4, method="fps")
    assert np.ptp(points[fps, 0]) > 0.07 and np.ptp(points[fps, 1]) > 0.07
    with pytest.raises(SpecError, match="no visible points of object 3"):
        sample_surface_keypoints(points, seg, 3, 4)


# ------------------------------------------------------------------------------------------------ planners
def _scene(rng):
    """A 4 cm cube (id 1) on the table at (0.5, 0), a 6 cm tall block (id 2) at (0.4, 0.25), table (-1)."""
    def box(lo, hi, n):
        p = rng.uniform(lo, hi, size=(n, 3))
        face = rng.integers(0, 3, n)
        side = rng.integers(0, 2, n)
        p[np.arange(n), face] = np.where(side, np.asarray(hi)[face], np.asarray(lo)[face])
        return p
    cube = box([0.48, -0.02, 0.0], [0.52, 0.02, 0.04], 3000)
    block = box([0.38, 0.23, 0.0], [0.42, 0.27, 0.06], 3000)
    table = np.concatenate([rng.uniform([0.2, -0.4], [0.8, 0.4], size=(4000, 2)), np.zeros((4000, 1))], 1)
    points = np.concatenate([cube, block, table])
    seg = np.concatenate([np.full(3000, 1), np.full(3000, 2), np.full(4000, -1)])
    return PlannerObservation(points=points, segmentation=seg, object_names={1: "red cube", 2: "block"},
                              regions={"left bin": Region(center=(0.6, 0.2, 0.0))})


def test_scripted_planner_pick_and_place():
    obs = _scene(np.random.default_rng(6))
    s = ScriptedPlanner(num_keypoints=6, seed=1)(obs, "Put the red cube in the left bin and keep the block still.")
    assert s.H == 4 and s.K == 6 + 4
    assert s.object_ids.tolist() == [1] * 6 + [2] * 4
    cube_pts = obs.object_points(1)
    for p in s.targets[0, :6]:
        assert np.isclose(cube_pts, p).all(1).any()  # keypoints lie on the named object
    # Placed rigidly: shape preserved, bottom of the cube 5 mm above the region, centroid over the region.
    d0 = np.linalg.norm(s.targets[0, :6, None] - s.targets[0, None, :6], axis=-1)
    d3 = np.linalg.norm(s.targets[3, :6, None] - s.targets[3, None, :6], axis=-1)
    np.testing.assert_allclose(d3, d0, atol=1e-12)
    shift = s.targets[3, :6] - s.targets[0, :6]
    np.testing.assert_allclose(shift, np.tile(shift[0], (6, 1)), atol=1e-12)
    np.testing.assert_allclose(cube_pts.mean(0)[:2] + shift[0, :2], [0.6, 0.2], atol=1e-12)
    np.testing.assert_allclose(cube_pts[:, 2].min() + shift[0, 2], 0.005, atol=1e-12)
    assert s.targets[1, :6, 2].min() > s.targets[0, :6, 2].max() + 0.05  # lifted before carrying
    np.testing.assert_array_equal(s.targets[:, 6:], np.repeat(s.targets[:1, 6:], 4, 0))  # block stays
    on = ScriptedPlanner(num_keypoints=4)(obs, "place the red cube on the block")
    np.testing.assert_allclose(obs.object_points(1)[:, 2].min() + (on.goal - on.initial)[0, 2], 0.065, atol=1e-9)
    push = ScriptedPlanner(num_keypoints=4)(obs, "push red cube to the left bin")
    assert push.H == 2
    np.testing.assert_allclose((push.goal - push.initial)[:, 2], 0.0, atol=1e-12)
    lift = ScriptedPlanner(num_keypoints=4)(obs, "lift the block by 0.2 m")
    np.testing.assert_allclose(lift.goal - lift.initial, np.tile([0, 0, 0.2], (4, 1)), atol=1e-12)
    with pytest.raises(SpecError, match="unknown object 'green ball'"):
        ScriptedPlanner()(obs, "put the green ball in the left bin")
    with pytest.raises(SpecError, match="cannot parse"):
        ScriptedPlanner()(obs, "dance")


def test_vlm_planner_parses_answer():
    obs = _scene(np.random.default_rng(7))
    prompts = []

    def fake_vlm(prompt, images):
        prompts.append(prompt)
        return 'Sure! Here is the plan:\n{"object": "block", "waypoints": [[0.4, 0.25, 0.15], [0.6, 0.0, 0.03]],' \
               ' "keep_still": ["red cube"]}'

    s = VLMPlanner(fake_vlm, num_keypoints=5)(obs, "move the block")
    assert "red cube" in prompts[0] and "block" in prompts[0] and "move the block" in prompts[0]
    assert s.H == 3 and s.object_ids.tolist() == [2] * 5 + [1] * 4
    # The waypoints are for the object's centroid (its visible points), shifted rigidly.
    np.testing.assert_allclose(obs.object_points(2).mean(0) + (s.goal - s.initial)[0], [0.6, 0.0, 0.03],
                               atol=1e-12)
    with pytest.raises(SpecError, match="no JSON object"):
        VLMPlanner(lambda p, i: "I cannot do that")(obs, "x")


# ------------------------------------------------------------------------------------------------ plotting
def test_plot_spec_and_cli(tmp_path):
    from experiments import plot_spec as cli
    from coil_jax.spec.plot import plot_spec
    import matplotlib.pyplot as plt

    obs = _scene(np.random.default_rng(8))
    s = ScriptedPlanner(num_keypoints=6)(obs, "put the red cube in the left bin and keep the block still")
    fig = plot_spec(obs.points, s, path=str(tmp_path / "a.png"))
    plt.close(fig)
    assert (tmp_path / "a.png").stat().st_size > 20000
    s.save(tmp_path / "s.json")
    np.save(tmp_path / "cloud.npy", obs.points)
    out = tmp_path / "b.png"
    assert cli.main([f"--spec={tmp_path / 's.json'}", f"--points={tmp_path / 'cloud.npy'}", f"--out={out}"]) == 0
    with open(out, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    if os.environ.get("COIL_KEEP_PLOTS"):
        import shutil
        shutil.copy(out, os.environ["COIL_KEEP_PLOTS"])
