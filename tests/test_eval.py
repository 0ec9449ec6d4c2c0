"""Evaluation: spec granularities, the simulated tracker, task oracles in MJX, closed-loop rollouts.

The MJX tests compile one rollout program per task (~2 min each on a 2-core CPU the first time; the
persistent compilation cache makes reruns fast)."""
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
    pol = baselines.HeuristicFlowPolicy(horizon=2)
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
    from experiments.compare import format_table

    cells = {("coil", "sweeping", "sparse_real"): {"successes": 6, "n": 10},
             ("heuristic_flow", "sweeping", "sparse_real"): None}
    t = format_table(cells, ["heuristic_flow", "coil"], ["sweeping"], ["sparse_real"])
    assert "General-Flow" in t and "--" in t and "6/10" in t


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


@pytest.mark.parametrize("task", ["sweeping", "pick_place", "place_beside"])
def test_oracle_succeeds_on_most_episodes(evaluators, task):
    ev = _evaluator(evaluators, task)
    batch = ev.make_batch(seed=0, num_envs=3)
    # held-out assets only
    from franka_scene import assets as A
    kinds = batch.params.asset_kind[batch.params.active]
    assert all(A.KIND_NAMES[k] in A.EVAL_KINDS for k in kinds)
    out = ev.run_oracle(batch)
    assert out["keypoints"].shape == (3, ev.length, 48, 3)
    assert out["success"].sum() >= 2, (task, out["success"], out["parts"])
    # the success check is not trivially true: the initial scene is not a success
    from coil_jax.eval import tasks
    td = tasks.get_task(task)
    ok0, _ = jax.vmap(lambda st, lb, g: ev_success_now(ev, td, st, lb, g))(batch.state, batch.lab,
                                                                          batch.info["goal"])
    assert not np.asarray(ok0).any()


def ev_success_now(ev, td, st, lb, goal):
    from coil_jax.eval import tasks
    slot_pos, slot_rot, _, _ = ev._poses(st.data)
    return tasks.success(td, slot_pos, slot_rot, slot_pos, tasks.init_monitor(), lb, goal, st.nan)


class _Replay:
    """Replays recorded actions open loop (a policy with takes_step)."""

    takes_step = True

    def __init__(self, actions, horizon):
        self.actions = jnp.asarray(actions)  # [E, T, 10]
        self.horizon = horizon

    def __call__(self, obs, spec, keys, t, extra=None):
        idx = jnp.clip(t + jnp.arange(self.horizon), 0, self.actions.shape[1] - 1)
        return self.actions[:, idx]


def test_policy_rollout_replaying_the_oracle_reproduces_success_and_low_tracking_error(evaluators):
    ev = _evaluator(evaluators, "pick_place")
    batch = ev.make_batch(seed=0, num_envs=3)
    oracle = ev.run_oracle(batch)
    specs = eval_specs.make_specs(oracle["keypoints"], oracle["length"], oracle["kp_slot"], "medium")
    res = ev.run_policy(batch, _Replay(oracle["actions"], 8), specs)
    np.testing.assert_array_equal(res["success"], oracle["success"])
    ok = res["success"]
    assert ok.any()
    # the executed keypoints are the oracle's (same actions, same deterministic physics) and the spec came
    # from them: the ordered-matching error is only the arc-length resampling's interpolation error
    assert res["tracking_error"][ok].max() < 0.01
    assert res["tracked"].shape == res["keypoints"].shape == (3, ev.length, 32, 3)
    # the tracker is noisy but close to the truth while visible
    vis = res["visible"] & np.asarray(res["spec_keypoint_mask"])[:, None, :]
    err = np.linalg.norm(res["tracked"] - res["keypoints"], axis=-1)[vis]
    assert 0.001 < err.mean() < 0.02


# ---------------------------------------------------------------------------------------------- ablation
@pytest.mark.slow
def test_ablate_small_pipeline_and_resumability(tmp_path):
    from experiments import ablate
    from experiments.configs import ablate_small

    cfg = ablate_small.get_config()
    cfg.workdir = str(tmp_path / "ablate")
    cfg.variants = ("full", "no_keypoint_noise")  # one architecture: one compiled policy rollout
    cfg.granularities = ("sparse", "dense")
    cfg.task = "pick_place"  # the pipeline is task-agnostic; these scenes' oracle program is already compiled
    cfg.episodes, cfg.num_envs = 3, 3
    logs = []
    rows = ablate.run(cfg, log=logs.append)
    assert [r["variant"] for r in rows] == ["full", "no_keypoint_noise"]
    for r in rows:
        assert set(r["per_granularity"]) == {"sparse", "dense"}
        assert 0.0 <= r["success_rate"] <= 100.0
        assert r["per_granularity"]["sparse"]["n"] >= 1  # the oracle succeeded on the episode batch
    for f in ("ablation.csv", "ablation.json", "ablation.png"):
        assert (tmp_path / "ablate" / f).exists()
    assert any(l.startswith("train ") for l in logs) and any(l.startswith("evaluate ") for l in logs)
    table = logs[-1]
    assert "COIL (Full Method)" in table and "82%" in table
    # a rerun trains and evaluates nothing
    logs2 = []
    rows2 = ablate.run(cfg, log=logs2.append)
    assert not any(l.startswith("train ") or l.startswith("evaluate ") for l in logs2)
    assert sum(l.startswith("reuse ") for l in logs2) == 2
    assert [r["success_rate"] for r in rows2] == [r["success_rate"] for r in rows]
