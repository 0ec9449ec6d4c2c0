"""SimRobot end to end through coil_jax.deploy.run_episode with the multi-view tracking stack."""
import numpy as np
import pytest

import coil_jax

coil_jax.enable_compilation_cache()


def test_sim_robot_replays_the_oracle_through_run_episode():
    from coil_jax.deploy import sim_robot
    from coil_jax.deploy.loop import LoopConfig, run_episode
    from coil_jax.eval import rollout, specs as eval_specs
    from coil_jax.tracking import MultiViewTracker, SyntheticTracker

    ev = rollout.Evaluator("pick_place")
    batch = ev.make_batch(seed=0, num_envs=3)  # the scenes (and compiled oracle) of tests/test_eval.py
    oracle = ev.run_oracle(batch)
    i = int(np.argmax(oracle["success"]))
    assert oracle["success"][i]
    robot = sim_robot.SimRobot(evaluator=ev, batch=batch, index=i)
    spec = eval_specs.spec_from_tracks(oracle["keypoints"][i], oracle["kp_slot"][i], 8, 12)
    kp_slot, kp_local = robot.dense_keypoints()
    idx = ev.spec_indices([spec], oracle["keypoints"][i:i + 1, 0])[0, :spec.num_keypoints]
    obs0 = robot.observe()
    assert obs0.num_cameras == 2 and obs0.depths[0].shape == (ev.config.camera_height, ev.config.camera_width)
    assert obs0.proprio.shape == (17,)
    # the rendered depth agrees with the keypoints' projected depth where they are visible (pixel convention)
    from coil_jax.tracking import project, sample_depth
    kp, vis = robot.keypoints(kp_slot[idx], kp_local[idx])
    uv, z = project(kp, obs0.intrinsics[0], obs0.extrinsics[0])
    d = sample_depth(obs0.depths[0], uv)
    ok = vis[:, 0] & np.isfinite(d)
    assert ok.any() and np.median(np.abs(d[ok] - z[ok])) < 0.02

    truth_log = []
    src0 = robot.tracker_source(0, kp_slot[idx], kp_local[idx])

    def logged(t):  # camera 0's source is read once per tick (init at tick 0, then every step)
        kp_t, occ = src0(t)
        truth_log.append(kp_t)
        return kp_t, occ

    sources = [logged, robot.tracker_source(1, kp_slot[idx], kp_local[idx])]
    trackers = [SyntheticTracker(obs0.intrinsics[c], obs0.extrinsics[c], (ev.config.camera_height,
                                                                           ev.config.camera_width),
                                 sources[c], pixel_noise=0.3, seed=c)
                for c in range(2)]
    actions = oracle["actions"][i]
    calls = []

    def replay(obs, spec_batch, rng):
        t = 8 * len(calls)
        calls.append(t)
        assert np.asarray(obs.keypoints).shape[1] == spec.num_keypoints
        return actions[np.clip(t + np.arange(8), 0, len(actions) - 1)][None]

    result = run_episode(robot, replay, spec, MultiViewTracker(trackers),
                         LoopConfig(max_steps=ev.length, goal_tolerance=None, realtime=False, print_table=False,
                                    num_points=256))
    assert result.steps == ev.length and robot.num_commands == ev.length
    assert len(calls) == -(-ev.length // 8)
    assert robot.success()
    # fused tracks follow the truth while visible (over the whole episode; at 64 x 36 px single entries near
    # depth edges can be off by centimetres, the carrot ends inside the bin, occluded)
    if len(truth_log) == result.steps:
        truth = np.stack(truth_log)
        err = np.linalg.norm(result.keypoints - truth, axis=-1)
        seen = result.visible
        assert seen.mean() > 0.3 and np.median(err[seen]) < 0.02
