"""experiments.probe_yaw: its synthetic scenes carry the yaw they are labelled with, its error metric, a run."""
import json

import numpy as np
import pytest

from experiments import probe_yaw

STEPS_HEAD = 400


def test_scenes_are_labelled_with_the_object_yaw():
    obs, spec, target, psi = probe_yaw.scenes(np.random.default_rng(0), 64, kp_on_object=4)
    pts = np.asarray(obs.points)
    # object A's 60 cloud points: their principal horizontal axis (numpy PCA) is the labelled yaw
    a = pts[:, :60, :2] - pts[:, :60, :2].mean(1, keepdims=True)
    _, v = np.linalg.eigh(np.einsum("bki,bkj->bij", a, a))
    est = np.arctan2(v[:, 1, -1], v[:, 0, -1])
    assert np.median(probe_yaw.yaw_error_deg(np.stack([np.cos(2 * est), np.sin(2 * est)], -1), psi)) < 3.0
    np.testing.assert_allclose(np.asarray(target), np.stack([np.cos(2 * psi), np.sin(2 * psi)], -1), atol=1e-6)
    # the spec moves A's 4 keypoints (lifted 10 cm by the last step) and keeps B's still; c[0] = u
    c, u = np.asarray(spec.targets), np.asarray(obs.keypoints)
    np.testing.assert_allclose(c[:, 0], u, atol=1e-6)
    np.testing.assert_allclose(c[:, -1, :4, 2] - u[:, :4, 2], 0.1, atol=1e-6)
    np.testing.assert_allclose(c[:, :, 4:], np.broadcast_to(u[:, None, 4:], c[:, :, 4:].shape), atol=1e-6)
    with pytest.raises(ValueError, match="kp_on_object"):
        probe_yaw.scenes(np.random.default_rng(0), 2, kp_on_object=9)


def test_yaw_error_is_an_axis_error_modulo_180():
    psi = np.array([0.1, 0.1, 3.0, 1.0])
    est = np.array([0.1 + np.pi, 0.1 + np.pi / 2, 3.0 - np.pi + 0.2, 1.0 - 0.3])
    pred = np.stack([np.cos(2 * est), np.sin(2 * est)], -1) * 2.5  # the readout's scale does not matter
    np.testing.assert_allclose(probe_yaw.yaw_error_deg(pred, psi), np.degrees([0.0, np.pi / 2, 0.2, 0.3]), atol=1e-6)


def test_probe_runs_and_writes_its_rows(tmp_path):
    out = tmp_path / "probe.json"
    rows = probe_yaw.main(["--steps=2", "--variants=cloud_local", f"--out={out}"])
    assert [r["variant"] for r in rows] == ["cloud_local"] and json.loads(out.read_text()) == rows
    assert 0.0 <= rows[0]["yaw_err_median_deg"] <= 90.0 and rows[0]["kp_on_object"] == 0
    with pytest.raises(SystemExit, match="unknown"):
        probe_yaw.main(["--variants=nope"])


def test_grasp_chunks_close_across_the_object_and_read_back_its_yaw():
    psi = np.random.default_rng(2).uniform(0.0, np.pi, 200)
    a = probe_yaw.grasp_chunk(psi, horizon=4)
    assert a.shape == (200, 4, 10)
    x, y = a[0, 0, 3:6].astype(np.float64), a[0, 0, 6:9].astype(np.float64)
    axis = np.stack([np.cos(psi), np.sin(psi), np.zeros_like(psi)], -1)
    # a proper rotation: orthonormal columns, the approach z = x cross y straight down
    np.testing.assert_allclose(np.cross(x, y), [0.0, 0.0, -1.0], atol=1e-6)
    np.testing.assert_allclose(np.einsum("bi,bi->b", a[:, 0, 6:9], axis), 0.0, atol=1e-6)  # closing across
    assert (a[:, :, 7] >= 0).all()                                  # the mirror grasp with y_y >= 0
    np.testing.assert_allclose(probe_yaw.yaw_error_deg(probe_yaw.chunk_yaw(a), psi), 0.0, atol=1e-3)


def test_flow_target_trains_the_policy_and_samples_its_chunks(tmp_path):
    rows = probe_yaw.main(["--steps=2", "--variants=kp_moving", "--target=flow", f"--out={tmp_path / 'f.json'}"])
    assert rows[0]["target"] == "flow" and 0.0 <= rows[0]["yaw_err_median_deg"] <= 90.0
    with pytest.raises(ValueError, match="target must be one of"):
        probe_yaw.run("kp", None, 4, 1, target="nope")


