"""The deployment loop end to end on a fake robot (kinematic point robot + synthetic cameras and trackers)."""
import json
import os
import time

import numpy as np
import pytest

from coil_jax.deploy import LatencyTracker, LoopConfig, RobotObservation, fuse_point_cloud, run_episode
from coil_jax.spec import DEFAULT_WORKSPACE, Workspace, sparse_spec
from coil_jax.tracking import MultiViewTracker, SyntheticTracker, backproject, project, sample_depth

IMG = (64, 80)
K_CAM = np.array([[90.0, 0, 39.5], [0, 90.0, 31.5], [0, 0, 1]])
HALF = 0.02  # cube half size, m


def look_at(eye, target):
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    T[:3, 3] = eye
    return T


CAMS = np.stack([look_at([0.95, 0.4, 0.6], [0.5, 0.05, 0.05]), look_at([0.95, -0.4, 0.6], [0.5, 0.05, 0.05])])


TABLE_LO, TABLE_HI = np.array([0.2, -0.35]), np.array([0.85, 0.35])


def ray_cast_depth(T, cube):
    """Exact depth map [H, W] of the table top (z = 0, bounded) and an axis-aligned cube (slab method)."""
    rows, cols = np.mgrid[0:IMG[0], 0:IMG[1]]
    uv = np.stack([cols.ravel(), rows.ravel()], -1).astype(float)
    ray = backproject(uv, np.ones(len(uv)), K_CAM, T) - T[:3, 3]  # camera z = 1 along each ray
    o = T[:3, 3]
    s_table = -o[2] / ray[:, 2]
    hit = o[:2] + s_table[:, None] * ray[:, :2]
    s_table = np.where((s_table > 0) & np.all((hit >= TABLE_LO) & (hit <= TABLE_HI), 1), s_table, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (cube - HALF - o) / ray
        t2 = (cube + HALF - o) / ray
    near = np.minimum(t1, t2).max(1)
    far = np.maximum(t1, t2).min(1)
    s_cube = np.where((near <= far) & (near > 0), near, np.inf)
    depth = np.minimum(s_table, s_cube)
    return np.where(np.isfinite(depth), depth, 0.0).reshape(IMG)


class FakeRobot:
    """Point-mass TCP (speed-limited) with a 4 cm cube it can carry; two synthetic depth cameras.

    proprio = [tcp x, y, z, gripper g]. Closing (g > 0.5) within 2 cm of the cube's top centre attaches it;
    opening drops it onto the table."""

    control_rate = 20.0

    def __init__(self, cube=(0.5, 0.0, HALF), max_speed=0.5):
        self.tcp = np.array([0.4, 0.0, 0.2])
        self.g = 0.0
        self.cube = np.asarray(cube, float)
        self.attached = None
        self.max_step = max_speed / self.control_rate
        self.depths = None
        self.true_keypoints = []  # filled by the tests' trackers' source at each observe
        self.commands = []

    def observe(self):
        self.depths = [ray_cast_depth(T, self.cube) for T in CAMS]
        return RobotObservation(images=[None, None], depths=list(self.depths), intrinsics=np.stack([K_CAM] * 2),
                                extrinsics=CAMS, proprio=np.array([*self.tcp, self.g]))

    def command(self, action):
        action = np.asarray(action, float)
        assert action.shape == (10,)
        self.commands.append(action)
        delta = action[:3] - self.tcp
        n = np.linalg.norm(delta)
        self.tcp = self.tcp + (delta if n <= self.max_step else delta / n * self.max_step)
        closing = action[9] > 0.5
        top = self.cube + [0, 0, HALF]
        if closing and self.attached is None and np.linalg.norm(self.tcp - top) < 0.02:
            self.attached = self.cube - self.tcp
        if not closing and self.attached is not None:
            self.attached = None
            self.cube = np.array([self.cube[0], self.cube[1], HALF])  # drops onto the table
        if self.attached is not None:
            self.cube = self.tcp + self.attached
        self.g = float(closing)


def make_trackers(robot, offsets):
    """One SyntheticTracker per camera, reading the robot's true keypoints; occluded when behind the depth."""
    def source_for(cam):
        def source(t):
            pts = robot.cube + offsets
            uv, z = project(pts, K_CAM, CAMS[cam])
            d = sample_depth(robot.depths[cam], uv)
            if cam == 0:
                robot.true_keypoints.append(pts)
            return pts, ~(np.abs(d - z) < 0.01)
        return source
    return [SyntheticTracker(K_CAM, CAMS[c], IMG, source_for(c), pixel_noise=0.05, seed=c) for c in range(2)]


class OraclePolicy:
    """Scripted stand-in for `infer`: grasp the keypoints' centroid, then carry it through the spec's steps in
    order. Returns [1, Ta, 10] like infer."""

    def __init__(self, horizon=8, max_step=0.02):
        self.horizon, self.max_step, self.progress = horizon, max_step, 1
        self.calls = 0

    def __call__(self, obs, spec, rng):
        self.calls += 1
        get = (lambda o, n: o[n]) if isinstance(obs, dict) else getattr
        kp = np.asarray(get(obs, "keypoints"))[0]
        proprio = np.asarray(get(obs, "proprio"))[0]
        targets = np.asarray(get(spec, "targets"))[0]
        h = int(np.asarray(get(spec, "step_mask"))[0].sum())
        tcp, closed = proprio[:3], proprio[3] > 0.5
        kc = kp.mean(0)
        if not closed:
            goal, g = kc, float(np.linalg.norm(tcp - kc) < 0.01)
        else:
            while self.progress < h - 1 and np.linalg.norm(targets[self.progress].mean(0) - kc) < 0.01:
                self.progress += 1
            goal, g = tcp + targets[self.progress].mean(0) - kc, 1.0
        out = np.zeros((1, self.horizon, 10), np.float32)
        pos = tcp.copy()
        for i in range(self.horizon):
            d = goal - pos
            n = np.linalg.norm(d)
            pos = pos + (d if n <= self.max_step else d / n * self.max_step)
            out[0, i, :3] = pos
            out[0, i, 3:9] = [1, 0, 0, 0, 1, 0]
            out[0, i, 9] = g
        return out


def _spec_for(robot):
    g = np.linspace(-0.012, 0.012, 3)
    offsets = np.array([[x, y, HALF] for x in g for y in g])  # 9 keypoints on the top face
    kp = robot.cube + offsets
    c = kp.mean(0)
    place = np.array([0.6, 0.12, c[2]])
    return sparse_spec(kp, [c + [0, 0, 0.1], place + [0, 0, 0.1], place]), offsets


def test_fuse_point_cloud_back_projects_crops_and_masks():
    robot = FakeRobot()
    views = robot.observe().views()
    pts, mask = fuse_point_cloud(views, 4096, workspace=DEFAULT_WORKSPACE, rng=0)  # keeps the table
    assert pts.shape == (4096, 3) and pts.dtype == np.float32 and mask.all()
    on_table = np.abs(pts[:, 2]) < 1e-6
    on_cube = np.all(np.abs(pts - robot.cube) <= HALF + 1e-6, axis=1)
    assert (on_table | on_cube).all()  # every point is on a true surface
    assert on_cube.sum() > 10
    # The default crop (the training data's) drops the table: only the cube's points are left.
    pts_d, mask_d = fuse_point_cloud(views, 4096, rng=0)
    assert 10 < mask_d.sum() < 4096 and np.all(np.abs(pts_d[mask_d] - robot.cube) <= HALF + 1e-6)
    ws = Workspace((0.45, -0.05, 0.01), (0.55, 0.05, 0.2))  # only the cube survives the crop
    pts, mask = fuse_point_cloud(views, 4096, workspace=ws, rng=0)
    n_valid = mask.sum()
    assert 10 < n_valid < 4096 and not mask[n_valid:].any() and mask[:n_valid].all()
    assert np.all(np.abs(pts[mask] - robot.cube) <= HALF + 1e-6)
    np.testing.assert_array_equal(pts[~mask], 0.0)
    # Same count as back-projecting the pixels by hand.
    expect = 0
    for v in views:
        rows, cols = np.nonzero(v.depth > 0)
        p = backproject(np.stack([cols, rows], -1), v.depth[rows, cols], v.K, v.T_base_cam)
        expect += ws.contains(p).sum()
    assert n_valid == expect


def test_latency_tracker_stats_table_and_logs(tmp_path):
    ticks = iter(np.cumsum([0, 0.010, 0, 0.030, 0, 0.020, 0, 0.005]))
    lat = LatencyTracker(clock=lambda: next(ticks))
    for _ in range(3):
        with lat.stage("inference"):
            pass
    with lat.stage("capture"):
        pass
    s = lat.summary()
    assert list(s) == ["capture", "inference"]  # canonical order
    assert s["inference"]["count"] == 3
    np.testing.assert_allclose([s["inference"][k] for k in ("mean_ms", "p50_ms", "max_ms")], [20, 20, 30])
    np.testing.assert_allclose(s["inference"]["p95_ms"], 29.0)  # numpy linear percentile of 10, 20, 30
    np.testing.assert_allclose(s["capture"]["mean_ms"], 5.0)
    table = lat.table()
    assert "inference" in table and "20.00" in table and "p95 ms" in table
    d = json.load(open(lat.to_json(str(tmp_path / "lat.json"))))
    np.testing.assert_allclose(d["samples_ms"]["inference"], [10, 30, 20])
    lat.to_tensorboard(str(tmp_path / "tb"))
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(tmp_path / "tb"))
    with pytest.raises(ValueError, match="seconds: expected a finite duration"):
        lat.record("x", -1.0)


