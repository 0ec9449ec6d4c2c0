"""Evaluation: spec granularities, the simulated tracker, task oracles in MJX, closed-loop rollouts.

The MJX tests compile one rollout program per task (~2 min each on a 2-core CPU the first time; the
persistent compilation cache makes reruns fast)."""
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import coil_jax

coil_jax.enable_compilation_cache()

from coil_jax.eval import specs as eval_specs  # noqa: E402
from coil_jax.eval import tracker as trk  # noqa: E402


# ---------------------------------------------------------------------------------------------- specs
def _tracks(t_len=40, m=20, seed=0):
    """Two objects: object 3 translates along +y by 0.2 m, object 5 stays still."""
    rng = np.random.default_rng(seed)
    p0 = rng.uniform([0.4, -0.1, 0.0], [0.5, 0.1, 0.05], size=(m, 3))
    ids = np.array([3] * (m // 2) + [5] * (m - m // 2))
    s = np.linspace(0, 1, t_len)
    tracks = np.repeat(p0[None], t_len, 0)
    tracks[:, ids == 3, 1] += 0.2 * s[:, None]
    return tracks, ids


@pytest.mark.parametrize("name", ["sparse", "medium", "dense"])
def test_spec_granularities_shapes_and_exact_endpoints(name):
    tracks, ids = _tracks(m=48)
    k, h = eval_specs.GRANULARITIES[name]
    spec = eval_specs.spec_from_tracks(tracks, ids, k, h)
    assert spec.targets.shape == (h, k, 3)
    # every object keeps a keypoint; the still object's targets stay constant
    assert set(spec.object_ids.tolist()) == {3, 5}
    still = spec.object_ids == 5
    np.testing.assert_allclose(spec.targets[:, still], np.repeat(spec.targets[:1, still], h, 0), atol=1e-12)
    # start and goal are exact copies of the track's first / last frame for those keypoints
    for j in range(k):
        i = np.argmin(np.linalg.norm(tracks[0] - spec.targets[0, j], axis=-1))
        np.testing.assert_allclose(spec.targets[0, j], tracks[0, i], atol=1e-12)
        np.testing.assert_allclose(spec.targets[-1, j], tracks[-1, i], atol=1e-12)
    # arc-length resampling: moving keypoints advance evenly
    moving = spec.targets[:, ~still, 1]
    np.testing.assert_allclose(np.diff(moving, axis=0), 0.2 / (h - 1), atol=1e-9)


def test_real_table_granularities_draw_in_range():
    tracks, ids = _tracks(m=48)
    specs = eval_specs.make_specs(np.stack([tracks] * 30), [40] * 30, np.stack([ids] * 30), "sparse_real", seed=1)
    ks = {s.num_keypoints for s in specs}
    hs = {s.num_steps for s in specs}
    assert ks <= {3, 4, 5} and len(ks) > 1
    assert hs <= {2, 3, 4, 5} and len(hs) > 1
    med = eval_specs.make_specs(np.stack([tracks] * 5), [40] * 5, np.stack([ids] * 5), "medium_real")
    assert all(8 <= s.num_keypoints <= 12 and s.num_steps == 16 for s in med)
    batch = eval_specs.batch_specs(med)
    assert np.asarray(batch.targets).shape == (5, 32, 32, 3)
    with pytest.raises(ValueError, match="granularity"):
        eval_specs.granularity_sizes("ultra", np.random.default_rng(0))


# ---------------------------------------------------------------------------------------------- tracker
CAM_POS = jnp.array([[0.15, 0.62, 0.48], [0.15, -0.62, 0.48]])


def _run_tracker(vis_seq, init_vis, steps, cfg=trk.TrackerConfig()):
    truth = jnp.array([[0.5, 0.0, 0.02], [0.5, 0.1, 0.02]])
    state = trk.init(truth, init_vis)
    outs = []
    for t in range(steps):
        state, pts, visible, cam = trk.step(state, jax.random.key(t), truth, vis_seq(t), CAM_POS, cfg)
        outs.append((np.asarray(pts), np.asarray(visible), np.asarray(cam)))
    return truth, outs, state


def test_tracker_picks_a_camera_that_sees_the_keypoint():
    # keypoint 0 seen by both at init; later camera 0 is occluded -> camera 1 must be used, low noise
    init_vis = jnp.array([[True, True], [True, False]])
    vis = lambda t: jnp.array([[False, True], [True, False]])
    truth, outs, state = _run_tracker(vis, init_vis, 30)
    cams = np.stack([o[2] for o in outs])
    assert (cams[:, 0] == 1).all() and (cams[:, 1] == 0).all()
    assert np.stack([o[1] for o in outs]).all()
    err = np.stack([np.linalg.norm(o[0] - np.asarray(truth), axis=-1) for o in outs])
    assert err.mean() < 0.015 and err.max() < 0.05
    assert int(state.occluded.max()) == 0


def test_tracker_init_rule_and_growing_occlusion_noise():
    # keypoint 1 is not visible at init on any camera: never tracked (held at c_0) even if visible later
    init_vis = jnp.array([[True, False], [False, False]])
    c0_1 = np.array([0.5, 0.1, 0.02])
    vis_later = lambda t: jnp.array([[t < 5, False], [True, True]])
    cfg = trk.TrackerConfig(sigma_visible=0.002, occluded_growth=0.001, sigma_max=0.05)
    truth, outs, state = _run_tracker(vis_later, init_vis, 60, cfg)
    for pts, visible, cam in outs:
        np.testing.assert_allclose(pts[1], c0_1, atol=1e-6)
        assert not visible[1] and cam[1] == -1
    vis0 = np.array([o[1][0] for o in outs])
    assert vis0[:5].all() and not vis0[5:].any()
    err = np.array([np.linalg.norm(o[0][0] - np.asarray(truth[0])) for o in outs])
    # occluded from t = 5 on: the error grows with the occlusion's duration (sigma 2 mm -> 2 + n mm)
    assert err[:5].mean() < err[6:20].mean() < err[40:].mean()
    assert err[:5].max() < 0.02 and err[40:].mean() > 0.03
    assert int(state.occluded[0]) == 55


def test_perfect_tracker_reports_the_truth_and_keeps_the_init_rule():
    # keypoint 0 visible, then occluded on every camera (default noise would grow to sigma_max); keypoint 1
    # never initialised: still held at c_0 (the rule, not the noise, decides that)
    init_vis = jnp.array([[True, False], [False, False]])
    c0 = jnp.array([[0.5, 0.0, 0.02], [0.45, 0.12, 0.03]])
    truth = jnp.array([[0.52, -0.01, 0.05], [0.5, 0.1, 0.02]])
    state = trk.init(c0, init_vis)
    cfg = trk.parse_config("perfect")
    for t in range(12):
        vis = jnp.array([[t < 3, False], [True, True]])
        state, pts, visible, cam = trk.step(state, jax.random.key(t), truth, vis, CAM_POS, cfg)
        np.testing.assert_array_equal(np.asarray(pts[0]), np.asarray(truth[0]))
        np.testing.assert_array_equal(np.asarray(pts[1]), np.asarray(c0[1]))
        assert bool(visible[0]) == (t < 3) and int(cam[1]) == -1
    assert int(state.occluded[0]) == 9


def test_tracker_config_strings():
    assert trk.parse_config("") == trk.TrackerConfig() == trk.parse_config("default")
    p = trk.parse_config("perfect")
    assert p.sigma_visible == p.occluded_growth == p.sigma_max == 0.0 and p.min_confidence == 0.5
    c = trk.parse_config("sigma_visible=0.01, depth_ratio=1")
    assert c == trk.TrackerConfig()._replace(sigma_visible=0.01, depth_ratio=1.0)
    assert trk.parse_config("perfect,sigma_max=0.02") == p._replace(sigma_max=0.02)
    assert trk.describe(p)["preset"] == "perfect" and trk.describe(c)["preset"] is None
    assert trk.describe(c)["sigma_visible"] == 0.01
    for text, match in (("noisy", "unknown preset 'noisy'"), ("sigma=1", "field=value"),
                        ("depth_ratio", "field=value"), ("sigma_visible=abc", r"tracker.sigma_visible: .*number"),
                        ("sigma_visible=-0.1", r"tracker.sigma_visible: expected >= 0"),
                        ("sigma_visible=0.05", r"tracker.sigma_max: expected >= sigma_visible"),
                        ("min_confidence=1.5", r"tracker.min_confidence: expected in \[0, 1\]"),
                        ("sigma_max=nan", r"tracker.sigma_max: expected >= 0"),
                        ("sigma_visible=0,perfect", "field=value")):
        with pytest.raises(ValueError, match=match):
            trk.parse_config(text)


# ---------------------------------------------------------------------------------------------- baselines
def test_image_coords_match_the_tracking_projection():
    from coil_jax.eval import baselines
    from coil_jax.tracking import project

    cam = baselines.default_camera(0)
    pts = np.random.default_rng(0).uniform([0.3, -0.3, 0.0], [0.7, 0.3, 0.2], (10, 3)).astype(np.float32)
    uv, _ = project(pts, cam.K, cam.T_base_cam)
    pc = baselines.image_coords(pts, cam.K, cam.T_base_cam, cam.width, cam.height)
    np.testing.assert_allclose(pc[:, 0], uv[:, 0] / cam.width, atol=1e-5)
    np.testing.assert_allclose(pc[:, 1], uv[:, 1] / cam.height - 0.5, atol=1e-5)
    assert np.all(pc[:, 2] == 0)
    # jax and numpy agree
    np.testing.assert_allclose(np.asarray(baselines.image_coords(jnp.asarray(pts), cam.K, cam.T_base_cam,
                                                                 cam.width, cam.height)), pc, atol=1e-6)


def test_heuristic_flow_applies_the_rigid_fit_to_the_tcp_and_releases_at_the_end():
    from coil_jax.eval import baselines
    from coil_jax.policy.types import Observation, SpecBatch

    rng = np.random.default_rng(0)
    c0 = rng.uniform(-0.05, 0.05, (4, 3)) + np.array([0.5, 0.0, 0.03])
    steps = np.array([[0.0, 0.0, 0.0], [0.0, 0.05, 0.0], [0.0, 0.10, 0.0]])
    targets = (c0[None] + steps[:, None]).astype(np.float32)  # translate +y in 2 steps
    spec = SpecBatch(targets=jnp.asarray(targets[None]), step_mask=jnp.ones((1, 3), bool),
                     keypoint_mask=jnp.ones((1, 4), bool))
    tcp = np.array([0.5, 0.0, 0.2])
    proprio = np.concatenate([np.zeros(8), tcp, [1, 0, 0], [0, -1, 0]]).astype(np.float32)[None]
    pol = baselines.HeuristicFlowPolicy(horizon=2, lookahead=0.0)  # target: the very next step
    extra = {"grasp_actions": jnp.zeros((1, 5, 10))}
    # at the start (u = c_0): the next target is step 1 -> TCP moves +5 cm in y, gripper stays closed
    obs = Observation(points=jnp.zeros((1, 8, 3)), points_mask=jnp.ones((1, 8), bool),
                      keypoints=jnp.asarray(c0[None], jnp.float32), proprio=jnp.asarray(proprio))
    a = np.asarray(pol(obs, spec, None, 10, extra))
    assert a.shape == (1, 2, 10)
    np.testing.assert_allclose(a[0, 0, :3], tcp + [0, 0.05, 0], atol=1e-4)
    np.testing.assert_allclose(a[0, 0, 3:9], [1, 0, 0, 0, -1, 0], atol=1e-4)
    assert a[0, 0, 9] == 1.0
    # during the scripted grasp the oracle's actions are replayed
    assert np.all(np.asarray(pol(obs, spec, None, 0, extra))[0] == 0.0)
    # at the goal: release
    obs_goal = obs.replace(keypoints=jnp.asarray(targets[-1][None]))
    assert np.asarray(pol(obs_goal, spec, None, 10, extra))[0, 0, 9] == 0.0


def test_compare_table_format():
    from experiments import compare
    from experiments.compare import format_table

    cells = {("coil", "sweeping", "sparse_real"): {"successes": 6, "n": 10},
             ("heuristic_flow", "sweeping", "sparse_real"): None}
    t = format_table(cells, ["heuristic_flow", "coil"], ["sweeping"], ["sparse_real"])
    assert "General-Flow" in t and "--" in t and "6/10" in t
    # a learned policy's cells beyond its trained spec range are skipped (not run), scripted ones never
    import types

    from coil_jax.policy import model_config

    m = model_config("tiny")
    m.trained_h_max, m.trained_k_max = 16, 12
    pol = types.SimpleNamespace(model_config=m)
    assert compare._beyond_trained_range(pol, "dense_real") == (16, 12)
    assert compare._beyond_trained_range(pol, "medium_real") is None  # 8-12 keypoints x 16 steps
    assert compare._beyond_trained_range(pol, "medium") is None
    assert compare._beyond_trained_range(object(), "dense") is None
    assert eval_specs.max_sizes("sparse_real") == (5, 5) and eval_specs.max_sizes("dense") == (32, 32)
    cells[("coil", "sweeping", "sparse_real")].update(progress=0.42, progress_hold=0.1)
    assert "42(10)" in format_table(cells, ["heuristic_flow", "coil"], ["sweeping"], ["sparse_real"],
                                    cell=compare._progress)


def test_evaluate_table_reports_the_reached_gripped_and_lifted_rates():
    from experiments.evaluate import format_table

    row = {"task": "pick_place", "granularity": "medium", "success_rate": 0.2, "ci95": (0.1, 0.3),
           "tracking_error": 0.031, "progress": 0.5, "progress_hold": 0.0, "n": 10,
           "parts_mean": {"object_reached": 0.9, "object_gripped": 0.8, "object_lifted": 0.7, "object_inside": 0.2}}
    row["grasp_yaw"] = {"threshold_deg": 30.0, "closed": 9, "aligned": 4, "aligned_lifted": 3, "crossed": 5,
                        "crossed_lifted": 1, "median_deg": 35.0}
    row["carry"] = {"near_m": 0.05, "lifted": 7, "lifted_succeeded": 2, "carried": 4, "carried_succeeded": 2,
                    "dropped_near": 3, "carry_median_m": 0.08, "drop_median_m": 0.1}
    cols = format_table([row]).splitlines()[2].split()
    assert cols[:3] == ["pick_place", "medium", "20.0%"] and cols[-7:] == ["90%", "80%", "70%", "3/4", "1/5", "2/4",
                                                                           "10"]
    # results written before a diagnostic existed lack it: a dash, not a crash
    old = {k: v for k, v in row.items() if k not in ("grasp_yaw", "carry")}
    assert format_table([{**old, "parts_mean": {}}]).splitlines()[2].split()[-7:-1] == ["-"] * 6
    assert format_table([{**old, "parts_mean": {"object_reached": 0.9, "object_lifted": 0.7}}]).splitlines()[2].split()[
        -7:-1] == ["90%", "-", "70%", "-", "-", "-"]
    # a tool task (sweeping): the columns are the tool's, the hand's object there, not the swept carrot's
    tool_row = {**row, "task": "sweeping", "parts_mean": {**row["parts_mean"], "tool_reached": 0.6,
                                                          "tool_gripped": 0.4, "tool_lifted": 0.3},
                "tool_grasp_yaw": {**row["grasp_yaw"], "aligned": 2, "aligned_lifted": 2, "crossed": 7,
                                   "crossed_lifted": 0}}
    assert format_table([tool_row]).splitlines()[2].split()[-7:-1] == ["60%", "40%", "30%", "2/2", "0/7", "2/4"]
    # success had the episodes ended earlier: every 40th step and the last (17 chunks of 8 here)
    from experiments.evaluate import format_by_step

    by = {"steps": list(range(8, 137, 8)), "successes": [0] * 9 + [1] * 5 + [2] * 3}
    assert format_by_step([{**row, "success_by_step": by}]).split("step")[-1].split() == [
        "40:", "0%", "80:", "10%", "120:", "20%", "136:", "20%"]
    assert format_by_step([old]) == ""


def test_monitor_reports_the_tools_grasp_and_its_slide_past_the_annotated_region():
    """update_monitor / success on hand-made poses (no simulation): in sweeping the grasp terms of the brush
    (slot 0, the hand's object) come with a tool_ prefix beside the carrot's (slot 1), the slide is how far past
    the annotated grasp region the hand closed along its axis, and a task without a tool reports no tool terms."""
    from coil_jax.eval import tasks
    from scipy.spatial.transform import Rotation

    td = tasks.get_task("sweeping")
    S = tasks.N_OBJ + 2
    yaw = 0.6
    r_tool = Rotation.from_euler("z", yaw).as_matrix()
    slot_rot = np.repeat(np.eye(3)[None], S, 0)
    slot_rot[0] = r_tool
    slot_pos = np.zeros((S, 3))
    slot_pos[0], slot_pos[1], slot_pos[tasks.CONT0] = [0.45, 0.0, 0.01], [0.5, 0.2, 0.015], [0.5, 0.3, 0.0]
    handle = np.stack([np.linspace(-0.06, 0.06, 13), np.zeros(13), np.zeros(13)], -1)  # body frame
    lab = {"surface_points": np.repeat(handle[None], S, 0), "grasp_center": np.tile([-0.02, 0.0, 0.0], (S, 1)),
           "grasp_axis": np.tile([1.0, 0.0, 0.0], (S, 1)), "grasp_half_length": np.full(S, 0.03),
           "bounds": np.tile([[[-0.05, -0.015, -0.015], [0.05, 0.015, 0.015]]], (S, 1, 1)),
           "interior_center": np.zeros((S, 3)), "interior_half": np.full((S, 3), 0.05),
           "tool_points": np.zeros((S, 1, 3))}
    lab = {k: jnp.asarray(v, jnp.float32) for k, v in lab.items()}
    start = slot_pos.copy()
    # the hand closes at a point 8 cm out along the handle (past the segment's end at +1 cm) and 4 mm to its side,
    # across the handle (its closing axis y along the handle's normal in the table plane), then lifts the brush
    local = np.array([0.08, 0.004, 0.0])
    tcp = slot_pos[0] + r_tool @ local
    tcp_rot = r_tool @ np.diag([-1.0, 1.0, -1.0])  # columns x, y, z: pointing down, closing (y) across the handle
    mon = tasks.init_monitor(tcp_rot[:, 1])
    frames = [(tcp + [0, 0, 0.2], 0.0, 0.085, 0.0)] + [(tcp, 1.0, 0.02 - 1e-4 * i, 0.0) for i in range(4)] + \
        [(tcp + [0, 0, 0.05], 1.0, 0.0195, 0.05)]
    for tcp_t, g, opening, lift in frames:
        pos = slot_pos.copy()
        pos[0, 2] += lift
        mon = tasks.update_monitor(td, mon, jnp.asarray(pos), jnp.asarray(slot_rot), jnp.asarray(start), lab,
                                   jnp.asarray(tcp_t), jnp.asarray(tcp_rot), jnp.asarray(opening), jnp.asarray(g),
                                   jnp.zeros(3))
    pos = slot_pos.copy()
    pos[0, 2] += 0.05
    _, parts = tasks.success(td, jnp.asarray(pos), jnp.asarray(slot_rot), jnp.asarray(start), mon, lab,
                             jnp.zeros(3), jnp.asarray(False))
    parts = {k: np.asarray(v) for k, v in parts.items()}
    # 8 cm out along the handle from the body origin: 7 cm past the region's end (centre -2 cm, half length 3 cm);
    # the 4 mm across the axis do not count
    np.testing.assert_allclose(parts["tool_grasp_slide"], 0.08 - (-0.02 + 0.03), atol=1e-6)
    surf_w = slot_pos[0] + handle @ r_tool.T
    np.testing.assert_allclose(parts["tool_reach"], np.linalg.norm(surf_w - tcp, axis=-1).min(), atol=1e-6)
    assert parts["tool_reached"] and parts["tool_closed_near"] and parts["tool_close_near"] == 5
    # stalled: > 5 mm wider than commanded (0 mm at g = 1) and < 1 mm from the previous frame's opening; the
    # first closing frame came from the open hand (85 mm)
    assert parts["tool_grip_frames"] == 4 and parts["tool_gripped"]
    assert parts["tool_last_hold_frame"] == 5 and parts["tool_held_at_end"]
    np.testing.assert_allclose(parts["tool_grasp_tilt"], 0.0, atol=1e-3)  # across the handle
    np.testing.assert_allclose(parts["tool_grasp_turn"], 0.0, atol=1e-3)
    assert parts["tool_lifted"]
    # the carrot, 20 cm away, was never reached or closed on: its grasp terms stay undefined
    assert not parts["object_reached"] and not parts["closed_near"] and np.isnan(parts["grasp_tilt"])
    assert np.isnan(parts["grasp_slide"]) and parts["last_hold_frame"] == -1
    # a task without a tool has no tool terms
    _, pp = tasks.success(tasks.get_task("pick_place"), jnp.asarray(pos), jnp.asarray(slot_rot), jnp.asarray(start),
                          tasks.init_monitor(), lab, jnp.zeros(3), jnp.asarray(False))
    assert not [k for k in pp if k.startswith("tool_")]


def test_kabsch_matches_an_independent_numpy_fit():
    from scipy.spatial.transform import Rotation

    from coil_jax.eval import baselines

    rng = np.random.default_rng(0)
    R = Rotation.random(random_state=3).as_matrix()
    t = np.array([0.1, -0.2, 0.05])
    p = rng.uniform(-0.05, 0.05, (12, 3)) + np.array([0.5, 0.0, 0.1])
    q = p @ R.T + t
    w = rng.uniform(0.2, 1.0, 12)
    r_np, t_np = baselines.kabsch(p, q, w)  # exact data: exact transform, a proper rotation
    np.testing.assert_allclose(r_np, R, atol=1e-12)
    np.testing.assert_allclose(t_np, t, atol=1e-12)
    # noisy data, zero-weight outliers: the weighted least-squares rotation of scipy's align_vectors
    qn = q + rng.normal(0, 0.003, q.shape)
    qn[:3] += 0.5
    w[:3] = 0.0
    r_np, t_np = baselines.kabsch(p, qn, w)
    wn = w / w.sum()
    pc, qc = wn @ p, wn @ qn
    ref, _ = Rotation.align_vectors(qn - qc, p - pc, weights=w)
    np.testing.assert_allclose(r_np, ref.as_matrix(), atol=1e-9)
    np.testing.assert_allclose(t_np, qc - ref.as_matrix() @ pc, atol=1e-9)
    assert np.linalg.det(r_np) > 0
    r_j, t_j = baselines.kabsch(jnp.asarray(p, jnp.float32), jnp.asarray(qn, jnp.float32), jnp.asarray(w, jnp.float32))
    np.testing.assert_allclose(np.asarray(r_j), r_np, atol=1e-4)
    np.testing.assert_allclose(np.asarray(t_j), t_np, atol=1e-4)


def test_heuristic_flow_fits_the_grasped_object_and_locates_progress_by_the_closest_step():
    from coil_jax.eval import baselines
    from coil_jax.policy.types import Observation, SpecBatch
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    tool0 = rng.uniform(-0.04, 0.04, (10, 3)) + np.array([0.5, 0.1, 0.05])  # grasped (slot 0)
    obj0 = rng.uniform(-0.02, 0.02, (3, 3)) + np.array([0.6, -0.1, 0.02])  # pushed object (slot 1)
    rots = [Rotation.from_euler("z", a, degrees=True).as_matrix() for a in (0, 15, 30, 45)]
    shifts = [np.array([0.0, -0.04 * j, 0.03 * j]) for j in range(4)]
    c = tool0.mean(0)
    tool = [(tool0 - c) @ r.T + c + s for r, s in zip(rots, shifts)]
    obj = [obj0 + np.array([0.05 * j ** 2, 0, 0]) for j in range(4)]  # moves, but not with the tool
    targets = np.stack([np.concatenate([a, b]) for a, b in zip(tool, obj)]).astype(np.float32)  # [4, 13, 3]
    spec = SpecBatch(targets=jnp.asarray(targets[None]), step_mask=jnp.ones((1, 4), bool),
                     keypoint_mask=jnp.ones((1, 13), bool))
    tcp = c + np.array([0.0, 0.0, 0.1])
    proprio = np.concatenate([np.zeros(8), tcp, [1, 0, 0], [0, -1, 0]]).astype(np.float32)[None]
    # the keypoints are near step 1 (a little past it): the next target is step 2
    u = targets[1] + np.float32(0.002)
    obs = Observation(points=jnp.zeros((1, 8, 3)), points_mask=jnp.ones((1, 8), bool),
                      keypoints=jnp.asarray(u[None]), proprio=jnp.asarray(proprio))
    extra = {"grasp_actions": jnp.zeros((1, 5, 10)), "fit_mask": jnp.asarray([[True] * 10 + [False] * 3])}
    for lookahead, target in ((0.0, 2), (0.08, 3)):  # the next step, or the first one >= lookahead away
        pol = baselines.HeuristicFlowPolicy(horizon=2, lookahead=lookahead)
        a = np.asarray(pol(obs, spec, None, 10, extra))[0, 0]
        r, t = baselines.kabsch(u[:10].astype(np.float64), targets[target, :10].astype(np.float64), np.ones(10))
        np.testing.assert_allclose(r, rots[target] @ rots[1].T, atol=1e-4)  # the tool's rotation from step 1
        np.testing.assert_allclose(a[:3], r @ tcp + t, atol=1e-4)
        np.testing.assert_allclose(a[3:6], r @ [1, 0, 0], atol=1e-4)
        np.testing.assert_allclose(a[6:9], r @ [0, -1, 0], atol=1e-4)
        assert a[9] == 1.0
    # a lost keypoint (held at its start by the tracker) is rejected as an outlier of the rigid fit
    u_lost = u.copy()
    u_lost[0] = targets[0, 0]
    a = np.asarray(pol(obs.replace(keypoints=jnp.asarray(u_lost[None])), spec, None, 10, extra))[0, 0]
    r, t = baselines.kabsch(u[1:10].astype(np.float64), targets[3, 1:10].astype(np.float64), np.ones(9))
    np.testing.assert_allclose(a[:3], r @ tcp + t, atol=1e-3)


def test_interface_policies_transform_inputs_and_share_one_traced_infer():
    from coil_jax.eval import baselines
    from coil_jax.policy.inference import LoadedPolicy
    from coil_jax.policy.types import Observation, SpecBatch

    traces = []

    def inner(params, obs, spec, keys):  # stands in for an InferFn: returns what the model would see
        traces.append(1)
        return {"u": obs.keypoints * params["scale"], "c": spec.targets}

    loaded = LoadedPolicy(params={"scale": jnp.float32(1.0)}, config=None, model_config=None, norm_stats={},
                          infer=inner)
    pols = {m: baselines.wrap_interface(loaded, m) for m in baselines.INTERFACES}
    assert len({id(p.infer) for p in pols.values()}) == 1  # one compiled rollout serves all interfaces
    rng = np.random.default_rng(0)
    kp = rng.uniform([0.3, -0.3, 0.0], [0.7, 0.3, 0.2], (2, 5, 3)).astype(np.float32)
    tg = rng.uniform([0.3, -0.3, 0.0], [0.7, 0.3, 0.2], (2, 4, 5, 3)).astype(np.float32)
    tcp = np.array([[0.5, 0.0, 0.2], [0.4, 0.1, 0.3]], np.float32)
    opening = np.array([0.085, 0.03], np.float32)
    proprio = np.zeros((2, 17), np.float32)
    proprio[:, 7], proprio[:, 8:11] = opening, tcp
    obs = Observation(points=jnp.zeros((2, 8, 3)), points_mask=jnp.ones((2, 8), bool), keypoints=jnp.asarray(kp),
                      proprio=jnp.asarray(proprio))
    spec = SpecBatch(targets=jnp.asarray(tg), step_mask=jnp.ones((2, 4), bool), keypoint_mask=jnp.ones((2, 5), bool))
    run = jax.jit(lambda prm, o, s: pols["coil"].infer(prm, o, s, None))
    out = {m: jax.tree_util.tree_map(np.asarray, run(p.params, obs, spec)) for m, p in pols.items()}
    assert len(traces) == 1
    cam = baselines.default_camera(0)
    proj = lambda x: baselines.image_coords(x, cam.K, cam.T_base_cam, cam.width, cam.height)
    np.testing.assert_array_equal(out["coil"]["u"], kp)
    np.testing.assert_array_equal(out["coil"]["c"], tg)
    np.testing.assert_allclose(out["object_flow_2d"]["u"], proj(kp), atol=1e-6)
    np.testing.assert_allclose(out["object_flow_2d"]["c"], proj(tg), atol=1e-6)
    assert np.all(out["object_flow_2d"]["c"][..., 2] == 0)  # depth dropped
    ee = baselines.ee_pseudo_points(tcp, opening, cam.K, cam.T_base_cam, cam.width, cam.height)
    np.testing.assert_allclose(out["ee_path_2d"]["u"], np.repeat(ee[:, None], 5, 1), atol=1e-6)
    np.testing.assert_allclose(ee[:, 2], [0.0, baselines.GRIPPER_SCALE * (1 - 0.03 / 0.085)], atol=1e-6)
    np.testing.assert_array_equal(out["ee_path_2d"]["c"], tg)  # its spec is built in the pseudo-space already
    with pytest.raises(ValueError, match="mode"):
        baselines.wrap_2d(loaded, "coil")


def test_2d_baseline_datasets_and_ee_path_specs(tmp_path):
    import os

    from coil_jax.data import dataset as ds
    from coil_jax.data.synthetic import make_synthetic_dataset
    from coil_jax.eval import baselines

    src = make_synthetic_dataset(str(tmp_path / "src"), num_episodes=4, T=12, N=16, M=4)
    cam = baselines.default_camera(0)
    a = ds.Dataset(src).load_all()
    obj = ds.Dataset(baselines.make_2d_dataset(src, str(tmp_path / "obj"), "object_flow_2d")).load_all()
    ee_root = baselines.make_2d_dataset(src, str(tmp_path / "ee"), "ee_path_2d")
    ee = ds.Dataset(ee_root).load_all()
    np.testing.assert_allclose(obj["keypoints"], baselines.image_coords(a["keypoints"], cam.K, cam.T_base_cam,
                                                                        cam.width, cam.height), atol=1e-6)
    np.testing.assert_array_equal(obj["visibility"], a["visibility"])
    np.testing.assert_array_equal(obj["actions"], a["actions"])
    assert ee["keypoints"].shape == a["keypoints"].shape[:2] + (1, 3) and ee["visibility"].all()
    np.testing.assert_allclose(ee["keypoints"][:, :, 0], baselines.ee_pseudo_points(
        a["tcp_pose"][..., :3], a["gripper"][..., 0], cam.K, cam.T_base_cam, cam.width, cam.height), atol=1e-6)
    # idempotent: a complete dataset is kept as it is
    mtime = os.path.getmtime(os.path.join(ee_root, "shard_00000.npz"))
    baselines.make_2d_dataset(src, ee_root, "ee_path_2d")
    assert os.path.getmtime(os.path.join(ee_root, "shard_00000.npz")) == mtime
    # evaluation: the oracle's TCP path and gripper, in the same pseudo-space, resampled to each spec's H
    from coil_jax.spec.spec import Spec

    T = 30
    tcp = np.stack([np.linspace([0.4, -0.1, 0.3], [0.6, 0.1, 0.1], T)] * 2)
    grip = np.stack([np.where(np.arange(T) < 15, 0.085, 0.02)] * 2)
    oracle = {"tcp": tcp, "gripper": grip, "length": np.array([T, 20])}
    specs = [Spec(targets=np.zeros((h, 2, 3)) + np.arange(2)[:, None] * 0.01, workspace=None) for h in (3, 7)]
    cond = baselines.ee_path_specs(oracle, specs)
    assert [s.targets.shape for s in cond] == [(3, 1, 3), (7, 1, 3)]
    full = baselines.ee_pseudo_points(tcp, grip, cam.K, cam.T_base_cam, cam.width, cam.height)
    np.testing.assert_allclose(cond[0].targets[[0, -1], 0], full[0, [0, T - 1]], atol=1e-9)
    np.testing.assert_allclose(cond[1].targets[-1, 0], full[1, 19], atol=1e-9)  # episode length respected
    assert cond[0].targets[0, 0, 2] == 0.0 and cond[0].targets[-1, 0, 2] > 0.15  # open, then closed


# ---------------------------------------------------------------------------------------------- MJX tasks
@pytest.fixture(scope="module")
def evaluators():
    from coil_jax.eval import rollout
    return {}, rollout


def _evaluator(evaluators, task):
    cache, rollout = evaluators
    if task not in cache:
        cache[task] = rollout.Evaluator(task)
    return cache[task]


def _oracle(evaluators, task):
    """(batch, oracle rollout) of `task`'s 3 scenes at seed 0, rolled out once per module: several tests look
    at the same episodes (read-only)."""
    cache, _ = evaluators
    if ("oracle", task) not in cache:
        ev = _evaluator(evaluators, task)
        batch = ev.make_batch(seed=0, num_envs=3)
        cache[("oracle", task)] = batch, ev.run_oracle(batch)
    return cache[("oracle", task)]


def _replay(evaluators):
    """(Medium specs, closed-loop replay of the oracle's actions) on pick_place's `_oracle` episodes, once per
    module (read-only)."""
    cache, _ = evaluators
    if "replay" not in cache:
        batch, oracle = _oracle(evaluators, "pick_place")
        specs = eval_specs.make_specs(oracle["keypoints"], oracle["length"], oracle["kp_slot"], "medium", seed=0)
        cache["replay"] = specs, _evaluator(evaluators, "pick_place").run_policy(
            batch, _REPLAY, specs, extra=jnp.asarray(oracle["actions"]))
    return cache["replay"]


@pytest.fixture(scope="module")
def synthetic_pick_place(evaluators, tmp_path_factory):
    """(data_dir, Evaluator): a synthetic dataset shaped like the small ablation preset's (ablate.ensure_data:
    64 points) and a pick_place evaluator with its settings, shared by the ablation and comparison pipelines
    so that their learned policies (one model config) share one compiled rollout."""
    from coil_jax.data.synthetic import make_synthetic_dataset

    _, rollout = evaluators
    data = make_synthetic_dataset(str(tmp_path_factory.mktemp("synthetic") / "data"), num_episodes=8, T=24,
                                  N=64, M=8)
    return data, rollout.Evaluator("pick_place", rollout.dataset_eval_config(data))


@pytest.mark.parametrize("task", ["sweeping", "pick_place", "place_beside", "place_front"])
def test_oracle_succeeds_on_most_episodes(evaluators, task):
    ev = _evaluator(evaluators, task)
    batch, out = _oracle(evaluators, task)
    # held-out assets only
    from franka_scene import assets as A
    kinds = batch.params.asset_kind[batch.params.active]
    assert all(A.KIND_NAMES[k] in A.EVAL_KINDS for k in kinds)
    assert out["keypoints"].shape == (3, ev.length, 48, 3)
    assert out["success"].sum() >= 2, (task, out["success"], out["parts"])
    # the diagnostic object_lift is the task object's highest rise, here from the recorded free-joint qpos
    # (frames before their action, as the monitor sees them; xpos lags qpos by one physics substep)
    from coil_jax.eval import tasks
    td = tasks.get_task(task)
    z = out["qpos"][:, :, ev.env.layout.slot_qpos_adr[td.obj] + 2]
    np.testing.assert_allclose(out["parts"]["object_lift"], (z - z[:, :1]).max(1), atol=3e-3)
    np.testing.assert_array_equal(out["parts"]["object_lifted"], out["parts"]["object_lift"] > 0.03)
    if task != "sweeping":  # the oracle carries the carrot; sweeping pushes it along the table
        assert out["parts"]["object_lifted"][out["success"]].all(), out["parts"]["object_lift"]
        # ... after its TCP reached the carrot (sweeping's TCP holds the brush, away from it)
        assert out["parts"]["object_reached"][out["success"]].all(), out["parts"]["object_reach"]
    # object_reach: the TCP's closest approach to the object's surface points, recomputed in numpy from the
    # recorded TCP (base frame) and the object's free-joint qpos (world frame) through the fixed base's pose
    import mujoco
    from scipy.spatial.transform import Rotation
    mj = ev.env.mj_model
    d = mujoco.MjData(mj)
    mujoco.mj_forward(mj, d)
    b_pos, b_rot = d.xpos[ev.base_body], d.xmat[ev.base_body].reshape(3, 3)

    def reach_of(slot):
        """[E, T]: the recorded TCP's distance to the slot's nearest surface point, and its free-joint pose."""
        adr = ev.env.layout.slot_qpos_adr[slot]
        pos, quat = out["qpos"][..., adr:adr + 3], out["qpos"][..., adr + 3:adr + 7]  # [E, T, 3], [E, T, 4]
        surf = np.asarray(batch.lab["surface_points"])[:, slot]  # [E, P, 3] body frame
        reach = np.empty(pos.shape[:2])
        for e in range(len(pos)):
            rot = Rotation.from_quat(quat[e][:, [1, 2, 3, 0]]).as_matrix()  # MuJoCo's (w, x, y, z); [T, 3, 3]
            pts_w = pos[e][:, None] + np.einsum("tij,pj->tpi", rot, surf[e])
            tcp_w = out["tcp"][e] @ b_rot.T + b_pos  # base -> world
            reach[e] = np.linalg.norm(pts_w - tcp_w[:, None], axis=-1).min(-1)
        return reach, pos, quat

    reach_t, pos, quat = reach_of(td.obj)
    np.testing.assert_allclose(out["parts"]["object_reach"], reach_t.min(1), atol=3e-3)
    np.testing.assert_array_equal(out["parts"]["object_reached"], out["parts"]["object_reach"] < 0.025)
    # close_near / grip_frames: frames commanded closed (g >= 0.9) within 2.5 cm of the object, and those of them
    # whose fingers stalled (moved < 1 mm since the previous frame) more than 5 mm wider than the commanded opening
    # (85 mm x (1 - g)); from the recorded actions, openings and per-frame reach
    g = out["actions"][..., 9]
    near_closed = (g >= 0.9) & (reach_t < 0.025)
    opening = out["gripper"]
    stalled = (opening > 0.085 * (1 - np.clip(g, 0, 1)) + 0.005) & \
        (np.abs(np.diff(opening, axis=1, prepend=np.inf)) < 0.001)
    close_near, grip = near_closed.sum(1), (near_closed & stalled).sum(1)
    # reach agrees to ~3 mm (xpos lags qpos by a substep): frames at the 2.5 cm boundary may flip
    boundary = (np.abs(reach_t - 0.025) < 3e-3).sum(1)
    assert (np.abs(out["parts"]["close_near"] - close_near) <= boundary).all(), (out["parts"]["close_near"], close_near)
    assert (np.abs(out["parts"]["grip_frames"] - grip) <= boundary).all(), (out["parts"]["grip_frames"], grip)
    np.testing.assert_array_equal(out["parts"]["object_gripped"], out["parts"]["grip_frames"] >= 3)
    # last_hold_frame / held_at_end: the last of those stalled frames (-1: none) and whether it is the last frame;
    # the oracle lets go at its release keyframe and the episode runs on past it
    held = near_closed & stalled
    last = np.where(held.any(1), held.shape[1] - 1 - np.argmax(held[:, ::-1], 1), -1)
    np.testing.assert_array_equal(out["parts"]["held_at_end"], held[:, -1])
    ok = out["success"]
    np.testing.assert_array_equal(out["parts"]["last_hold_frame"][ok], last[ok])
    assert not out["parts"]["held_at_end"][ok].any()
    if task != "sweeping":
        from coil_jax.eval import oracle as oracle_lib
        opens = int(oracle_lib._key_times(oracle_lib.PICK_TIMES)[6])  # the release segment's start
        assert ((out["parts"]["last_hold_frame"][ok] > opens - 5) & (out["parts"]["last_hold_frame"][ok] < opens)).all(), \
            (out["parts"]["last_hold_frame"], opens)
    else:  # its hand holds the brush, never the carrot
        assert (out["parts"]["last_hold_frame"] == -1).all()
    # grasp_tilt: at the first of those frames, the angle between the TCP's closing axis (y; MuJoCo's forward
    # kinematics of the recorded qpos) and the plane normal to the object's grasp axis (from its free-joint quat)
    tilt = out["parts"]["grasp_tilt"]
    np.testing.assert_array_equal(np.isnan(tilt), out["parts"]["close_near"] == 0)
    axis_b = np.asarray(batch.lab["grasp_axis"])[:, td.obj]
    for e in np.flatnonzero(near_closed.any(1) & (out["parts"]["close_near"] > 0)):
        t = int(np.argmax(near_closed[e]))
        d.qpos[:] = out["qpos"][e, t]
        mujoco.mj_kinematics(mj, d)
        y = d.site_xmat[ev.tcp_site].reshape(3, 3)[:, 1]
        a = Rotation.from_quat(quat[e, t][[1, 2, 3, 0]]).as_matrix() @ axis_b[e]
        # the hand is still while it closes: a frame's shift at the 2.5 cm boundary moves the angle little
        assert abs(tilt[e] - np.degrees(np.arcsin(min(abs(y @ a), 1.0)))) < 2.0, (e, t, tilt[e])
        # grasp_turn / start_tilt: against the closing axis at the episode's start (the batch's settled qpos)
        y = y.copy()  # a view of d.site_xmat, which the next forward kinematics overwrites
        d.qpos[:] = np.asarray(batch.state.data.qpos)[e]
        mujoco.mj_kinematics(mj, d)
        y0 = d.site_xmat[ev.tcp_site].reshape(3, 3)[:, 1]
        assert abs(out["parts"]["grasp_turn"][e] - np.degrees(np.arccos(min(abs(y @ y0), 1.0)))) < 2.0, e
        assert abs(out["parts"]["start_tilt"][e] - np.degrees(np.arcsin(min(abs(y0 @ a), 1.0)))) < 2.0, e
    for k in ("grasp_turn", "start_tilt"):
        np.testing.assert_array_equal(np.isnan(out["parts"][k]), np.isnan(tilt))
    # the carry: frames whose object origin rose > 3 cm, the horizontal distance of its box centre from the goal
    # (the bin's interior centre, or the goal on the table for place_beside / place_front) over them, recomputed
    # from the recorded free-joint qpos of the object and the bin
    bounds = np.asarray(batch.lab["bounds"])[:, td.obj]              # [E, 2, 3] body frame
    c_adr = ev.env.layout.slot_qpos_adr[td.cont]
    interior = np.asarray(batch.lab["interior_center"])[:, td.cont]  # [E, 3] container frame
    for e in range(len(pos)):
        rot = Rotation.from_quat(quat[e][:, [1, 2, 3, 0]]).as_matrix()
        center = pos[e] + rot @ bounds[e].mean(0)                     # [T, 3]
        if td.goal == "beside":
            goal_xy = np.broadcast_to(np.asarray(batch.info["goal"])[e, :2], (len(center), 2))
        else:
            c_rot = Rotation.from_quat(out["qpos"][e][:, c_adr + 3:c_adr + 7][:, [1, 2, 3, 0]]).as_matrix()
            goal_xy = (out["qpos"][e][:, c_adr:c_adr + 3] + c_rot @ interior[e])[:, :2]
        dist = np.linalg.norm(center[:, :2] - goal_xy, axis=-1)
        rise = z[e] - z[e, 0]
        up = rise > 0.03
        near = (np.abs(rise - 0.03) < 3e-3).sum()  # frames at the 3 cm boundary may flip (xpos lags qpos)
        assert abs(int(out["parts"]["carry_frames"][e]) - up.sum()) <= near, (e, out["parts"]["carry_frames"][e])
        if not up.any():
            assert np.isnan(out["parts"]["carry_goal_dist"][e]) or near, e
            continue
        assert abs(out["parts"]["carry_goal_dist"][e] - dist[up].min()) < 5e-3, (e, dist[up].min())
        # the last lifted frame; a flipped boundary frame moves it one frame, where the object moves little
        last = np.flatnonzero(up)[-1]
        assert abs(out["parts"]["drop_goal_dist"][e] - dist[last]) < 1.5e-2, (e, dist[last])
    if task in ("pick_place", "place_beside", "place_front"):  # the oracle sets the carrot down at its goal
        half = np.asarray(batch.lab["interior_half"])[0, td.cont, :2]
        tol = tasks.PLACE_TOL + 0.02 if td.goal == "beside" else np.linalg.norm(half)
        assert (out["parts"]["drop_goal_dist"][out["success"]] < tol).all(), (out["parts"]["drop_goal_dist"], tol)
        assert (out["parts"]["goal_dist"][out["success"]] <= tol).all(), out["parts"]["goal_dist"]
    if task != "sweeping":  # the oracle closes on the carrot and holds it: many stalled frames, not a few
        assert (out["parts"]["grip_frames"][out["success"]] >= 10).all(), out["parts"]["grip_frames"]
        assert (tilt[out["success"]] < 5.0).all(), tilt  # an antipodal grasp across the grasp axis
    else:  # its hand holds the brush, away from the carrot
        assert not out["parts"]["object_gripped"].any(), out["parts"]["grip_frames"]
        # ... and the brush's terms (tool_*) say so: reached (numpy, as above), gripped for many frames, closed across
        # its handle inside the annotated grasp region, and let go before the end
        p = out["parts"]
        reach_tool, _, _ = reach_of(td.tool)
        np.testing.assert_allclose(p["tool_reach"], reach_tool.min(1), atol=3e-3)
        assert p["tool_reached"][ok].all() and (p["tool_grip_frames"][ok] >= 10).all(), p["tool_grip_frames"]
        assert (p["tool_grasp_tilt"][ok] < 5.0).all(), p["tool_grasp_tilt"]
        assert (p["tool_grasp_slide"][ok] < 0.005).all(), p["tool_grasp_slide"]
        assert not p["tool_held_at_end"][ok].any() and (p["tool_last_hold_frame"][ok] > 0).all()
    # the success check is not trivially true: the initial scene is not a success
    ok0, _ = jax.vmap(lambda st, lb, g: ev_success_now(ev, td, st, lb, g))(batch.state, batch.lab,
                                                                          batch.info["goal"])
    assert not np.asarray(ok0).any()


def test_task_lengths_leave_time_past_the_collectors_release():
    """A policy paced like its training data opens the gripper when the collector's primitive did: every task's
    episode runs >= 1.5 s (30 control steps of 0.05 s) past that, and past the oracle's whole plan."""
    from coil_jax.data import primitives as prim
    from coil_jax.eval import oracle, tasks

    ph = prim.default_phases()
    # the step at which each primitive's release segment (gripper open) starts
    opens_6dof = prim.key_times(ph, prim.RANDOM_6DOF)[prim.K6_RELEASE - 1]
    opens_tool = prim.key_times(ph, prim.TOOL_USE)[prim.KT_RELEASE - 1]
    assert 0 < opens_6dof < prim.episode_length(ph, prim.RANDOM_6DOF) and 0 < opens_tool
    for name, td in tasks.TASK_DEFS.items():
        data_opens = opens_tool if td.goal == "sweep" else opens_6dof
        assert td.length >= data_opens + 30, (name, td.length, data_opens)
        assert td.length >= oracle.plan_end(td) + 5, (name, td.length)


def test_evaluate_refuses_a_negative_episode_length_and_an_unknown_preparation(tmp_path):
    from experiments import evaluate

    with pytest.raises(ValueError, match=r"--episode_length: expected an integer >= 1 .* got -3"):
        evaluate.run("random", "pick_place", ["sparse"], 1, 1, 0, str(tmp_path), episode_length=-3)
    with pytest.raises(ValueError, match=r"--prepare: expected one of .*'compile'.* got 'compiled'"):
        evaluate.run("random", "pick_place", ["sparse"], 1, 1, 0, str(tmp_path), prepare="compiled")


def ev_success_now(ev, td, st, lb, goal):
    from coil_jax.eval import tasks
    slot_pos, slot_rot, _, _ = ev._poses(st.data)
    return tasks.success(td, slot_pos, slot_rot, slot_pos, tasks.init_monitor(), lb, goal, st.nan)


class _Replay:
    """Replays the actions given as `extra` ([E, T, 10]) open loop (a policy with takes_step); blind to its
    observation and spec. One instance serves every test (one compiled rollout per evaluator)."""

    takes_step = True

    def __init__(self, horizon):
        self.horizon = horizon

    def __call__(self, obs, spec, keys, t, extra):
        idx = jnp.clip(t + jnp.arange(self.horizon), 0, extra.shape[1] - 1)
        return extra[:, idx]


_REPLAY = _Replay(8)


class _CountingReplay(_Replay):
    """_Replay counting its traces: each is a compilation of the rollout that calls it."""

    def __init__(self, horizon):
        super().__init__(horizon)
        self.traces = 0

    def __call__(self, obs, spec, keys, t, extra):
        self.traces += 1
        return super().__call__(obs, spec, keys, t, extra)


def test_a_prepared_evaluation_neither_rolls_out_the_oracle_nor_compiles(evaluators, tmp_path, monkeypatch):
    """prepare_evaluation stores the oracle's rollouts where evaluate_policy reads them and compiles the policy's
    rollout; the evaluation after it then runs no oracle and traces nothing (the replay of the oracle's own
    actions scores every episode the oracle solved)."""
    from coil_jax.eval import rollout

    ev = _evaluator(evaluators, "pick_place")
    _, oracle = _oracle(evaluators, "pick_place")  # the same scenes (seed 0, 3 envs), before run_oracle is patched
    policy = _CountingReplay(8)
    kw = dict(granularity="sparse", episodes=3, num_envs=3, seed=0, cache_dir=str(tmp_path), policy_id="prepared",
              extra_fn=lambda o, specs: jnp.asarray(o["actions"]))
    with pytest.raises(ValueError, match="cache_dir"):
        rollout.prepare_evaluation(ev, policy, **{**kw, "cache_dir": None})
    times = rollout.prepare_evaluation(ev, policy, **kw)
    assert policy.traces == 1 and times["oracle"] > 0 and times["compile"] > 0
    assert len(list(tmp_path.glob("oracle_pick_place_*.npz"))) == 1
    monkeypatch.setattr(ev, "run_oracle", lambda *a, **k: pytest.fail("the prepared oracle was rolled out again"))
    res = rollout.evaluate_policy(ev, policy, **kw)
    assert policy.traces == 1
    s = res["summary"]
    assert s["time_s"]["oracle"] == 0.0 and s["time_s"]["policy"] > 0
    np.testing.assert_array_equal(res["oracle_success"], oracle["success"])
    assert s["oracle_successes"] >= 1 and s["success_rate"] == 1.0


@pytest.mark.parametrize("fresh", [True, False], ids=["fresh_caches", "history"])
def test_a_rollout_lowers_to_the_same_module_whatever_was_traced_before(evaluators, monkeypatch, fresh):
    """The persistent compilation cache keys a program by its lowered module. The evaluator's first trace of a
    rollout starts from empty tracing caches (fresh_trace_caches), so the module is the same after other traces
    (here the oracle's rollout, as in an evaluation that rolls out its oracle first): a program compiled by
    another process (--prepare=compile, or a training run's ablation) serves it. Without the clearing the
    history changes the module (the "history" case: the check that this test can fail)."""
    from coil_jax.eval import rollout

    if not fresh:
        monkeypatch.setattr(rollout, "fresh_trace_caches", lambda: None)
    ev = _evaluator(evaluators, "pick_place")
    batch, oracle = _oracle(evaluators, "pick_place")
    specs = eval_specs.make_specs(oracle["keypoints"], oracle["length"], oracle["kp_slot"], "sparse", seed=0)

    def module(pid):
        program, args, _ = ev._policy_call(batch, _Replay(8), specs, policy_id=pid,
                                           extra=jnp.asarray(oracle["actions"]))
        text = program.lower(*args).as_text(debug_info=False)
        ev._policy_cache.pop(pid)
        return text

    first = module(("module", 1))
    # other traces between the two: the oracle's rollout, lowered without clearing the caches first
    ev._oracle.fn.lower(batch.state, batch.lab, batch.info, jax.random.key(1), observe=True)
    second = module(("module", 2))
    assert (second == first) == fresh


def _pick_place_success_np(ev, batch, m, qpos_frames, e, tol=0.003):
    """pick_place's success at each of env e's recorded states qpos_frames [F, nq], in numpy: [F] of True /
    False, or None within tol of a bound."""
    import mujoco

    from coil_jax.eval import tasks

    d = mujoco.MjData(m)
    ids = np.asarray(ev.env.layout.slot_body_ids)

    def poses(q):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        b, R = d.xpos[ev.base_body], d.xmat[ev.base_body].reshape(3, 3)
        return (d.xpos[ids] - b) @ R, np.einsum("ji,sjk->sik", R, d.xmat[ids].reshape(-1, 3, 3))

    start, _ = poses(np.asarray(batch.state.data.qpos)[e])
    lab = {k: np.asarray(v)[e] for k, v in batch.lab.items()}
    o, c = 0, tasks.CONT0
    h = lab["interior_half"][c]
    out = []
    for q in qpos_frames:
        pos, rot = poses(q)
        centre = pos[o] + rot[o] @ lab["bounds"][o].mean(0)
        local = rot[c].T @ (centre - pos[c]) - lab["interior_center"][c]
        # signed slack of each bound (> 0 inside) and of the bin's 2 cm
        slack = np.array([h[0] - abs(local[0]), h[1] - abs(local[1]), h[2] - local[2], local[2] + h[2] + 0.01,
                          0.02 - np.linalg.norm(pos[c, :2] - start[c, :2])])
        out.append(None if (np.abs(slack) < tol).any() else bool((slack > 0).all()))
    return out


def test_policy_rollout_replaying_the_oracle_reproduces_success_and_low_tracking_error(evaluators, tmp_path):
    ev = _evaluator(evaluators, "pick_place")
    batch, oracle = _oracle(evaluators, "pick_place")
    specs, res = _replay(evaluators)
    np.testing.assert_array_equal(res["success"], oracle["success"])
    ok = res["success"]
    assert ok.any()
    # the executed keypoints are the oracle's (same actions, same deterministic physics) and the spec came
    # from them: the ordered-matching error is only the arc-length resampling's interpolation error
    assert res["tracking_error"][ok].max() < 0.01
    # ...and it reaches the moving keypoints' targets in order, where holding still reaches few
    assert res["progress"][ok].min() > 0.9 and (res["progress_hold"][ok] < 0.5).all()
    # a learned policy is refused specs beyond its trained range before anything runs (inside the compiled
    # rollout infer cannot see the valid sizes)
    from coil_jax.policy.inference import random_policy

    small = random_policy()
    small.model_config.trained_h_max, small.model_config.trained_k_max = 16, 8
    dense = eval_specs.make_specs(oracle["keypoints"], oracle["length"], oracle["kp_slot"], "dense")
    with pytest.raises(ValueError, match=r"specs: 32 valid spec steps \(H\) exceeds 16"):
        ev.run_policy(batch, small, dense)
    assert res["tracked"].shape == res["keypoints"].shape == (3, ev.length, 32, 3)
    # success had the episode ended after each chunk, against numpy on the recorded states: the carrot's
    # centre inside the bin's interior box and the bin moved < 2 cm (frames within 3 mm of a bound skipped:
    # MJX's body poses lag qpos by the step's last substep)
    from coil_jax.data import render

    by = res["success_by_step"]
    np.testing.assert_array_equal(res["success_steps"], 8 * np.arange(1, ev.length // 8 + 1))
    np.testing.assert_array_equal(by[:, -1], res["success"])
    compared = 0
    for e in range(3):
        m = render.episode_model(ev.env.mj_model, ev.env.rows, res["scene_fields"], e)
        frames = [res["qpos_end"][e] if f == ev.length else res["qpos"][e, f] for f in res["success_steps"]]
        want = _pick_place_success_np(ev, batch, m, frames, e)
        for c, w in enumerate(want):
            if w is not None:
                compared += 1
                assert by[e, c] == w, (e, c, w)
    assert compared >= 50  # of 60
    assert not by[:, 0].any()  # the carrot starts on the table (its end: by[:, -1] above)
    # the tracker is noisy but close to the truth while visible
    vis = res["visible"] & np.asarray(res["spec_keypoint_mask"])[:, None, :]
    err = np.linalg.norm(res["tracked"] - res["keypoints"], axis=-1)[vis]
    assert 0.001 < err.mean() < 0.02
    # the records replay in MuJoCo: qpos[:, t] is frame t's state (the TCP recorded at t, up to the one physics
    # substep of motion by which MuJoCo's positions lag qpos after mj_step), the scene rows
    # rebuild each env's model; and the video of an episode renders (skipped without an OpenGL context)
    import mujoco

    assert res["qpos"].shape == (3, ev.length, ev.env.mj_model.nq)
    for e in range(3):
        m = render.episode_model(ev.env.mj_model, ev.env.rows, res["scene_fields"], e)
        d = mujoco.MjData(m)
        for t in (0, ev.length // 2, ev.length - 1):
            d.qpos[:] = res["qpos"][e, t]
            mujoco.mj_kinematics(m, d)
            # the lag: one substep of the arm's motion, bounded by twice the last control step's share
            lag = np.linalg.norm(res["tcp"][e, t] - res["tcp"][e, max(t - 1, 0)]) / ev.env.n_substeps
            np.testing.assert_allclose(d.site_xpos[ev.tcp_site] - d.xpos[ev.base_body], res["tcp"][e, t],
                                       atol=1e-3 + 2 * lag)
    if render.gl_error() is None:
        import imageio.v3 as iio

        from experiments.evaluate import save_video

        path = save_video(str(tmp_path / "ep0.gif"), res, 0, stride=ev.length // 2, env=ev.env, camera="cam_left")
        frames = iio.imread(path)
        assert frames.shape[0] == 2 and frames.shape[-1] == 3 and frames[0].std() > 10


def test_policy_rollout_ends_at_a_task_length_inside_the_last_chunk(evaluators):
    """Sweeping's 170 steps are not a multiple of the 8 executed per chunk: the policy rollout executes 170, as
    the oracle does, not 22 chunks' 176 (the last chunk's steps past the episode change nothing)."""
    ev = _evaluator(evaluators, "sweeping")
    assert ev.length % ev.config.n_exec != 0
    batch, oracle = _oracle(evaluators, "sweeping")
    specs = eval_specs.make_specs(oracle["keypoints"], oracle["length"], oracle["kp_slot"], "sparse")
    res = ev.run_policy(batch, _REPLAY, specs, extra=jnp.asarray(oracle["actions"]))
    assert res["qpos"].shape == (3, ev.length, ev.env.mj_model.nq) and res["keypoints"].shape[1] == ev.length
    n = ev.config.n_exec
    assert res["success_steps"][-1] == ev.length and res["success_steps"][-2] == ev.length // n * n
    np.testing.assert_array_equal(res["success"], oracle["success"])
    np.testing.assert_array_equal(res["success_by_step"][:, -1], res["success"])
    # the same actions from the same state: the end state is the oracle's after its 170th action
    np.testing.assert_allclose(res["qpos_end"], oracle["qpos_end"], atol=1e-4)
    np.testing.assert_allclose(res["actions"], oracle["actions"], atol=1e-6)


def test_place_front_shares_pick_place_scenes_so_only_the_spec_tells_the_tasks_apart(evaluators):
    """place_front: pick_place's scenes and keypoints, another goal; a spec-blind policy cannot tell them apart."""
    from coil_jax.eval import tasks

    pp, pf = _evaluator(evaluators, "pick_place"), _evaluator(evaluators, "place_front")
    (bp, op), (bf, of) = _oracle(evaluators, "pick_place"), _oracle(evaluators, "place_front")
    for f in ("qpos", "active", "asset_kind", "surface_points", "geom_size", "seed"):
        np.testing.assert_array_equal(getattr(bp.params, f), getattr(bf.params, f), err_msg=f)
    for k in ("kp_slot", "kp_local"):
        np.testing.assert_array_equal(bp.info[k], bf.info[k], err_msg=k)
    np.testing.assert_array_equal(bp.state.data.qpos, bf.state.data.qpos)  # settled alike
    # the goals: inside the bin (at its wall top) vs on the table 6 cm beyond its -x wall, in the bin's frame
    gp, gf = np.asarray(bp.info["goal"]), np.asarray(bf.info["goal"])
    adr = pp.env.layout.slot_qpos_adr[tasks.CONT0]
    bin_xy, bin_quat = bp.params.qpos[:, adr:adr + 2], bp.params.qpos[:, adr + 3:adr + 7]
    yaw = 2 * np.arctan2(bin_quat[:, 3], bin_quat[:, 0])  # the bins are only yawed
    from franka_scene import scene as scene_lib

    hx = bp.params.geom_size[:, scene_lib.N_OBJ * scene_lib.OBJ_GEOMS, 0]  # cont0's floor: [hx, hy, wall]
    rot = np.stack([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]).transpose(2, 0, 1)  # [E, 2, 2]
    local = np.einsum("eji,ej->ei", rot, gf[:, :2] - bin_xy)  # R^T (goal - bin)
    np.testing.assert_allclose(local, np.stack([-(hx + tasks.BESIDE_GAP), np.zeros(3)], 1), atol=1e-5)
    assert (gf[:, 2] == 0).all() and (gp[:, 2] > 0.05).all()
    assert op["success"].all() and of["success"].sum() >= 2
    # the specs share their keypoints and c[0]; their last targets lie apart (bin vs table)
    sp, rp = _replay(evaluators)  # pick_place's Medium specs and its replay of the oracle's actions
    sf = eval_specs.make_specs(of["keypoints"], of["length"], of["kp_slot"], "medium", seed=0)
    for a, b in zip(sp, sf):
        np.testing.assert_allclose(a.targets[0], b.targets[0], atol=1e-6)
        assert np.linalg.norm(a.targets[-1] - b.targets[-1], axis=-1).mean() > 0.1
    # a spec-blind policy (pick_place's oracle actions replayed) rolls out identically in both tasks, tracker
    # noise included (the rollout keys depend on the batch seed, not on the task), and succeeds only in one
    rf = pf.run_policy(bf, _REPLAY, sf, extra=jnp.asarray(op["actions"]))
    for k in ("qpos", "keypoints", "tracked", "tcp"):
        np.testing.assert_array_equal(rp[k], rf[k], err_msg=k)
    assert rp["success"].all() and not rf["success"].any()


def test_task_demos_are_the_oracles_rollouts_in_the_dataset_schema(evaluators, tmp_path):
    """coil_jax.eval.demos: the oracle's successful rollouts, observed as the collector observes, train-ready."""
    import os

    import mujoco

    from coil_jax.data import dataset as ds
    from coil_jax.data import render
    from coil_jax.eval import demos
    from coil_jax.spec.spec import POINT_CLOUD_CROP
    from coil_jax.train.sampler import Sampler

    cfg = demos.default_config()
    cfg.tasks, cfg.out_dir = ("pick_place", "sweeping"), str(tmp_path / "d")
    cfg.num_envs, cfg.num_shards, cfg.points_every = 3, 1, 2
    with pytest.raises(ValueError, match="points_every: expected an integer >= 1"):
        demos.DemoCollector(_with(cfg, points_every=0))
    with pytest.raises(ValueError, match="tasks: expected names from .* got 'folding'"):
        demos.DemoCollector(_with(cfg, tasks=("pick_place,folding",)))
    # --config.tasks=pick_place,place_beside arrives as one comma-separated name
    assert demos.task_list(_with(cfg, tasks=("pick_place, place_beside",))) == ("pick_place", "place_beside")
    writer = demos.collect_demos(cfg, progress=False)
    d = ds.Dataset(cfg.out_dir)  # validates the schema
    a = d.load_shard(0)
    info = writer.meta["shards"][0]["info"]
    assert info["attempts"] == {"random_6dof": 3} and d.num_episodes == info["success"]["random_6dof"] >= 2
    # shard 0 is pick_place's (PICK_LENGTH frames), padded with its last frame to sweeping's longer SWEEP_LENGTH
    from coil_jax.eval.tasks import PICK_LENGTH as TP, SWEEP_LENGTH as TS
    assert TS > TP
    assert d.metadata["demos"]["tasks"] == ["pick_place", "sweeping"] and d.dims["M"] == 48 and d.dims["T"] == TS
    assert (a["length"] == TP).all() and (a["primitive"] == 0).all()
    for k in ("actions", "keypoints", "qpos", "points"):
        np.testing.assert_array_equal(a[k][:, TP:], np.repeat(a[k][:, TP - 1:TP], TS - TP, 1))
    a = {k: (v[:, :TP] if ds.ALL_FIELDS[k].shape[1:2] == ("T",) else v) for k, v in a.items()}
    # the same scenes and plans as the evaluator's oracle without observations: the same actions and tracks
    ev = _evaluator(evaluators, "pick_place")
    batch = ev.make_batch(demos.shard_seed(cfg.seed, 0), 3)
    oracle = ev.run_oracle(batch)
    keep = np.nonzero(oracle["success"])[0]
    np.testing.assert_allclose(a["actions"], oracle["actions"][keep], atol=1e-5)
    np.testing.assert_allclose(a["keypoints"], oracle["keypoints"][keep], atol=1e-5)
    np.testing.assert_array_equal(a["seed"], batch.params.seed[keep])
    # demo scenes are not evaluation scenes (evaluation batch seeds are 1000 * seed + i)
    assert not np.isin(a["seed"], ev.make_batch(0, 3).params.seed).any()
    # proprioception against MuJoCo's kinematics at the recorded qpos (positions lag qpos by one substep)
    for e in range(d.num_episodes):
        m = render.episode_model(ev.env.mj_model, ev.env.rows, {k: a[ds.SCENE_PREFIX + k] for k in ds.SCENE_ROW_FIELDS},
                                 e)
        md = mujoco.MjData(m)
        for t in (0, 60, 119):
            md.qpos[:] = a["qpos"][e, t]
            mujoco.mj_kinematics(m, md)
            np.testing.assert_allclose(md.site_xpos[ev.tcp_site] - md.xpos[ev.base_body], a["tcp_pose"][e, t, :3],
                                       atol=2e-3)
            q = np.empty(4)
            mujoco.mju_mat2Quat(q, md.site_xmat[ev.tcp_site])
            assert abs(abs(q @ a["tcp_pose"][e, t, 3:]) - 1) < 1e-3
    np.testing.assert_array_equal(a["joint_pos"], a["qpos"][..., :7])
    # the clouds: held for points_every frames, inside the crop, and the carrot is lifted in them
    np.testing.assert_array_equal(a["points"][:, 1], a["points"][:, 0])
    assert not np.array_equal(a["points"][:, 2], a["points"][:, 0])
    p, mk = a["points"].astype(np.float32), a["points_mask"]
    assert mk.mean() > 0.9
    assert (p[mk] >= np.asarray(POINT_CLOUD_CROP.lo) - 1e-3).all() and (p[mk] <= np.asarray(POINT_CLOUD_CROP.hi) + 1e-3).all()
    assert 0.2 < a["visibility"].any(-1).mean() < 1.0
    # the trainer's sampler reads it
    b = Sampler.from_dataset(cfg.out_dir, batch_size=4, action_horizon=16, seed=0).batch(0)
    assert b["points"].shape == (4, 1024, 3) and b["actions"].shape == (4, 16, 10)
    # a rerun resumes: nothing is rolled out again
    before = os.path.getmtime(os.path.join(cfg.out_dir, "shard_00000.npz"))
    demos.collect_demos(cfg, progress=False)
    assert os.path.getmtime(os.path.join(cfg.out_dir, "shard_00000.npz")) == before


def _with(cfg, **kw):
    c = cfg.copy_and_resolve_references()
    c.update(kw)
    return c


# ---------------------------------------------------------------------------------------------- ablation
@pytest.mark.slow
def test_ablate_small_pipeline_and_resumability(tmp_path, synthetic_pick_place):
    from coil_jax.eval.metrics import wilson_interval
    from experiments import ablate
    from experiments.configs import ablate_small

    cfg = ablate_small.get_config()
    cfg.workdir = str(tmp_path / "ablate")
    cfg.variants = ("full", "no_keypoint_noise")  # one architecture: one compiled policy rollout
    cfg.granularities = ("sparse", "dense")
    cfg.task = "pick_place"  # the pipeline is task-agnostic; a shared evaluator of this task (the comparison's)
    cfg.episodes, cfg.num_envs = 3, 3
    _, ev = synthetic_pick_place
    # a caller's evaluator serves only runs with its settings: here another episode length or another task
    with pytest.raises(ValueError, match=r"evaluator: built with other settings than this run's: "
                                         r"episode_length=None \(this run: 40\)"):
        ablate.run(_with(cfg, episode_length=40), log=lambda s: None, evaluator=ev)
    with pytest.raises(ValueError, match="evaluator: built for task 'pick_place', not 'sweeping'"):
        ablate.run(_with(cfg, task="sweeping"), log=lambda s: None, evaluator=ev)
    logs = []
    rows = ablate.run(cfg, log=logs.append, evaluator=ev)
    assert ev._policy_cache  # the rollouts ran on the evaluator given
    assert [r["variant"] for r in rows] == ["full", "no_keypoint_noise"]
    for r in rows:
        assert set(r["per_granularity"]) == {"sparse", "dense"}
        assert 0.0 <= r["success_rate"] <= 100.0
        assert r["per_granularity"]["sparse"]["n"] >= 1  # the oracle succeeded on the episode batch
        per = r["per_granularity"].values()
        assert r["successes"] == sum(s["successes"] for s in per) and r["episodes"] == sum(s["n"] for s in per)
        lo, hi = wilson_interval(r["successes"], r["episodes"])
        np.testing.assert_allclose(r["ci95"], (100 * lo, 100 * hi))
        assert r["ci95"][0] <= 100 * r["successes"] / r["episodes"] <= r["ci95"][1]
    for f in ("ablation.csv", "ablation.json", "ablation.png"):
        assert (tmp_path / "ablate" / f).exists()
    assert any(l.startswith("train ") for l in logs) and any(l.startswith("evaluate ") for l in logs)
    table = logs[-1]
    assert "COIL (Full Method)" in table and "82%" in table
    # a rerun trains and evaluates nothing; with every result stored it does not even look for checkpoints
    logs2 = []
    rows2 = ablate.run(cfg, log=logs2.append)
    assert not any(l.startswith("train ") or l.startswith("evaluate ") for l in logs2)
    assert sum(l.startswith("stored ") for l in logs2) == 2
    assert [r["success_rate"] for r in rows2] == [r["success_rate"] for r in rows]
    # one granularity missing: that variant's finished checkpoint is reused and only that result evaluated
    (tmp_path / "ablate" / "results" / "no_keypoint_noise_dense.json").unlink()
    logs3 = []
    rows3 = ablate.run(cfg, log=logs3.append, evaluator=ev)
    assert [l.split()[:2] for l in logs3 if l.startswith(("stored ", "reuse ", "train ", "evaluate "))] == [
        ["stored", "full:"], ["reuse", str(tmp_path / "ablate" / "no_keypoint_noise")],
        ["evaluate", "no_keypoint_noise"]]
    assert [r["success_rate"] for r in rows3] == [r["success_rate"] for r in rows]  # the same scenes and policy
    # only the results travel (a GPU session's checkpoints go back with its machine): nothing is retrained
    import shutil

    for v in cfg.variants:
        shutil.rmtree(tmp_path / "ablate" / v)
    logs4 = []
    rows4 = ablate.run(cfg, log=logs4.append, evaluator=ev)
    assert not any(l.startswith("train ") or l.startswith("evaluate ") for l in logs4)
    assert [r["success_rate"] for r in rows4] == [r["success_rate"] for r in rows]


def test_ablate_evaluates_no_variant_whose_training_was_stopped_mid_schedule(tmp_path, monkeypatch):
    """A stage's timeout (SIGTERM) checkpoints the training and returns; the variant must then not be evaluated
    (its results would be stored as the variant's), and the command's rerun resumes it."""
    import ml_collections
    import coil_jax.train.loop as loop
    from experiments import ablate

    monkeypatch.setattr(loop, "train", lambda config, workdir: {"stopped_at": 7})
    with pytest.raises(SystemExit, match=r"training stopped at step 7 of 10 \(checkpointed\); rerun"):
        ablate.ensure_trained(ml_collections.ConfigDict({"num_steps": 10}), str(tmp_path / "v"), log=lambda s: None)
    monkeypatch.setattr(loop, "train", lambda config, workdir: {"stopped_at": None})
    assert ablate.ensure_trained(ml_collections.ConfigDict({"num_steps": 10}), str(tmp_path / "v"),
                                 log=lambda s: None) == str(tmp_path / "v" / "checkpoints")


def test_evaluator_keeps_only_its_most_recent_policy_programs():
    """The compiled-rollout cache is least-recently-used with a bound: a long ablation or comparison on a
    CPU would otherwise hold every policy's XLA kernels (memory maps) until the process hits the cap."""
    import collections
    import types
    from coil_jax.eval import rollout

    with pytest.raises(ValueError, match="max_policy_programs"):
        rollout.Evaluator("pick_place", max_policy_programs=0)
    ev = types.SimpleNamespace(_policy_cache=collections.OrderedDict(), max_policy_programs=2)
    built = []

    def program(pid):
        def build():
            built.append(pid)
            return lambda: pid
        return rollout.Evaluator._policy_program(ev, pid, build)

    assert program("a")() == "a" and program("b")() == "b"
    assert program("a")() == "a" and built == ["a", "b"]  # a hit builds nothing and makes "a" the newest
    program("c")                                            # evicts "b", the least recently used
    assert list(ev._policy_cache) == ["a", "c"]
    program("b")
    assert list(ev._policy_cache) == ["c", "b"] and built == ["a", "b", "c", "b"]


# ---------------------------------------------------------------------------------------------- comparison
@pytest.mark.slow
def test_compare_pipeline_table_and_resumability(tmp_path, synthetic_pick_place, evaluators, monkeypatch):
    """experiments.compare end to end at its cheapest real settings: all four methods (the learned ones
    trained a few steps here on a synthetic dataset), one task, a sparse and a dense setting, the 3 scenes
    whose oracle program is already compiled. At most two rollout programs are compiled, none twice: one
    shared by the three learned policies (one model config; the ablation pipeline's, if it ran first on
    this evaluator), one for the heuristic."""
    from coil_jax.data import dataset as ds
    from experiments import compare
    from experiments.configs import ablate_small

    data, ev = synthetic_pick_place
    kw = dict(checkpoint="train", train_config=ablate_small.get_config().train, data_dir=data,
              workdir=str(tmp_path / "cmp"), episodes=3, num_envs=3, tasks=["pick_place"],
              grans=["sparse_real", "dense_real"], methods=list(compare.METHODS), seed=0)
    # an evaluator built with other settings (the default 1,024 points, not the data's 64) is refused
    with pytest.raises(ValueError, match=r"evaluators\['pick_place'\]: built with other settings than this "
                                         r"run's: num_points=1024 \(this run: 64\)"):
        compare.run(log=lambda s: None, **{**kw, "methods": ["heuristic_flow"],
                                           "evaluators": {"pick_place": _evaluator(evaluators, "pick_place")}})
    kw["evaluators"] = {"pick_place": ev}
    builds, program = [], ev._policy_program

    def counted(pid, build):  # records the key of every program built (a cache hit builds nothing)
        def record_and_build():
            builds.append(pid)
            return build()
        return program(pid, record_and_build)

    monkeypatch.setattr(ev, "_policy_program", counted)
    logs = []
    cells = compare.run(log=logs.append, **kw)
    assert sorted(l.split()[1] for l in logs if l.startswith("train ")) == sorted(
        str(tmp_path / "cmp" / m) for m in ("coil", "ee_path_2d", "object_flow_2d"))
    assert sum(l.startswith("evaluate ") for l in logs) == 7
    learned = [k for k in ev._policy_cache if k != "heuristic_flow"]
    assert "heuristic_flow" in ev._policy_cache and len(learned) == 1, list(ev._policy_cache)
    assert len(builds) == len(set(builds)) and set(builds) <= {"heuristic_flow", learned[0]}, builds
    assert cells[("heuristic_flow", "pick_place", "sparse_real")] is None  # General-Flow: dense only
    for (m, t, g), c in cells.items():
        if c is not None:
            assert c["n"] >= 1 and 0 <= c["successes"] <= c["n"] and c["episodes"] == 3, (m, g, c)
    assert ds.Dataset(str(tmp_path / "cmp" / "data_ee_path_2d")).dims["M"] == 1
    # every result says why its episodes failed: pick_place's success is inside & bin still & no NaN
    for path in (tmp_path / "cmp" / "results").glob("*.json"):
        r = json.loads(path.read_text())
        p = {k: np.asarray(v) for k, v in r["parts"].items()}
        assert all(len(v) == 3 for v in p.values()), path
        np.testing.assert_array_equal(np.asarray(r["success"]), p["object_inside"] & p["container_ok"] & ~p["nan"])
        np.testing.assert_array_equal(p["container_ok"], p["container_moved"] < 0.02)
        ok = np.asarray(r["oracle_success"])
        assert r["summary"]["parts_mean"]["container_ok"] == pytest.approx(p["container_ok"][ok].mean())
        # the grasp yaw's split, counted here episode by episode
        t, up = p["grasp_tilt"].astype(float)[ok], p["object_lifted"].astype(bool)[ok]
        near = [i for i in range(len(t)) if not math.isnan(t[i])]
        al = [i for i in near if t[i] < 30.0]
        assert r["summary"]["grasp_yaw"] == {**r["summary"]["grasp_yaw"], "closed": len(near), "aligned": len(al),
                                             "aligned_lifted": sum(bool(up[i]) for i in al),
                                             "crossed": len(near) - len(al),
                                             "crossed_lifted": sum(bool(up[i]) for i in near if i not in al)}
        # ... and the carry's: lifted episodes whose carrot came within 5 cm of the bin's centre while lifted
        ok_e = np.asarray(r["success"], bool)[ok]
        c = p["carry_goal_dist"].astype(float)[ok]
        carried = [i for i in range(len(c)) if up[i] and c[i] < 0.05]
        assert r["summary"]["carry"] == {**r["summary"]["carry"], "lifted": int(up.sum()), "carried": len(carried),
                                         "carried_succeeded": sum(bool(ok_e[i]) for i in carried)}
        np.testing.assert_array_equal(np.isnan(c), ~up)  # defined exactly where the carrot was lifted
        # success had the episodes been shorter: per episode after each chunk of 8 steps, the last the result
        by = np.asarray(r["success_by_step"], bool)
        assert by.shape == (3, -(-ev.length // 8)) and (by[:, -1] == np.asarray(r["success"])).all()
        assert r["summary"]["success_by_step"] == {"steps": list(range(8, 8 * by.shape[1] + 1, 8)),
                                                   "successes": by[ok].sum(0).tolist()}
    # the table: paper Table 1's layout (methods x tasks x settings, successes / episodes), then the paper's
    table = logs[-1]
    lines = table.splitlines()
    assert lines[0].split("|")[1].strip() == "Pick-and-Place" and lines[1].split("|")[1].split() == ["Sparse", "Dense"]
    rows = {l.split("|")[0].strip(): l.split("|")[1].split() for l in lines[3:7]}
    assert list(rows) == ["RT-Trajectory", "General-Flow", "Im2Flow2Act", "COIL (Ours)"]
    for m, name in compare.NAMES.items():
        want = [("--" if cells[(m, "pick_place", g)] is None else
                 f"{cells[(m, 'pick_place', g)]['successes']}/{cells[(m, 'pick_place', g)]['n']}")
                for g in kw["grans"]]
        assert rows[name] == want
    assert "paper Table 1" in table and "9/10" in table
    assert (tmp_path / "cmp" / "compare.txt").read_text().strip() == table.strip()
    assert len(list((tmp_path / "cmp" / "results").glob("*.json"))) == 7
    # a rerun trains and evaluates nothing and prints the same table; every cell stored, it loads no policy
    # either (the results alone carry a comparison over machines that keep nothing)
    logs2 = []
    cells2 = compare.run(log=logs2.append, **kw)
    assert not any(l.startswith(("train ", "evaluate ", "reuse ")) for l in logs2)
    assert cells2 == cells and logs2[-1] == table
    assert all(c["tracker"]["preset"] == "default" for c in cells.values() if c is not None)
    # stored results come from the default tracker: under another they are refused, not mixed in
    with pytest.raises(ValueError, match=r"results/.*\.json: evaluated with tracker .*'default'"):
        compare.run(log=logs2.append, **{**kw, "tracker": "perfect"})
