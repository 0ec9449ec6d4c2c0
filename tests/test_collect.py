"""End-to-end tiny collection with the real generator (MJX physics, IK, primitives, labels, point clouds):
episodes pass the loader's validation, success flags agree with the objects' motion, a shard is a
deterministic function of its index, and resuming after an interrupted collection reproduces the
uninterrupted run (real shards, plus the fake generator for the skip/tmp-file logic).

One Collector (one compile) is shared by the whole module; its shards are computed once and memoised.
"""
import dataclasses
import os
import threading
import time

import numpy as np
import pytest

from coil_jax.data import collect, dataset as ds, primitives as prim

pytestmark = pytest.mark.slow


def tiny_config(out_dir="unused"):
    c = collect.default_config()
    c.out_dir = str(out_dir)
    c.num_envs = 4
    c.num_shards = 2
    c.num_points = 64
    c.num_keypoints = 8
    c.camera_width, c.camera_height = 32, 18
    c.points_every = 8
    return c


@pytest.fixture(scope="module")
def col():
    return collect.Collector(tiny_config())


@pytest.fixture(scope="module")
def shard0(col):
    return col.run_shard(0)


@pytest.fixture(scope="module")
def made(col):
    """make_shard(i) for i = 0, 1, computed once (the uninterrupted run)."""
    return {i: col.make_shard(i) for i in range(2)}


def test_rollout_shapes_and_success_consistent_with_motion(col, shard0):
    out, cfg = shard0, col.cfg
    E, T = cfg.num_envs, col.T
    assert out["keypoints"].shape == (E, T, cfg.num_keypoints, 3)
    assert out["points"].shape == (E, T, cfg.num_points, 3)
    assert np.all(np.isfinite(out["keypoints"])) and out["why"]["no_nan"].all()
    for e in range(E):
        p = out["primitive"][e]
        kt = prim.key_times(cfg.phases, p)
        g, tgt = out["grasp_slot"][e], out["target_slot"][e]
        sp = out["slot_pos"][e]                                    # [T, S, 3] slot bodies, base frame
        tcp = out["tcp_pose"][e, :, :3]
        if out["success"][e]:
            # the grasped body rose with the hand and kept its offset to the TCP while carried
            assert sp[kt[prim.K_LIFT], g, 2] - sp[0, g, 2] > cfg.min_lift
            rel = sp[:, g] - tcp
            t_end = kt[prim.KT_PUSH] if p == prim.TOOL_USE else kt[prim.K6_MOVE]
            drift = np.linalg.norm(rel[kt[prim.K_LIFT]:t_end] - rel[kt[prim.K_LIFT]], axis=-1).max()
            assert drift < 2 * cfg.hold_tol, (e, drift)
            # the fingers closed on the object, not on nothing: closing on nothing reads ~1e-6 m, while the
            # soft pad contacts squeeze the thinnest graspable parts (e.g. a marker's 5 mm end) to ~2.5 mm
            assert out["gripper"][e, kt[prim.K_LIFT], 0] > 0.001
            # the target really moved (carried or pushed)
            assert np.linalg.norm(sp[-1, tgt, :2] - sp[0, tgt, :2]) > cfg.min_displacement
            # each keypoint's track is tied to its own body: where that body stayed put (< 1 mm), so did the
            # keypoint (a few mm allowed for a slight tilt at a container's rim)
            ks, L = out["keypoint_slot"][e], col.lengths[p]
            moved = np.linalg.norm(out["keypoints"][e, L - 1] - out["keypoints"][e, 0], axis=-1)
            body_moved = np.linalg.norm(sp[L - 1, ks] - sp[0, ks], axis=-1)
            assert np.all(moved[body_moved < 0.001] < 0.005), (e, moved, body_moved)
            # ... and a carried object leaves the others where they were. Not asked of tool use: a sweep pushes
            # its target along the table, and the target may shove a neighbour (seen: 5 cm, a legal episode)
            untouched = (ks != tgt) & (ks != g)
            if p == prim.RANDOM_6DOF and untouched.any():
                assert np.median(moved[untouched]) < 0.05
        else:
            assert not (out["why"]["grasp_ok"][e] & out["why"]["held"][e] & out["why"]["moved"][e]
                        & out["why"]["nothing_fell"][e])