def test_head_control_learns_the_yaw_it_is_given():
    # the flow path's control: the head alone, conditioned on the true (cos 2 psi, sin 2 psi), learns to sample
    # grasps across the box (a random yaw scores 45 deg), through the same loss, sampler and chunk read-out
    from experiments.configs import train_default

    row = probe_yaw.run("kp8", train_default.get_config().model, 8, steps=STEPS_HEAD, target="head")
    assert row["target"] == "head" and row["yaw_err_median_deg"] < 15.0, row


def test_set_overrides_the_model_config_of_every_variant():
    rows = probe_yaw.main(["--steps=2", "--variants=cloud_local", "--set", "tau_beta_a=1.0",
                           "--set", "tau_beta_b=1.5"])
    assert rows[0]["set"] == {"tau_beta_a": 1.0, "tau_beta_b": 1.5}
    m = {"tau_beta_a": 1.5, "spec_offsets": False, "keypoint_center": "none", "unet_down_dims": (32, 64)}
    assert [probe_yaw.parse_set(kv, m) for kv in ("tau_beta_a=1", "spec_offsets=True", "keypoint_center=moving",
                                                   "unet_down_dims=(16, 32)")] == [
        ("tau_beta_a", 1.0), ("spec_offsets", True), ("keypoint_center", "moving"), ("unet_down_dims", (16, 32))]
    for bad in ("nope=1", "tau_beta_a", "tau_beta_a=fast", "spec_offsets=1"):
        with pytest.raises(SystemExit, match="--set"):
            probe_yaw.main(["--steps=1", "--variants=kp", "--set", bad])


def test_approach_turns_the_hand_from_home_to_the_grasp():
    rng = np.random.default_rng(3)
    psi = rng.uniform(0.0, np.pi, 300)
    goal = probe_yaw.grasp_axis(psi)
    home = np.full_like(psi, np.pi / 2)
    # the grasp axis is grasp_chunk's closing axis
    np.testing.assert_allclose(probe_yaw.axis_error_deg(probe_yaw.grasp_chunk(psi, 1)[:, 0, 3:9], goal), 0.0,
                               atol=1e-4)
    t, proprio, chunk, end = probe_yaw.approach(rng, psi, horizon=16, t=0)
    np.testing.assert_allclose(probe_yaw.axis_error_deg(proprio[:, 11:17], home), 0.0, atol=1e-4)  # at home
    assert np.all(proprio[:, :11] == 0) and chunk.shape == (300, 16, 10)
    # the chunk's step i is frame i of the minimum-jerk turn: at i = T/2 halfway (numpy: the angle bisector)
    half = probe_yaw.TURN_FRAMES // 2
    np.testing.assert_allclose(probe_yaw.axis_error_deg(chunk[:, half, 3:9], (home + goal) / 2), 0.0, atol=1e-3)
    np.testing.assert_allclose(probe_yaw.axis_error_deg(chunk[:, -1, 3:9], end), 0.0, atol=1e-3)
    # after the turn the hand holds the grasp
    _, proprio, chunk, _ = probe_yaw.approach(rng, psi, 16, t=probe_yaw.TURN_FRAMES)
    np.testing.assert_allclose(probe_yaw.axis_error_deg(proprio[:, 11:17], goal), 0.0, atol=1e-3)
    np.testing.assert_allclose(probe_yaw.axis_error_deg(chunk.reshape(-1, 10)[:, 3:9], np.repeat(goal, 16)), 0.0,
                               atol=1e-3)
    # frames: uniform over the episode, plus the early share at t < EARLY_FRAMES
    t = np.concatenate([probe_yaw.approach(rng, psi, 16, early_fraction=0.5)[0] for _ in range(20)])
    assert t.min() >= 0 and t.max() < probe_yaw.EPISODE_FRAMES
    base = probe_yaw.EARLY_FRAMES / probe_yaw.EPISODE_FRAMES
    np.testing.assert_allclose((t < probe_yaw.EARLY_FRAMES).mean(), 0.5 + 0.5 * base, atol=0.03)


def test_episode_mode_scores_the_home_frame_against_holding_still(tmp_path):
    rows = probe_yaw.main(["--steps=2", "--variants=kp_moving", "--target=flow", "--episode",
                           "--early-fraction=0.5"])
    r = rows[0]
    assert r["episode"] and r["early_fraction"] == 0.5 and 0.0 <= r["yaw_err_median_deg"] <= 90.0
    # holding still at home: the grasp is a median 45 deg away (uniform object yaw), 74% of it by chunk step 15
    assert 25.0 < r["hold_err_median_deg"] < 40.0, r
    with pytest.raises(ValueError, match="episode"):
        probe_yaw.run("kp", None, 4, 1, target="head", episode=True)