def test_run_episode_end_to_end_reaches_goal(tmp_path, capsys):
    robot = FakeRobot()
    spec, offsets = _spec_for(robot)
    tracker = MultiViewTracker(make_trackers(robot, offsets), depth_threshold=0.01)
    policy = OraclePolicy()
    cfg = LoopConfig(execute_steps=4, max_steps=150, num_points=1024, goal_tolerance=0.01, realtime=False,
                     log_dir=str(tmp_path / "ep"), tensorboard=True)
    res = run_episode(robot, policy, spec, tracker, cfg, make_rng=lambda i: i)
    assert res.reason == "goal" and res.success, res.reason
    assert 20 < res.steps < 150
    assert tracker.init_mask.all()  # the top face is seen by both cameras at the start
    assert res.num_inferences == policy.calls == -(-res.steps // 4)  # re-plan every 4 commands
    np.testing.assert_allclose(robot.cube + offsets, spec.goal, atol=0.012)  # the object really moved there
    np.testing.assert_array_equal(np.stack(robot.commands), res.actions)
    # Fused tracks follow the truth: ~0.5 mm typically (0.05 px noise, bilinear depth on a face); near the cube's
    # edges depth falls back to the nearest pixel, whose footprint is ~9 mm at f = 90 px, so up to half of that.
    true = np.stack(robot.true_keypoints)  # camera 0's source: one entry at init (tick 0), then one per tick
    err = np.linalg.norm(res.keypoints[1:] - true[1:res.steps], axis=-1)
    assert res.visible.all() and np.median(err) < 1.5e-3 and err.max() < 6e-3, (np.median(err), err.max())
    assert res.proprio.shape == (res.steps, 4)
    summary = res.latency.summary()
    assert list(summary) == ["capture", "tracking", "pointcloud", "inference", "command"]
    assert summary["capture"]["count"] == res.steps + 1 and summary["inference"]["count"] == res.num_inferences
    out = capsys.readouterr().out
    assert "reason" not in out and "goal" in out and "p95 ms" in out
    assert os.path.exists(tmp_path / "ep" / "latency.json") and os.path.isdir(tmp_path / "ep" / "tb")
    with np.load(tmp_path / "ep" / "episode.npz") as z:
        np.testing.assert_array_equal(z["keypoints"], res.keypoints)


def test_run_episode_realtime_rate_and_bad_policy():
    robot = FakeRobot()
    robot.control_rate = 50.0
    spec, offsets = _spec_for(robot)
    cfg = LoopConfig(max_steps=6, num_points=256, goal_tolerance=None, realtime=True, print_table=False)
    t0 = time.perf_counter()
    res = run_episode(robot, OraclePolicy(), spec, MultiViewTracker(make_trackers(robot, offsets)), cfg,
                      make_rng=lambda i: i)
    assert res.reason == "max_steps" and res.steps == 6
    assert time.perf_counter() - t0 >= 5 / 50.0  # paced at the control rate
    bad = lambda obs, spec, rng: np.zeros((1, 8, 7))
    other = FakeRobot()
    with pytest.raises(ValueError, match=r"policy_fn: expected actions \[1, Ta, 10\]"):
        run_episode(other, bad, spec, MultiViewTracker(make_trackers(other, offsets)),
                    LoopConfig(realtime=False, print_table=False), make_rng=lambda i: i)


def test_run_episode_drives_the_real_infer():
    """The loop's batch and spec go through `coil_jax.infer` unchanged (an untrained tiny policy): the robot
    receives exactly the first `execute_steps` actions of each chunk infer returns."""
    import jax

    import coil_jax
    from coil_jax.policy import inference
    from coil_jax.policy.config import model_config
    from coil_jax.policy.model import init_params

    cfg = model_config("tiny")
    stats = {"action_mean": np.zeros(cfg.action_dim, np.float32), "action_std": np.full(cfg.action_dim, 0.01, np.float32),
             "proprio_mean": np.zeros(cfg.proprio_dim, np.float32), "proprio_std": np.ones(cfg.proprio_dim, np.float32)}
    bundle = inference.make_bundle(init_params(cfg, jax.random.PRNGKey(0)), cfg, stats)
    chunks = []

    def policy(obs, spec_batch, rng):
        # The fake robot reports 4 proprio numbers; the policy expects 17: zero-pad (this test is about wiring).
        obs = obs.replace(proprio=np.pad(np.asarray(obs.proprio), ((0, 0), (0, cfg.proprio_dim - obs.proprio.shape[-1]))))
        actions = np.asarray(coil_jax.infer(bundle, obs, spec_batch, rng))
        chunks.append(actions)
        return actions

    robot = FakeRobot()
    spec, offsets = _spec_for(robot)
    tracker = MultiViewTracker(make_trackers(robot, offsets), depth_threshold=0.01)
    cfg_loop = LoopConfig(execute_steps=3, max_steps=7, num_points=256, realtime=False, print_table=False)
    res = run_episode(robot, policy, spec, tracker, cfg_loop)
    assert res.steps == 7 and res.num_inferences == 3 == len(chunks)
    assert all(c.shape == (1, cfg.action_horizon, 10) and np.isfinite(c).all() for c in chunks)
    expected = np.concatenate([c[0, :3] for c in chunks])[:7]
    np.testing.assert_allclose(res.actions, expected, rtol=1e-6)
