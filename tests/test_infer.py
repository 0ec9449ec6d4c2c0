"""infer / load_policy: validation errors, bucketing without recompilation, batching, un-normalisation."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import coil_jax
from coil_jax.policy import init_params, model_config
from coil_jax.policy.config import config_from_json, config_to_json
from coil_jax.policy.inference import InferFn, infer, load_policy, make_bundle, make_infer

REST = np.array([0.5, 0.0, 0.3, 1, 0, 0, 0, 1, 0, 0.5], np.float32)  # a valid action: identity r6, g = 0.5


def _norm_stats(config, action_std=0.1):
    return {"action_mean": REST, "action_std": np.full(10, action_std, np.float32),
            "proprio_mean": np.linspace(-1, 1, config.proprio_dim).astype(np.float32),
            "proprio_std": np.full(config.proprio_dim, 2.0, np.float32)}


@pytest.fixture(scope="module")
def policy():
    config = model_config("tiny")
    model_params = init_params(config, jax.random.PRNGKey(0))
    return config, make_bundle(model_params, config, _norm_stats(config))


def _inputs(config, N=100, H=5, K=3, seed=0):
    """Unbatched raw inputs as a deployment loop would pass them (dicts, masks omitted)."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform([0.2, -0.3, 0.0], [0.7, 0.3, 0.2], size=(N, 3)).astype(np.float32)
    kp = pts[:K].copy()
    targets = kp[None] + np.linspace(0, 0.2, H)[:, None, None].astype(np.float32) * np.array([1, 0, 0], np.float32)
    obs = {"points": pts, "keypoints": kp, "proprio": rng.normal(size=config.proprio_dim).astype(np.float32)}
    return obs, {"targets": targets}


def test_unbatched_output_is_a_valid_action_chunk(policy):
    config, params = policy
    obs, spec = _inputs(config)
    a = np.asarray(infer(params, obs, spec, jax.random.PRNGKey(0)))
    assert a.shape == (config.action_horizon, 10)
    np.testing.assert_allclose(np.linalg.norm(a[:, 3:6], axis=-1), 1, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(a[:, 6:9], axis=-1), 1, atol=1e-5)
    np.testing.assert_allclose(np.sum(a[:, 3:6] * a[:, 6:9], -1), 0, atol=1e-5)
    assert np.all((a[:, 9] >= 0) & (a[:, 9] <= 1))
    # Actions are un-normalised: with a tiny action std they collapse onto the mean.
    tight = make_bundle(params.model, config, _norm_stats(config, action_std=1e-4))
    b = np.asarray(infer(tight, obs, spec, jax.random.PRNGKey(0)))
    np.testing.assert_allclose(b, np.broadcast_to(REST, b.shape), atol=2e-3)
    # Raw params + config + norm_stats is the same call.
    c = infer(params.model, obs, spec, jax.random.PRNGKey(0), config=config, norm_stats=_norm_stats(config))
    np.testing.assert_allclose(c, a, atol=1e-6)


def test_batched_matches_unbatched_with_per_sample_keys(policy):
    config, params = policy
    (o1, s1), (o2, s2) = _inputs(config, H=5, K=3, seed=1), _inputs(config, H=5, K=3, seed=2)
    # Sample 2 uses only 4 of its 5 steps and 2 of its 3 keypoints, through the masks.
    obs = {k: np.stack([o1[k], o2[k]]) for k in o1}
    spec = {"targets": np.stack([s1["targets"], s2["targets"]]),
            "step_mask": np.array([[1, 1, 1, 1, 1], [1, 1, 1, 1, 0]], bool),
            "keypoint_mask": np.array([[1, 1, 1], [1, 1, 0]], bool)}
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    batched = np.asarray(infer(params, obs, spec, keys))
    a1 = infer(params, o1, s1, keys[0])
    o2_small = dict(o2, keypoints=o2["keypoints"][:2])
    a2 = infer(params, o2_small, {"targets": s2["targets"][:4, :2]}, keys[1])
    np.testing.assert_allclose(batched[0], a1, atol=1e-4)
    np.testing.assert_allclose(batched[1], a2, atol=1e-4)
    assert np.max(np.abs(batched[0] - batched[1])) > 1e-3


def test_same_bucket_never_recompiles(policy):
    config, params = policy
    fn = InferFn(config)  # fresh, so the trace count starts at zero
    rng = jax.random.PRNGKey(0)
    # tiny buckets: H in (4, 8, ...), K in (4, 8, ...), N a power of two >= 64.
    for N, H, K in [(100, 5, 3), (120, 8, 4), (65, 6, 1), (128, 2 + 3, 2)]:
        obs, spec = _inputs(config, N=N, H=H, K=K)
        a = fn(params, obs, spec, rng)
        assert a.shape == (config.action_horizon, 10)
    assert fn.num_traces == 1
    obs, spec = _inputs(config, N=100, H=9, K=3)  # next H bucket: one new program
    fn(params, obs, spec, rng)
    assert fn.num_traces == 2
    # make_infer shares one compiled function per config; infer goes through the same cache.
    assert make_infer(config) is make_infer(config_from_json(config_to_json(config)))