def test_qpos_and_scene_rows_replay_the_episode_in_mujoco(col, shard0):
    """The recorded qpos (before each frame's action) and the env's scene rows rebuild its MuJoCo model
    from the metadata alone: forward kinematics at frame t gives the slot poses and the TCP recorded at t.

    Up to one physics substep: mj_step computes positions (xpos, site_xpos: the recorded keypoints, TCP and
    slot poses) before it integrates qpos, so those lag qpos by sim_dt = 5 ms of motion (a tenth of a control
    step's; the tolerance allows twice that, as the ramped targets' speed peaks late in a step)."""
    import mujoco

    from coil_jax.data import render

    out, cfg = shard0, col.cfg
    E, T, nq = cfg.num_envs, col.T, col.env.mj_model.nq
    assert out["qpos"].shape == (E, T, nq) and out["qpos"].dtype == np.float32
    template, rows = render.template_from_metadata(col.metadata())
    for e in range(E):
        m = render.episode_model(template, rows, out["scene_fields"], e)
        np.testing.assert_allclose(m.geom_size[rows.geom], out["scene_fields"]["geom_size"][e], atol=1e-7)
        d = mujoco.MjData(m)
        for t in (0, T // 2, int(col.lengths[out["primitive"][e]]) - 1):
            d.qpos[:] = out["qpos"][e, t]
            mujoco.mj_kinematics(m, d)
            base = d.xpos[col.base_body]
            # the lag: one substep of motion, bounded by twice the last control step's share
            p = max(t - 1, 0)
            moved = max(np.linalg.norm(out["slot_pos"][e, t] - out["slot_pos"][e, p], axis=-1).max(),
                        np.linalg.norm(out["tcp_pose"][e, t, :3] - out["tcp_pose"][e, p, :3]))
            tol = 1e-3 + 2 * moved / col.env.n_substeps
            np.testing.assert_allclose(d.xpos[col.slot_body] - base, out["slot_pos"][e, t], atol=tol)
            np.testing.assert_allclose(d.site_xpos[col.tcp_site] - base, out["tcp_pose"][e, t, :3], atol=tol)


def test_shard_is_deterministic(col, shard0):
    again = col.run_shard(0)
    for k in ("keypoints", "joint_pos", "actions", "success", "primitive", "qpos"):
        np.testing.assert_array_equal(again[k], shard0[k], err_msg=k)


def test_prefetched_scenes_equal_sampling_on_demand(col):
    """run_shard samples the next shard's scenes on a host thread: the same scenes as sampling them later."""
    col._prefetch_scenes(7)
    params, scene, _ = col._take_scenes(7)
    again = col.sample(7)
    for name in ("qpos", "asset_kind", "seed"):
        np.testing.assert_array_equal(np.asarray(getattr(params, name)), np.asarray(getattr(again, name)))
    ref = col.env.scene_from_params(again)
    for k, v in scene.fields.items():
        np.testing.assert_array_equal(np.asarray(v), np.asarray(ref.fields[k]), err_msg=k)
    assert "_pending" not in col.__dict__  # consumed, not reused for another index


def test_scene_workers_sample_the_same_scenes(col):
    """cfg.scene_workers > 0 samples a shard's scenes in spawned processes (franka_scene's SceneSamplerPool):
    every SceneParams field equals the in-process sampler's, so the setting does not change the data and a
    dataset may resume with another worker count."""
    from franka_scene import scene as S
    ref = col.sample(3)
    old = col.cfg.scene_workers
    col.cfg.scene_workers = 3  # 8 envs are one block: one worker samples them (test_scene splits blocks)
    try:
        got = col.sample(3)
        assert col._scene_pool.workers == 3
    finally:
        col.cfg.scene_workers = old
        col.close()
    assert "_scene_pool" not in col.__dict__
    for f in dataclasses.fields(S.SceneParams):
        np.testing.assert_array_equal(getattr(got, f.name), getattr(ref, f.name), err_msg=f.name)
    meta = {"schema_version": 1, "dims": {}, "seed": 0, "config": {"num_envs": 8, "scene_workers": 0}}
    assert ds._resume_mismatch(meta, {**meta, "config": {"num_envs": 8, "scene_workers": 8}}) is None
    assert ds._resume_mismatch(meta, {**meta, "config": {"num_envs": 16, "scene_workers": 0}}) == "config.num_envs"
    # a dataset written before sim.impl existed was simulated by MJX's JAX code: it resumes under "jax" only
    before = {**meta, "config": {"sim": {"ctrl_dt": 0.05}}}
    assert ds._resume_mismatch(before, {**meta, "config": {"sim": {"ctrl_dt": 0.05, "impl": "jax"}}}) is None
    assert ds._resume_mismatch(before, {**meta, "config": {"sim": {"ctrl_dt": 0.05, "impl": "warp"}}}) == "config.sim"


def test_scene_distribution_comes_from_the_config():
    """config.scene narrows the sampler's counts (a curriculum); out-of-range values name the field."""
    from franka_scene import scene as S
    c = tiny_config()
    c.scene.num_objects, c.scene.num_containers = (1, 2), (1, 1)
    narrow = collect.Collector(c)
    params = [narrow.sample(i) for i in range(6)]
    n_obj = np.concatenate([p.active[:, :S.N_OBJ].sum(1) for p in params])
    n_cont = np.concatenate([p.active[:, S.N_OBJ:].sum(1) for p in params])
    assert (n_cont == 1).all() and set(n_obj.tolist()) <= {1, 2} and len(set(n_obj.tolist())) == 2
    assert narrow.metadata()["scene"]["scene_config"]["num_objects"] == [1, 2]
    c.scene.num_objects = (0, 9)
    with pytest.raises(ValueError, match=r"collect config scene: config\.num_objects .*\(0, 9\)"):
        collect.Collector(c)


def test_written_shards_validate(col, made, shard0, tmp_path):
    assert sum(int(made[i][1]["success"][k]) for i in made for k in made[i][1]["success"]) > 0, \
        "no successful episode in 8 attempts"
    writer = ds.write_shards(str(tmp_path), col.metadata(), 2, lambda i: made[i])
    d = ds.Dataset(str(tmp_path))
    assert d.num_episodes == sum(len(made[i][0]["length"]) for i in made)
    assert d.num_episodes == int(np.sum([made[i][1]["success"][k] for i in made for k in made[i][1]["success"]]))
    assert int(shard0["success"].sum()) == d.shards[0]["num_episodes"]
    assert sum(d.shards[0]["info"]["attempts"].values()) == col.cfg.num_envs
    for i in range(2):
        if d.shards[i]["num_episodes"] == 0:
            continue
        a = d.load_shard(i)
        assert set(np.unique(a["length"])) <= set(col.lengths.tolist())
        c0, c1 = a["actions"][..., 3:6], a["actions"][..., 6:9]
        assert np.allclose(np.linalg.norm(c0, axis=-1), 1, atol=1e-4)
        assert np.allclose(np.sum(c0 * c1, -1), 0, atol=1e-4)
        g = a["actions"][..., 9]
        assert g.min() >= 0 and g.max() <= 1 and np.isin(1.0, g)
        assert np.all(np.isfinite(a["points"][a["points_mask"]].astype(np.float32)))
        assert a["qpos"].shape == (len(a["length"]), col.T, col.env.mj_model.nq) and a["qpos"].dtype == np.float32
        assert all(ds.SCENE_PREFIX + k in a for k in ds.SCENE_ROW_FIELDS)
    del writer
    _check_summary(str(tmp_path), d)
    # The observation settings an evaluation of a policy trained on this data must use.
    obs = ds.observation_settings(d.metadata)
    assert obs == {"camera_width": col.cfg.camera_width, "camera_height": col.cfg.camera_height,
                   "num_points": col.cfg.num_points, "crop_low": list(col.cfg.crop_low),
                   "crop_high": list(col.cfg.crop_high), "point_roi": col.cfg.point_roi,
                   "roi_cells": list(col.cfg.roi_cells), "roi_rays": col.cfg.roi_rays,
                   "visibility_tol": col.cfg.visibility_tol, "ctrl_dt": col.cfg.sim.ctrl_dt,
                   "ctrl_interp": col.cfg.sim.ctrl_interp}
    from coil_jax.eval import rollout

    ec = rollout.eval_config(obs, n_exec=4)
    assert (ec.camera_width, ec.camera_height, ec.num_points, ec.ctrl_dt, ec.n_exec) == \
        (col.cfg.camera_width, col.cfg.camera_height, col.cfg.num_points, col.cfg.sim.ctrl_dt, 4)
    assert ec.crop_low == tuple(col.cfg.crop_low) and ec.point_roi == col.cfg.point_roi
    assert ec.roi_cells == tuple(col.cfg.roi_cells) and ec.roi_rays == col.cfg.roi_rays
    assert ec.ctrl_interp == col.cfg.sim.ctrl_interp == "linear"
    # a dataset written before roi_cells existed was cast over the 16 x 9 grid of that time
    old = {k: v for k, v in d.metadata["config"].items() if k not in ("roi_cells", "roi_rays")}
    legacy = ds.observation_settings({**d.metadata, "config": old})
    assert legacy["roi_cells"] == [16, 9] and "roi_rays" not in legacy
    # data collected before ctrl_interp existed held each step's targets: evaluate in that physics
    old_sim = {k: v for k, v in d.metadata["config"]["sim"].items() if k != "ctrl_interp"}
    assert ds.observation_settings({**d.metadata, "config": {**old, "sim": old_sim}})["ctrl_interp"] == "hold"
    # and so does a checkpoint whose recorded observation settings predate it
    assert rollout.eval_config({k: v for k, v in obs.items() if k != "ctrl_interp"}).ctrl_interp == "hold"
    assert rollout.eval_config(None).ctrl_interp == "linear"
    # the written episode replays in MuJoCo (skipped without an OpenGL context)
    from coil_jax.data import render

    if render.gl_error() is None:
        ep = d.episode(0)
        out = render.render_episode(str(tmp_path), 0, str(tmp_path / "ep0.gif"), frames=[0, len(ep["qpos"]) - 1],
                                    camera="cam_left", width=160, height=90, backend="mujoco")
        import imageio.v3 as iio

        frames = iio.imread(out)
        assert frames.shape == (2, 90, 160, 3) and frames[0].std() > 10


def _check_summary(root, d):
    """The dataset summary (which leaves the clouds on disk) against the same figures computed here from every
    field of every episode, frame by frame."""
    from coil_jax.data import summary

    s = summary.summarize(root)
    a = d.load_all()
    names = d.metadata["asset_names"]
    assert s["episodes"] == len(a["length"]) == d.num_episodes
    assert s["per_primitive"] == {p: int(np.sum(a["primitive"] == i)) for i, p in enumerate(summary.PRIMITIVES)
                                  if np.any(a["primitive"] == i)}
    seen = {}
    for row in a["asset_kind"]:
        for k in row[row >= 0]:
            seen[names[k]] = seen.get(names[k], 0) + 1
    assert s["objects_seen"] == seen
    assert s["length"] == {"min": int(a["length"].min()), "mean": pytest.approx(float(a["length"].mean())),
                           "max": int(a["length"].max())}
    frames = [(e, t) for e in range(len(a["length"])) for t in range(int(a["length"][e]))]
    vis = np.stack([a["visibility"][e, t] for e, t in frames]).astype(np.float64)  # [F, M, C]
    assert s["visibility_per_camera"] == pytest.approx(vis.mean((0, 1)), abs=6e-4)  # rounded to 3 places
    assert s["visible_in_any_camera"] == pytest.approx(vis.max(-1).mean(), abs=6e-4)
    pts = np.mean([a["points_mask"][e, t].mean() for e, t in frames])
    assert s["points_valid_fraction"] == pytest.approx(pts, abs=6e-4)
    kept = {p: sum(int(sh["info"]["success"].get(p, 0)) for sh in d.shards) for p in summary.PRIMITIVES}
    assert {p: v["kept"] for p, v in s["success"].items()} == kept and sum(kept.values()) == d.num_episodes
    text = summary.format_summary(s)
    assert f"{d.num_episodes} episodes" in text and "objects seen" in text


def test_resume_real_generator_equals_uninterrupted(col, made, tmp_path):
    a_dir, b_dir = str(tmp_path / "a"), str(tmp_path / "b")
    ds.write_shards(a_dir, col.metadata(), 2, lambda i: made[i])
    # interrupted: shard 0 complete, shard 1 crashed while being written (a leftover tmp file)
    ds.write_shards(b_dir, col.metadata(), 1, lambda i: made[i])
    with open(os.path.join(b_dir, "." + ds.shard_name(1) + ".tmp"), "wb") as f:
        f.write(b"partial")
    calls = []

    def fresh(i):                              # the real generator, recomputed (not the memo)
        calls.append(i)
        return col.make_shard(i)

    ds.write_shards(b_dir, col.metadata(), 2, fresh, prepare=col.prepare_shard)  # as `collect` runs it
    assert calls == [1]
    assert not any(f.endswith(".tmp") for f in os.listdir(b_dir))
    _assert_same_shards(a_dir, b_dir, 2)


def _assert_same_shards(a_dir, b_dir, n):
    da, db = ds.Dataset(a_dir), ds.Dataset(b_dir)
    assert da.num_episodes == db.num_episodes
    for i in range(n):
        sa, sb = da.load_shard(i), db.load_shard(i)
        assert sa.keys() == sb.keys()
        for k in sa:
            np.testing.assert_array_equal(sa[k], sb[k], err_msg=f"shard {i} field {k}")


def test_collection_one_shard_ahead_writes_the_same_shards(col, made, tmp_path):
    """`collect`'s loop dispatches shard i + 1's rollout before it copies and writes shard i: shard 1 is in
    flight when shard 0 is made, and the shards equal those made one at a time."""
    a_dir, b_dir = str(tmp_path / "a"), str(tmp_path / "b")
    ds.write_shards(a_dir, col.metadata(), 2, lambda i: made[i])
    in_flight = []

    def make(i):
        in_flight.append(sorted(col.__dict__.get("_started", {})))
        return col.make_shard(i)

    ds.write_shards(b_dir, col.metadata(), 2, make, prepare=col.prepare_shard)
    assert in_flight == [[0, 1], [1]] and not col.__dict__.get("_started")
    _assert_same_shards(a_dir, b_dir, 2)


def test_the_rollout_is_called_from_the_device_thread(col, shard0, monkeypatch):
    """start_shard returns while the rollout's call has not (on the GPU that call returns only near the
    program's end): the loop copies and writes the previous shard meanwhile. The shard is unchanged."""
    release, seen = threading.Event(), {}
    real = col._rollout

    def rollout(*args):
        seen["thread"] = threading.current_thread().name
        seen["released"] = release.wait(timeout=120)  # False if start_shard waited for this call
        time.sleep(0.5)  # device work that finish_shard must wait for ('wait')
        return real(*args)

    monkeypatch.setattr(col, "_rollout", rollout)
    started = col.start_shard(0, prefetch_next=False)
    release.set()
    out = col.finish_shard(started)
    assert seen == {"thread": seen["thread"], "released": True} and seen["thread"].startswith("coil-device")
    t = out["_time"]
    assert 0.0 <= t["dispatch"] <= t["rollout"]
    assert 0.5 <= t["wait"] and 0.0 <= t["copy"] <= t["rollout"]
    for k in ("success", "points", "keypoints", "actions"):
        np.testing.assert_array_equal(out[k], shard0[k], err_msg=k)


def test_resume_fake_generator_skips_done_shards(col, tmp_path):
    dims = col.dims()
    calls = []

    def fake(i):
        calls.append(i)
        arrays = ds.empty_arrays(1 + i % 2, dims)
        arrays["seed"][:] = i
        return arrays, {"attempts": {"random_6dof": 2}, "success": {"random_6dof": 1 + i % 2}}

    root = str(tmp_path)
    ds.write_shards(root, col.metadata(), 3, fake)
    assert calls == [0, 1, 2]
    os.remove(os.path.join(root, ds.shard_name(1)))            # lost shard
    calls.clear()
    w = ds.write_shards(root, col.metadata(), 4, fake)
    assert calls == [1, 3]
    assert [s["index"] for s in w.meta["shards"]] == [0, 1, 2, 3]
    d = ds.Dataset(root)
    assert d.num_episodes == 1 + 2 + 1 + 2


def test_controller_closes_the_gripper_at_most_gripper_speed_and_opens_at_once(col):
    """The opening target moves towards 0.085 (1 - g) m, closing by at most GRIPPER_SPEED * ctrl_dt per
    control step (the fingers meet the object slowly) and opening in one step; the arm's targets are the
    IK's whatever the gripper does."""
    import types

    import jax.numpy as jnp

    from coil_jax.control import ik
    from franka_scene import robot

    home = jnp.asarray(col.env.mj_model.key_ctrl[0], jnp.float32)   # [8]: home joints, gripper open
    pos, quat = np.array([0.45, 0.0, 0.35]), np.array([0.0, 1.0, 0.0, 0.0])
    step = robot.GRIPPER_SPEED * float(col.cfg.sim.ctrl_dt)
    full = float(robot.GRIPPER_MAX_OPENING)

    def ctrl_after(opening, g):
        d = types.SimpleNamespace(ctrl=home.at[7].set(opening))
        return np.asarray(col.controller(d, prim.action_from_target(jnp.asarray(pos), jnp.asarray(quat),
                                                                    jnp.float32(g))))

    # closing from open: one step of the limit; a target that is nearer than one step is reached exactly
    np.testing.assert_allclose(ctrl_after(full, 1.0)[7], full - step, atol=1e-6)
    np.testing.assert_allclose(ctrl_after(0.4 * step, 1.0)[7], 0.0, atol=1e-6)
    np.testing.assert_allclose(ctrl_after(full, 0.5)[7], full - step, atol=1e-6)
    # opening (and a half-open command from closed) is not rate-limited
    np.testing.assert_allclose(ctrl_after(0.0, 0.0)[7], full, atol=1e-6)
    np.testing.assert_allclose(ctrl_after(0.0, 0.5)[7], 0.5 * full, atol=1e-6)
    # the arm's joint targets equal the plain IK controller's
    ref = ik.controller_ctrl(ik.prepare(col.env.mj_model), home[:7],
                             prim.action_from_target(jnp.asarray(pos), jnp.asarray(quat), jnp.float32(1.0)),
                             float(col.cfg.sim.ctrl_dt), iters=int(col.cfg.ik_iters))
    np.testing.assert_allclose(ctrl_after(full, 1.0)[:7], np.asarray(ref)[:7], atol=1e-6)
    # a full close from open takes ceil(GRIPPER_MAX_OPENING / step) control steps
    o, n = full, 0
    while o > 0:
        o, n = float(ctrl_after(o, 1.0)[7]), n + 1
    assert n == int(np.ceil(full / step - 1e-9))


def test_rollout_parts_carry_named_scopes_for_profiles(col):
    # bench_collect --profile splits the rollout's device time by these scopes (benchmarks/profile.py)
    import re

    _, _, st, lab, key = col.rollout_inputs(0)
    text = col._rollout.lower(st, lab, key).as_text(debug_info=True)
    for scope in ("plan", "point_cloud", "labels", "primitive", "controller", "physics"):
        assert re.search(r"[/(]%s[/)]" % scope, text), scope
    assert re.search(r"physics\)?/[^\"]*step", text)  # the MJX step runs inside the physics scope


def _random_6dof_envs(out):
    envs = np.nonzero(out["primitive"] == prim.RANDOM_6DOF)[0]
    assert envs.size, "the shard has no random 6-DoF episode to check"
    return envs


def test_hold_check_recomputes_the_collectors_held_flag(col, shard0):
    """replay.hold_check, numpy on the recorded frames, agrees with the grasp monitor the rollout ran in JAX."""
    from coil_jax.data import replay

    for e in _random_6dof_envs(shard0):
        h = replay.hold_check(col.cfg, shard0["slot_pos"][e], shard0["tcp_pose"][e], int(shard0["grasp_slot"][e]))
        assert h["held"] == bool(shard0["why"]["held"][e]), (e, h)
    with pytest.raises(ValueError, match="slot_pos"):
        replay.hold_check(col.cfg, shard0["slot_pos"][0, :10], shard0["tcp_pose"][0, :10], 0)


def test_mujoco_c_replay_follows_the_recorded_episode(col, shard0):
    """The recorded actions replayed in MuJoCo C on each random 6-DoF episode's scene reproduce what MJX
    recorded: the TCP within 1 mm over the whole episode, the grasped body within 1 mm until the release
    (after it, a dropped object's bounce is chaotic), the same `held` verdict with the same drift (1 mm),
    and the arm at a torque limit in under 1% of the substeps. With the targets ramped across the substeps
    (sim config.ctrl_interp) the arm stays inside its limits; a held step saturated joint 2 from the
    pregrasp on and C then dropped grasps MJX kept (docs/RESULTS.md, section 5, bench-collect)."""
    from coil_jax.data import replay

    params = col.sample(0)
    t_rel = int(prim.key_times(col.cfg.phases, prim.RANDOM_6DOF)[prim.K6_MOVE])
    for e in _random_6dof_envs(shard0):
        g = int(shard0["grasp_slot"][e])
        r = replay.replay_in_mujoco(col, params, int(e), shard0["actions"][e])
        assert r["tcp_pose"].shape == shard0["tcp_pose"][e].shape
        assert r["slot_pos"].shape == shard0["slot_pos"][e].shape
        assert r["saturated"].shape == (col.T, col.env.n_substeps, col.env.mj_model.nu)
        np.testing.assert_allclose(r["tcp_pose"][:, :3], shard0["tcp_pose"][e, :, :3], atol=1e-3)
        np.testing.assert_allclose(r["slot_pos"][:t_rel + 1, g], shard0["slot_pos"][e, :t_rel + 1, g], atol=1e-3)
        c_hold = replay.hold_check(col.cfg, r["slot_pos"], r["tcp_pose"], g)
        j_hold = replay.hold_check(col.cfg, shard0["slot_pos"][e], shard0["tcp_pose"][e], g)
        assert c_hold["held"] == j_hold["held"] and abs(c_hold["hold_dev"] - j_hold["hold_dev"]) < 1e-3
        assert r["saturated"][:, :, :7].any(-1).mean() < 0.01
    e = int(e)  # the last replayed episode (r) from here on
    with pytest.raises(ValueError, match="actions"):
        replay.replay_in_mujoco(col, params, e, shard0["actions"][e, :, :7])
    with pytest.raises(ValueError, match="unclamped"):
        replay.replay_in_mujoco(col, params, e, shard0["actions"][e], unclamped=[8])
    # lifting the arm's torque limits changes little in an arm that stays inside them, and leaves the
    # model's own limits untouched
    r_free = replay.replay_in_mujoco(col, params, e, shard0["actions"][e], unclamped=range(7))
    np.testing.assert_allclose(r_free["tcp_pose"][:, :3], r["tcp_pose"][:, :3], atol=1e-3)
    assert col.env.mj_model.actuator_forcelimited.all()


def test_sim_solver_overrides_reach_the_env():
    """cfg.sim's solver keys (None = the sim default) set the env's MuJoCo options; cfg.sim.ctrl_interp its
    substep targets."""
    import mujoco

    from coil_jax import sim

    c = tiny_config()
    default = collect.Collector(c).env.mj_model.opt
    assert (default.iterations, default.ls_iterations) == (sim.default_config().solver.iterations,
                                                          sim.default_config().solver.ls_iterations)
    c.sim.iterations, c.sim.ls_iterations, c.sim.cone, c.sim.impratio = 7, 3, "elliptic", 2.5
    c.sim.ctrl_interp = "hold"
    env = collect.Collector(c).env
    opt = env.mj_model.opt
    assert (opt.iterations, opt.ls_iterations, opt.impratio) == (7, 3, 2.5)
    assert opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert env.config.ctrl_interp == "hold" and sim.default_config().ctrl_interp == "linear"
    del c.sim["ctrl_interp"]  # a config saved before the option: the targets were held
    assert collect.Collector(c).env.config.ctrl_interp == "hold"