def _bad(config, **overrides):
    obs, spec = _inputs(config)
    for k, v in overrides.items():
        (spec if k in ("targets", "step_mask", "keypoint_mask") else obs)[k] = v
    return obs, spec


def _nan_at(x, idx):
    x = np.array(x)
    x[idx] = np.nan
    return x


CASES = {
    "points_shape": (dict(points=np.zeros((100, 2), np.float32)), "points"),
    "keypoints_K": (dict(keypoints=np.zeros((4, 3), np.float32) + 0.3), "keypoints"),
    "proprio_dim": (dict(proprio=np.zeros(5, np.float32)), "proprio"),
    "targets_rank": (dict(targets=np.zeros((5, 3), np.float32)), "targets"),
    "step_mask_shape": (dict(step_mask=np.ones(4, bool)), "step_mask"),
    "H_lt_2": (dict(targets=np.full((1, 3, 3), 0.3, np.float32)), "H >= 2"),
    "valid_H_lt_2": (dict(step_mask=np.array([1, 0, 0, 0, 0], bool)), "step_mask"),
    "K_lt_1": (dict(targets=np.zeros((5, 0, 3), np.float32), keypoints=np.zeros((0, 3), np.float32)), "K >= 1"),
    "no_valid_keypoint": (dict(keypoint_mask=np.zeros(3, bool)), "keypoint_mask"),
    "H_gt_max": (dict(targets=np.full((33, 3, 3), 0.3, np.float32)), "h_max"),
    "nan_keypoints": (dict(keypoints=_nan_at(np.full((3, 3), 0.3, np.float32), (1, 2))), "keypoints: contains NaN"),
    "nan_targets": (dict(targets=_nan_at(np.full((5, 3, 3), 0.3, np.float32), (2, 0, 1))), "targets: contains NaN"),
    "nan_proprio": (dict(proprio=_nan_at(np.zeros(17, np.float32), 3)), "proprio: contains NaN"),
    "points_outside": (dict(points=np.full((100, 3), 3.0, np.float32)), "points: coordinates outside"),
    "targets_outside": (dict(targets=np.full((5, 3, 3), -2.0, np.float32)), "targets: coordinates outside"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_inputs_raise_value_error_naming_the_field(policy, case):
    config, params = policy
    overrides, message = CASES[case]
    obs, spec = _bad(config, **overrides)
    with pytest.raises(ValueError, match=message):
        infer(params, obs, spec, jax.random.PRNGKey(0))


def test_masked_entries_are_not_validated(policy):
    # NaN / out-of-workspace values in masked padding are fine: they never reach the output.
    config, params = policy
    obs, spec = _inputs(config, H=5, K=3)
    obs["points"] = np.concatenate([obs["points"], np.full((4, 3), np.nan, np.float32)])
    obs["points_mask"] = np.arange(104) < 100
    spec["targets"] = spec["targets"].copy()
    spec["targets"][4] = 9.0
    spec["step_mask"] = np.arange(5) < 4
    a = np.asarray(infer(params, obs, spec, jax.random.PRNGKey(0)))
    ref_obs, ref_spec = _inputs(config, H=5, K=3)
    ref = np.asarray(infer(params, ref_obs, {"targets": ref_spec["targets"][:4]}, jax.random.PRNGKey(0)))
    np.testing.assert_allclose(a, ref, atol=1e-4)


def test_specs_beyond_the_trained_range_are_refused_whatever_the_padding(policy):
    """A policy trained on H <= 4, K <= 2 refuses 5 valid steps or 3 valid keypoints, padded or not, and takes
    a spec inside the range padded beyond it (the evaluator's host-side check: test_eval)."""
    import ml_collections

    from coil_jax.policy.config import check_spec_size, spec_limits

    config, params = policy
    trained = ml_collections.ConfigDict(config.to_dict())
    trained.trained_h_max, trained.trained_k_max = 4, 2
    bundle = make_bundle(params.model, trained, _norm_stats(trained))
    assert spec_limits(trained) == (4, 2) and spec_limits(config) == (config.h_max, config.k_max)
    obs, spec = _inputs(trained, H=5, K=3)
    with pytest.raises(ValueError, match=r"5 valid spec steps \(H\) exceeds 4, the largest this policy was "
                                         r"trained on \(augment.h_max"):
        infer(bundle, obs, spec, jax.random.PRNGKey(0))
    spec["step_mask"] = np.arange(5) < 4  # 4 valid steps, still 3 keypoints
    with pytest.raises(ValueError, match=r"3 valid spec keypoints \(K\) exceeds 2.*augment.k_max"):
        infer(bundle, obs, spec, jax.random.PRNGKey(0))
    spec["keypoint_mask"] = np.arange(3) < 2  # inside the range, padded to 5 x 3: accepted, same as unpadded
    a = np.asarray(infer(bundle, obs, spec, jax.random.PRNGKey(0)))
    obs2 = dict(obs, keypoints=obs["keypoints"][:2])
    ref = np.asarray(infer(bundle, obs2, {"targets": spec["targets"][:4, :2]}, jax.random.PRNGKey(0)))
    np.testing.assert_allclose(a, ref, atol=1e-4)
    check_spec_size(trained, 4, 2)
    with pytest.raises(ValueError, match="specs: 3 valid spec keypoints"):
        check_spec_size(trained, 4, 3, "specs")
    with pytest.raises(ValueError, match=f"exceeds {config.h_max}, model.h_max"):  # untrained: the model's limit
        check_spec_size(config, config.h_max + 1, 1)


def test_load_policy_from_a_trainer_checkpoint(policy, tmp_path):
    """Round trip through the trainer's checkpoint format (coil_jax.train.checkpoints)."""
    import ml_collections

    from coil_jax.train import checkpoints

    config, params = policy
    stats = _norm_stats(config)
    full = ml_collections.ConfigDict({"model": config.to_dict(), "seed": 0})
    ckpt = checkpoints.Checkpointer(str(tmp_path), async_save=False)
    # Only the EMA weights are used for inference; make the raw weights different to check which is read.
    raw = jax.tree.map(lambda x: x + 1.0, params.model)
    ckpt.save(7, {"params": raw, "ema_params": params.model}, {"seed": 0, "next_step": 8})
    ckpt.close()
    checkpoints.write_sidecars(str(tmp_path), full, stats)

    loaded = load_policy(str(tmp_path))
    obs, spec = _inputs(config)
    a = loaded(obs, spec, jax.random.PRNGKey(1))
    np.testing.assert_allclose(a, infer(params, obs, spec, jax.random.PRNGKey(1)), atol=1e-6)
    assert loaded.model_config.embed_dim == config.embed_dim and set(loaded.norm_stats) == set(stats)
    np.testing.assert_allclose(loaded.params.action_mean, stats["action_mean"])
    # The package-level entry points are these functions.
    assert coil_jax.infer is infer and coil_jax.load_policy is load_policy


def test_an_untrained_policy_has_the_runs_architecture_and_normalisation(policy, tmp_path):
    """Before a run's first checkpoint, its sidecars give the policy every compiled program depends on: the
    model config, the normalisation and parameters of the trained ones' structure, shapes and dtypes (the
    weights are arguments), so what it compiles serves the trained policy (experiments.evaluate --prepare=all)."""
    import ml_collections

    from coil_jax.policy.inference import untrained_policy
    from coil_jax.train import checkpoints

    config, params = policy
    stats = _norm_stats(config)
    full = ml_collections.ConfigDict({"model": config.to_dict(), "seed": 0})
    checkpoints.write_sidecars(str(tmp_path / "early"), full, stats)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        load_policy(str(tmp_path / "early"))
    early = untrained_policy(str(tmp_path / "early"), seed=3)
    ckpt = checkpoints.Checkpointer(str(tmp_path / "trained"), async_save=False)
    ckpt.save(7, {"params": params.model, "ema_params": params.model}, {"seed": 0, "next_step": 8})
    ckpt.close()
    checkpoints.write_sidecars(str(tmp_path / "trained"), full, stats)
    trained = load_policy(str(tmp_path / "trained"))
    assert early.infer is trained.infer  # one InferFn (and compiled program) per architecture
    assert jax.tree.structure(early.params) == jax.tree.structure(trained.params)
    spec = lambda p: jax.tree.map(lambda x: (x.shape, x.dtype), p)  # noqa: E731
    assert spec(early.params) == spec(trained.params)
    np.testing.assert_array_equal(early.params.action_std, trained.params.action_std)
    w_early, w_trained = (np.concatenate([np.ravel(x) for x in jax.tree.leaves(p.params.model)])
                          for p in (early, trained))
    assert not np.allclose(w_early, w_trained)  # fresh weights, not the checkpoint's


def test_infer_core_is_jittable_end_to_end(policy):
    """Under an outer jit only static checks run; the result matches the eager-validated path."""
    config, params = policy
    obs, spec = _inputs(config, N=64, H=4, K=4)
    eager = infer(params, obs, spec, jax.random.PRNGKey(2))
    jitted = jax.jit(lambda p, o, s, r: infer(p, o, s, r))(params, obs, spec, jax.random.PRNGKey(2))
    np.testing.assert_allclose(jitted, eager, atol=1e-5)


def test_unrolled_loops_give_the_same_actions(policy):
    """config.unroll_loops (FPS and the Euler steps as straight-line code, for GPU latency) changes how
    the program is built, not what it computes."""
    config, params = policy
    unrolled = config_from_json(config_to_json(config))
    unrolled.unroll_loops = True
    bundle = make_bundle(params.model, unrolled, _norm_stats(config))
    obs, spec = _inputs(config, N=64, H=4, K=3, seed=5)
    a = np.asarray(infer(params, obs, spec, jax.random.PRNGKey(3)))
    b = np.asarray(infer(bundle, obs, spec, jax.random.PRNGKey(3)))
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("setting, rolled", [(None, True), (True, False), (False, True)])
def test_inference_resolves_automatic_unrolling_to_rolled_loops_and_keeps_an_explicit_setting(policy, setting,
                                                                                               rolled):
    """unroll_loops=None (auto) gives `infer` rolled loops on every backend (faster and quicker to compile on an
    H200, s54); an explicit True or False is kept. The program, lowered for CUDA, then holds the Euler steps' and
    farthest-point sampling's while loops exactly when rolled."""
    from jax import export

    from coil_jax.policy import inference

    config, params = policy
    c = config_from_json(config_to_json(config))
    c.unroll_loops = setting
    fn = InferFn(c)
    assert fn.model.config.unroll_loops is (not rolled)
    bundle = make_bundle(params.model, c, _norm_stats(config))
    obs, spec = _inputs(config, N=64, H=4, K=3)
    o, s, batched = inference.prepare_inputs(c, obs, spec)
    mlir = export.export(fn._call, platforms=["cuda"])(bundle, o, s, jnp.asarray(jax.random.PRNGKey(0)),
                                                      batched=batched).mlir_module()
    assert (mlir.count("stablehlo.while") >= 2) is rolled


def test_unrolled_infer_lowers_for_a_gpu_without_loops(policy):
    """With the GPU's unrolled loops the whole `infer` program, lowered for CUDA, holds no while loop (XLA runs
    one trip by trip from the host, each trip a wait; the normalised step positions' cumulative sum was one
    until session 51)."""
    from jax import export

    from coil_jax.policy import inference

    config, params = policy
    unrolled = config_from_json(config_to_json(config))
    unrolled.unroll_loops = True
    bundle = make_bundle(params.model, unrolled, _norm_stats(config))
    fn = make_infer(unrolled)
    obs, spec = _inputs(config, N=64, H=4, K=3)
    o, s, batched = inference.prepare_inputs(unrolled, obs, spec)
    lowered = export.export(fn._call, platforms=["cuda"])(bundle, o, s, jnp.asarray(jax.random.PRNGKey(0)),
                                                         batched=batched).mlir_module()
    assert lowered.count("stablehlo.while") == 0


def test_relative_action_positions_are_decoded_to_absolute(policy):
    """The same network output decoded with action_positions="relative" is the absolute chunk shifted by
    the current TCP position (raw proprio[8:11]); rotations and gripper are untouched."""
    config, params = policy
    rel_config = config_from_json(config_to_json(config))
    rel_config.action_positions = "relative"
    rel = make_bundle(params.model, rel_config, _norm_stats(config))
    obs, spec = _inputs(config)
    obs["proprio"][8:11] = [0.45, -0.12, 0.31]
    key = jax.random.PRNGKey(4)
    a_abs = np.asarray(infer(params, obs, spec, key))
    a_rel = np.asarray(infer(rel, obs, spec, key))
    np.testing.assert_allclose(a_rel[:, :3] - a_abs[:, :3], np.broadcast_to(obs["proprio"][8:11], (len(a_abs), 3)),
                               atol=1e-5)
    np.testing.assert_allclose(a_rel[:, 3:], a_abs[:, 3:], atol=1e-6)
    with pytest.raises(ValueError, match="action_positions"):
        bad = config_from_json(config_to_json(config))
        bad.action_positions = "delta"
        make_bundle(params.model, bad, _norm_stats(config))


def test_action_representation_round_trip():
    from coil_jax.policy.actions import actions_from_model, actions_to_model

    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 6, 10)).astype(np.float32)
    p = rng.normal(size=(4, 17)).astype(np.float32)
    r = actions_to_model(a, p, "relative")
    np.testing.assert_array_equal(r[..., :3], a[..., :3] - p[:, None, 8:11])
    np.testing.assert_array_equal(r[..., 3:], a[..., 3:])
    np.testing.assert_allclose(actions_from_model(r, p, "relative"), a, atol=1e-6)
    np.testing.assert_allclose(np.asarray(actions_to_model(jnp.asarray(a), jnp.asarray(p), "relative")), r, atol=1e-6)
    assert actions_to_model(a, p, "absolute") is a
