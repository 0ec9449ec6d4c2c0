"""COIL model: padding invariance, keypoint permutation equivariance, tokenisation, encodings, ablations."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coil_jax.policy import COILPolicy, Observation, SpecBatch, example_batch, flow, init_params, model_config
from coil_jax.policy import layers
from coil_jax.policy.config import validate
from coil_jax.policy.pointcloud_tokens import farthest_point_sampling, tokenize


def _ablation_config():
    c = model_config("tiny")
    c.spatio_temporal = False
    c.positional_encoding = "absolute"
    return c


def _offsets_config():
    c = model_config("tiny")
    c.spec_offsets = True
    return c


def _local_config():
    c = model_config("tiny")
    c.point_local_offsets = True
    return c


def _centered_config():
    c = model_config("tiny")
    c.keypoint_center = "moving"
    return c


CONFIGS = {"full": lambda: model_config("tiny"), "ablation": _ablation_config, "offsets": _offsets_config,
           "local": _local_config, "centered": _centered_config}


@pytest.fixture(scope="module", params=sorted(CONFIGS))
def setup(request):
    config = CONFIGS[request.param]()
    batch = example_batch(config, B=2, N=96, H=5, K=3)
    params = init_params(config, jax.random.PRNGKey(0), batch)
    model = COILPolicy(config)
    return config, model, params, batch


def _pad(obs, spec, N, H, K, seed=1, mask_value=False):
    """Pad to N points, H steps, K keypoints with random in-workspace garbage; masks set to mask_value."""
    rng = np.random.default_rng(seed)
    B, N0 = obs.points_mask.shape
    H0, K0 = spec.targets.shape[1:3]
    junk = lambda *s: rng.uniform(0.0, 0.5, size=s).astype(np.float32)  # noqa: E731
    points = np.concatenate([obs.points, junk(B, N - N0, 3)], 1)
    pmask = np.concatenate([obs.points_mask, np.full((B, N - N0), mask_value)], 1)
    kps = np.concatenate([obs.keypoints, junk(B, K - K0, 3)], 1)
    targets = np.concatenate([spec.targets, junk(B, H0, K - K0, 3)], 2)
    targets = np.concatenate([targets, junk(B, H - H0, K, 3)], 1)
    smask = np.concatenate([spec.step_mask, np.full((B, H - H0), mask_value)], 1)
    kmask = np.concatenate([spec.keypoint_mask, np.full((B, K - K0), mask_value)], 1)
    o = Observation(points=jnp.asarray(points), points_mask=jnp.asarray(pmask), keypoints=jnp.asarray(kps),
                    proprio=obs.proprio)
    s = SpecBatch(targets=jnp.asarray(targets), step_mask=jnp.asarray(smask), keypoint_mask=jnp.asarray(kmask))
    return o, s


@jax.jit
def _noise_tau(key):
    return jax.random.normal(key, (2, 8, 10)), jnp.array([0.3, 0.8])


def test_padding_never_changes_output(setup):
    config, model, params, (obs, spec, _) = setup
    x, tau = _noise_tau(jax.random.PRNGKey(3))
    vel = jax.jit(model.apply)
    v0 = vel(params, obs, spec, x, tau)
    obs_p, spec_p = _pad(obs, spec, N=128, H=8, K=8)
    v1 = vel(params, obs_p, spec_p, x, tau)
    np.testing.assert_allclose(v1, v0, atol=1e-5, rtol=1e-5)
    # The same padding, unmasked, must change the output (the check above is not vacuous).
    obs_u, spec_u = _pad(obs, spec, N=128, H=8, K=8, mask_value=True)
    assert np.max(np.abs(vel(params, obs_u, spec_u, x, tau) - v0)) > 1e-3

    # Sampled actions too (the noise depends only on B and the rng).
    sample = jax.jit(lambda p, o, s, r: flow.sample(model, p, o, s, r, num_steps=4))
    a0 = sample(params, obs, spec, jax.random.PRNGKey(5))
    a1 = sample(params, obs_p, spec_p, jax.random.PRNGKey(5))
    np.testing.assert_allclose(a1, a0, atol=1e-4, rtol=1e-4)


def test_keypoint_permutation_equivariance(setup):
    config, model, params, (obs, spec, _) = setup
    # Give the keypoints distinct masks so a wrong permutation of any one field would show.
    spec = spec.replace(keypoint_mask=jnp.array([[True, True, True], [True, False, True]]))
    perm = np.array([2, 0, 1])
    obs_p = obs.replace(keypoints=obs.keypoints[:, perm])
    spec_p = spec.replace(targets=spec.targets[:, :, perm], keypoint_mask=spec.keypoint_mask[:, perm])
    sample = jax.jit(lambda p, o, s, r: flow.sample(model, p, o, s, r, num_steps=4))
    a0 = sample(params, obs, spec, jax.random.PRNGKey(7))
    a1 = sample(params, obs_p, spec_p, jax.random.PRNGKey(7))
    np.testing.assert_allclose(a1, a0, atol=1e-4, rtol=1e-4)
    # Permuting u alone (breaking the u <-> c correspondence) must change the actions.
    a2 = sample(params, obs_p, spec, jax.random.PRNGKey(7))
    assert np.max(np.abs(a2 - a0)) > 1e-4


def test_shapes_and_ablation_structure(setup):
    config, model, params, (obs, spec, _) = setup
    cond = jax.jit(lambda p, o, s: model.apply(p, o, s, method="encode"))(params, obs, spec)
    n_parts = 3 if config.spatio_temporal else 4
    assert cond.shape == (2, n_parts * config.embed_dim) and cond.dtype == jnp.float32
    names = set(params["params"])
    if config.spatio_temporal:
        assert {"st_layers_0", "ctx_norm"} <= names and "temporal_layers_0" not in names
    else:  # no cross-attention anywhere: separate temporal / spatial encoders and a point encoder
        assert {"temporal_layers_0", "spatial_layers_0", "point_mlp"} <= names
        assert not any("cross" in "/".join(map(str, k)) for k, _ in
                       jax.tree_util.tree_flatten_with_path(params)[0])


def test_spec_offsets_encode_target_minus_tracked_keypoint():
    """With `spec_offsets`, the fourth encoder sees c[j, k] - u[k] (numpy); without it there is no such encoder."""
    config = _offsets_config()
    obs, spec, _ = example_batch(config, B=2, N=96, H=5, K=3)
    params = init_params(config, jax.random.PRNGKey(0), (obs, spec, None))
    model = COILPolicy(config)
    _, inter = model.apply(params, obs, spec, method="encode", capture_intermediates=True)
    got = inter["intermediates"]["offset_encoder"]["__call__"][0]
    enc = layers.CoordEncoder(config.encoder_hidden, config.embed_dim, encoding="fourier", center=(0.0,) * 3,
                              scale=(config.spec_offset_scale,) * 3, num_freqs=config.coord_num_freqs)
    offsets = np.asarray(spec.targets) - np.asarray(obs.keypoints)[:, None]
    want = enc.apply({"params": params["params"]["offset_encoder"]}, jnp.asarray(offsets, jnp.float32))
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert "offset_encoder" not in init_params(model_config("tiny"), jax.random.PRNGKey(0), (obs, spec, None))["params"]


def _centroid_reference(kp, targets, smask, kmask, mode):
    """float64 loops: the centroid of the valid keypoints, weighted in "moving" by max_j |c[j, k] - c[0, k]|."""
    out = []
    for b in range(len(kp)):
        w = kmask[b].astype(np.float64)
        if mode == "moving":
            m = np.array([max(np.linalg.norm(targets[b, j, k] - targets[b, 0, k]) for j in range(len(smask[b]))
                              if smask[b, j]) for k in range(kp.shape[1])]) * w
            w = m if m.sum() > 1e-6 else w
        out.append((kp[b] * w[:, None]).sum(0) / w.sum())
    return np.stack(out)


@pytest.mark.parametrize("mode", ["mean", "moving"])
def test_keypoint_center_encodes_offsets_from_a_centroid_of_the_valid_keypoints(mode):
    """With `keypoint_center`, its encoder sees u[k] minus the centroid (float64 reference); padded keypoints and
    steps carry no weight, and "moving" falls back to the mean where the spec moves nothing."""
    from coil_jax.policy.model import _keypoint_centroid

    config = _centered_config()
    config.keypoint_center = mode
    obs, spec, _ = example_batch(config, B=3, N=96, H=5, K=4)
    kmask = np.array([[True, True, True, False], [True, False, True, True], [True, True, True, True]])
    smask = np.array([[True] * 5, [True, True, True, False, False], [True] * 5])
    targets = np.asarray(spec.targets, np.float64).copy()
    targets[1, 3:] += 5.0                          # padded steps: a large motion that must not count
    targets[2] = targets[2, :1]                    # episode 2: the spec moves nothing
    spec = SpecBatch(targets=jnp.asarray(targets, jnp.float32), step_mask=jnp.asarray(smask),
                     keypoint_mask=jnp.asarray(kmask))
    kp = np.asarray(obs.keypoints, np.float64)
    want_c = _centroid_reference(kp, np.asarray(spec.targets, np.float64), smask, kmask, mode)
    got_c = _keypoint_centroid(obs.keypoints, spec.targets, spec.step_mask, spec.keypoint_mask, mode)
    np.testing.assert_allclose(got_c, want_c, atol=1e-5)
    if mode == "moving":  # the weights matter: not the plain mean where keypoints move unequally
        assert np.abs(want_c[0] - kp[0][kmask[0]].mean(0)).max() > 1e-3
        np.testing.assert_allclose(want_c[2], kp[2].mean(0), atol=1e-9)
    params = init_params(config, jax.random.PRNGKey(0), (obs, spec, None))
    _, inter = COILPolicy(config).apply(params, obs, spec, method="encode", capture_intermediates=True)
    got = inter["intermediates"]["centered_encoder"]["__call__"][0]
    enc = layers.CoordEncoder(config.encoder_hidden, config.embed_dim, encoding="fourier", center=(0.0,) * 3,
                              scale=(config.keypoint_center_scale,) * 3, num_freqs=config.coord_num_freqs)
    want = enc.apply({"params": params["params"]["centered_encoder"]}, jnp.asarray(kp - want_c[:, None], jnp.float32))
    np.testing.assert_allclose(got, want, atol=1e-4)
    plain = init_params(model_config("tiny"), jax.random.PRNGKey(0), (obs, spec, None))
    assert "centered_encoder" not in plain["params"]


def test_bad_batch_shapes_raise(setup):
    config, model, params, (obs, spec, _) = setup
    x, tau = _noise_tau(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="keypoints"):
        model.apply(params, obs.replace(keypoints=obs.keypoints[:, :2]), spec, x, tau)
    cond = jnp.zeros((2, 4 * config.embed_dim))
    with pytest.raises(ValueError, match="noisy_actions"):
        model.apply(params, cond, x[:, :4], tau, method="velocity")
    with pytest.raises(ValueError, match="tau"):
        model.apply(params, cond, x, tau[:1], method="velocity")
    with pytest.raises(ValueError, match="tau"):
        model.apply(params, cond, tau[:1], method="head_conditioning")
    with pytest.raises(ValueError, match="noisy_actions"):
        model.apply(params, {"a": cond}, x[:1], method="velocity_from_conditioning")
    with pytest.raises(ValueError, match="films"):
        model.apply(params, {"a": cond, "b": cond[:1]}, x, method="velocity_from_conditioning")


def test_head_is_denoise_of_conditioning():
    """The head's two phases compose to its __call__, in the UNet and through COILPolicy's methods."""
    from coil_jax.policy.unet import ConditionalUnet1D

    config = model_config("tiny")
    obs, spec, _ = example_batch(config, B=2, N=64, H=4, K=3)
    params = init_params(config, jax.random.PRNGKey(0), (obs, spec))
    model = COILPolicy(config)
    x, tau = _noise_tau(jax.random.PRNGKey(2))
    cond = jax.random.normal(jax.random.PRNGKey(3), (2, 3 * config.embed_dim))
    whole, split = jax.jit(lambda p: (
        model.apply(p, cond, x, tau, method="velocity"),
        model.apply(p, model.apply(p, cond, tau, method="head_conditioning"), x,
                    method="velocity_from_conditioning")))(params)
    np.testing.assert_allclose(split, whole, rtol=1e-6, atol=1e-6)
    head = ConditionalUnet1D(config.action_dim, tuple(config.unet_down_dims), config.unet_kernel_size,
                             config.unet_n_groups, config.time_embed_dim)
    hp = {"params": params["params"]["head"]}
    films = head.apply(hp, tau, cond, method="conditioning")
    np.testing.assert_allclose(jax.jit(head.apply)(hp, x, tau, cond), whole, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(head.apply(hp, x, films, method="denoise"), whole, rtol=1e-6, atol=1e-6)


def test_head_parameter_names_and_shapes_follow_down_dims():
    """Checkpoints address the head's parameters by these paths: per level i the blocks down{i}_res0/1, pool and
    upsample between levels, up{i}_res0/1 on the way back; a residual 1x1 conv exactly where the width changes."""
    from coil_jax.policy.unet import ConditionalUnet1D

    dims, A, C, E, k = (8, 16, 32), 3, 5, 8, 3
    head = ConditionalUnet1D(A, dims, k, n_groups=2, time_embed_dim=E)
    p = jax.jit(head.init)(jax.random.PRNGKey(0), jnp.zeros((1, 8, A)), jnp.zeros((1,)), jnp.zeros((1, C)))["params"]
    n = len(dims)
    blocks = {}  # residual block -> (input width, output width)
    for i, f in enumerate(dims):
        blocks[f"down{i}_res0"], blocks[f"down{i}_res1"] = ((A if i == 0 else dims[i - 1]), f), (f, f)
    blocks["mid_res0"] = blocks["mid_res1"] = (dims[-1], dims[-1])
    for i in range(n - 1):
        blocks[f"up{i}_res0"], blocks[f"up{i}_res1"] = (dims[i + 1] + dims[i], dims[i]), (dims[i], dims[i])
    others = {"time_fc0", "time_fc1", "final_block", "final_conv"}
    others |= {f"{kind}{i}_{what}" for i in range(n - 1) for kind, what in (("down", "pool"), ("up", "upsample"))}
    assert set(p) == set(blocks) | others
    for name, (w, f) in blocks.items():
        assert set(p[name]) == {"block0", "film", "block1"} | ({"residual"} if w != f else set()), name
        assert p[name]["block0"]["conv"]["kernel"].shape == (k, w, f), name
        assert p[name]["film"]["kernel"].shape == (E + C, 2 * f), name
    assert p["time_fc0"]["kernel"].shape == (E, 4 * E) and p["final_conv"]["kernel"].shape == (1, dims[0], A)


def test_bfloat16_compute_keeps_float32_params():
    c = model_config("tiny")
    c.dtype = "bfloat16"
    obs, spec, _ = example_batch(c, B=2, N=64, H=4, K=2)
    params = init_params(c, jax.random.PRNGKey(0), (obs, spec))
    assert all(p.dtype == jnp.float32 for p in jax.tree.leaves(params))
    x, tau = _noise_tau(jax.random.PRNGKey(1))
    v16 = jax.jit(COILPolicy(c).apply)(params, obs, spec, x, tau)
    c32 = model_config("tiny")
    v32 = jax.jit(COILPolicy(c32).apply)(params, obs, spec, x, tau)
    assert v16.dtype == jnp.float32
    assert 0 < np.max(np.abs(v16 - v32)) < 0.1 * np.max(np.abs(v32))  # bf16 rounding, same function


def test_fps_skips_masked_points_and_spreads():
    # Points on a line; the valid ones are 0, 0.1, ..., 1.0 interleaved with masked points far away.
    xs = np.linspace(0.0, 1.0, 11)
    pts = np.zeros((1, 22, 3), np.float32)
    pts[0, 0::2, 0] = xs
    pts[0, 1::2, 0] = 5.0  # masked, would be the farthest if ever considered
    mask = np.zeros((1, 22), bool)
    mask[0, 0::2] = True
    idx, tmask = jax.jit(farthest_point_sampling, static_argnums=2)(jnp.asarray(pts), jnp.asarray(mask), 3)
    picked = pts[0, np.asarray(idx[0]), 0]
    np.testing.assert_allclose(picked, [0.0, 1.0, 0.5])  # first valid, the far end, the middle
    assert bool(tmask.all())
    # Fewer valid points than tokens: only n_valid tokens are valid, all centres valid points.
    idx, tmask = farthest_point_sampling(jnp.asarray(pts), jnp.asarray(mask), 16)
    assert int(tmask.sum()) == 11 and mask[0, np.asarray(idx[0])].all()
    assert len(set(np.asarray(idx[0])[:11].tolist())) == 11


def test_tokens_max_pool_nearest_valid_neighbours():
    pts = jnp.asarray([[[0.0, 0, 0], [0.1, 0, 0], [1.0, 0, 0], [0.05, 0, 0]]])
    mask = jnp.asarray([[True, True, True, False]])
    feats = jnp.asarray([[[1.0], [2.0], [3.0], [100.0]]])  # the masked point has the largest feature
    tok, tmask, centres = tokenize(pts, mask, feats, num_tokens=2, k=2)
    np.testing.assert_allclose(centres[0, :, 0], [0.0, 1.0])
    np.testing.assert_allclose(tok[0, :, 0], [2.0, 3.0])  # max over {pt0, pt1} and {pt2, pt1}
    assert bool(tmask.all())


def test_tokens_with_local_offsets_match_a_numpy_loop():
    """local_fn: each neighbour's features plus a map of its offset from the centre, max-pooled over the k
    nearest valid points (numpy loop over tokens and neighbours)."""
    rng = np.random.default_rng(0)
    B, N, D, M, k = 2, 40, 5, 6, 4
    pts = rng.uniform(0.0, 0.3, (B, N, 3)).astype(np.float32)
    mask = rng.random((B, N)) < 0.8
    feats = rng.normal(size=(B, N, D)).astype(np.float32)
    W = rng.normal(size=(3, D)).astype(np.float32)
    local = lambda off: jnp.tanh(off @ W * 10.0)  # noqa: E731  (a nonlinear map: the pool is not linear)
    tok, tmask, centres = tokenize(jnp.asarray(pts), jnp.asarray(mask), jnp.asarray(feats), M, k, local_fn=local)
    tok0, _, centres0 = tokenize(jnp.asarray(pts), jnp.asarray(mask), jnp.asarray(feats), M, k)
    np.testing.assert_array_equal(centres, centres0)  # the same centres: only the pooled features change
    for b in range(B):
        valid = np.flatnonzero(mask[b])
        for m in range(M):
            c = np.asarray(centres[b, m], np.float64)
            near = valid[np.argsort(np.sum((pts[b, valid] - c) ** 2, -1), kind="stable")[:k]]
            want = np.max([feats[b, j] + np.tanh((pts[b, j] - c) @ W * 10.0) for j in near], axis=0)
            np.testing.assert_allclose(tok[b, m], want, atol=1e-5)
            assert not np.allclose(tok[b, m], tok0[b, m])


def test_normalized_positions_and_encodings():
    mask = jnp.asarray([[True, True, True, False, False], [True, False, True, True, True]])
    np.testing.assert_allclose(layers.normalized_step_positions(mask),
                               [[0, 0.5, 1, 0, 0], [0, 0, 1 / 3, 2 / 3, 1]], atol=1e-7)
    np.testing.assert_allclose(layers.absolute_step_positions(mask), [[0, 1, 2, 0, 0], [0, 0, 1, 2, 3]])
    # random masks up to the largest spec against numpy's cumulative sum, and no loop in the program for a GPU
    # (jnp.cumsum lowers to a while loop there, which splits a step's CUDA graph)
    from jax import export

    big = np.random.default_rng(0).random((16, 64)) < 0.6
    idx = np.cumsum(big, -1) - 1.0
    np.testing.assert_array_equal(layers.absolute_step_positions(jnp.asarray(big)), np.where(big, idx, 0.0))
    n = big.sum(-1, keepdims=True)
    np.testing.assert_allclose(layers.normalized_step_positions(jnp.asarray(big)),
                               np.where(big, idx / np.maximum(n - 1, 1), 0.0), atol=1e-7)
    lowered = export.export(jax.jit(layers.normalized_step_positions), platforms=["cuda"])(
        jax.ShapeDtypeStruct((2, 64), jnp.bool_)).mlir_module()
    assert "stablehlo.while" not in lowered
    # float64 reference: the sinusoidal encoding against numpy.
    with jax.enable_x64(True):
        s = jnp.asarray(np.linspace(0.0, 1.0, 33), jnp.float64)
        enc = layers.nerf_encoding(s, 8)
        assert enc.dtype == jnp.float64
        np.testing.assert_allclose(np.asarray(enc), layers.numpy_nerf_encoding(np.linspace(0, 1, 33), 8),
                                   rtol=0, atol=1e-12)
        pos = jnp.arange(6, dtype=jnp.float64)
        w = 10000.0 ** (-np.arange(4) * 2.0 / 8)
        ref = np.concatenate([np.sin(np.arange(6)[:, None] * w), np.cos(np.arange(6)[:, None] * w)], -1)
        np.testing.assert_allclose(np.asarray(layers.vaswani_encoding(pos, 8)), ref, atol=1e-12)


def test_coord_features_match_float64_reference_and_separate_points_on_a_ray():
    cfg = model_config()
    center, scale = cfg.coord_center, cfg.coord_scale
    xyz = np.random.default_rng(0).uniform([0.1, -0.65, 0.0], [1.0, 0.65, 0.7], size=(5, 7, 3))
    with jax.enable_x64(True):
        f = layers.coord_features(jnp.asarray(xyz, jnp.float64), center, scale, 6)
        assert f.shape == (5, 7, 3 + 36) and f.dtype == jnp.float64
        np.testing.assert_allclose(np.asarray(f), layers.numpy_coord_features(xyz, center, scale, 6), rtol=0,
                                   atol=1e-12)
    # The bug the features fix: at initialisation (zero biases) the raw-coordinate encoder's LN(W xyz) is the
    # same for every point on a ray from the origin; the Fourier encoder tells them apart.
    ray = jnp.asarray([[0.3, 0.1, 0.1], [0.6, 0.2, 0.2]], jnp.float32)
    for enc, same in (({"encoding": "linear"}, True),
                      ({"encoding": "fourier", "center": center, "scale": scale, "num_freqs": 6}, False)):
        m = layers.CoordEncoder(16, 8, **enc)
        out = m.apply(m.init(jax.random.key(0), ray), ray)
        assert np.allclose(out[0], out[1], atol=1e-5) == same, enc["encoding"]


def test_config_without_coord_encoding_loads_as_raw_coordinates():
    from coil_jax.policy.config import config_from_json, config_to_json, coord_encoder_options
    c = model_config("tiny")
    assert coord_encoder_options(c) == {"encoding": "fourier", "center": tuple(c.coord_center),
                                        "scale": tuple(c.coord_scale), "num_freqs": c.coord_num_freqs}
    d = c.to_dict()
    for k in ("coord_encoding", "coord_center", "coord_scale", "coord_num_freqs"):
        d.pop(k)
    import json
    old = config_from_json(json.dumps(d))
    validate(old)
    assert coord_encoder_options(old) == {"encoding": "linear"}
    # the same parameters serve both (the feature width only changes fc0's input size)
    p_new = init_params(c, jax.random.key(0))
    p_old = init_params(old, jax.random.key(0))
    assert p_new["params"]["x_encoder"]["fc0"]["kernel"].shape == (3 + 6 * c.coord_num_freqs, c.encoder_hidden)
    assert p_old["params"]["x_encoder"]["fc0"]["kernel"].shape == (3, c.encoder_hidden)
    assert config_from_json(config_to_json(c)).coord_center == tuple(c.coord_center)


def test_config_validation():
    c = model_config("tiny")
    c.action_horizon = 7
    with pytest.raises(ValueError, match="action_horizon"):
        validate(c)
    c = model_config("tiny")
    c.positional_encoding = "relative"
    with pytest.raises(ValueError, match="positional_encoding"):
        validate(c)
    with pytest.raises(ValueError, match="preset"):
        model_config("huge")
    c = model_config("tiny")
    c.attention_impl = "cudnn"  # float32: cuDNN flash attention is bf16/fp16 only
    with pytest.raises(ValueError, match="attention_impl"):
        validate(c)
    c.attention_impl = "flash"
    with pytest.raises(ValueError, match="attention_impl"):
        validate(c)
    for field, value in (("coord_encoding", "sine"), ("coord_scale", (0.5, 0.0, 0.5)), ("coord_center", (0.5,)),
                         ("coord_num_freqs", 40)):
        c = model_config("tiny")
        c[field] = value
        with pytest.raises(ValueError, match=field):
            validate(c)
    # an option's length scale must be positive once the option is on; keypoint_center takes its modes only
    for overrides, match in (({"spec_offsets": True, "spec_offset_scale": 0.0}, "spec_offset_scale"),
                             ({"point_local_offsets": True, "point_local_scale": -0.05}, "point_local_scale"),
                             ({"keypoint_center": "mean", "keypoint_center_scale": 0.0}, "keypoint_center_scale"),
                             ({"keypoint_center": "median"}, "keypoint_center must be one of")):
        c = model_config("tiny")
        c.update(overrides)
        with pytest.raises(ValueError, match=match):
            validate(c)
    from coil_jax.policy.config import unroll_loops
    c = model_config("tiny")
    assert c.unroll_loops is None and unroll_loops(c) == (jax.default_backend() != "cpu")
    c.unroll_loops = "yes"
    with pytest.raises(ValueError, match="unroll_loops"):
        validate(c)


def _np_masked_attention(q, k, v, kv_mask):
    """float64 reference: q [B, Lq, N, Dh], k/v [B, Lk, N, Dh], kv_mask [B, Lk] bool."""
    q, k, v = (np.asarray(a, np.float64) for a in (q, k, v))
    logits = np.einsum("bqnd,bknd->bnqk", q, k) / np.sqrt(q.shape[-1])
    logits = np.where(kv_mask[:, None, None, :], logits, -np.inf)
    w = np.exp(logits - logits.max(-1, keepdims=True))
    w /= w.sum(-1, keepdims=True)
    return np.einsum("bnqk,bknd->bqnd", w, v)


def test_attention_fn_matches_float64_reference_with_extra_batch_dims():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(2, 3, 5, 2, 4)).astype(np.float32)  # extra leading batch dim, as in temporal attn
    k = rng.normal(size=(2, 3, 6, 2, 4)).astype(np.float32)
    v = rng.normal(size=(2, 3, 6, 2, 4)).astype(np.float32)
    kv_mask = rng.random((2, 3, 6)) < 0.6
    kv_mask[..., 0] = True  # at least one key per sequence
    ref = _np_masked_attention(q.reshape(6, 5, 2, 4), k.reshape(6, 6, 2, 4), v.reshape(6, 6, 2, 4),
                               kv_mask.reshape(6, 6)).reshape(q.shape)
    for impl in ("flax", "xla"):
        out = layers.attention_fn(impl)(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v),
                                        mask=jnp.asarray(kv_mask)[..., None, None, :])
        np.testing.assert_allclose(np.asarray(out), ref, atol=1e-5, err_msg=impl)


def test_cudnn_attention_pads_odd_lengths_and_masks_by_prefix_length(monkeypatch):
    """The cuDNN path (GPU only) hands the kernel sequence lengths padded to CUDNN_SEQ_MULTIPLE and the
    per-sequence count of valid keys; with a stand-in kernel that applies that length mask, the output
    equals the float64 reference on the unpadded, prefix-masked inputs (odd lengths, as the temporal axis)."""
    calls, xla_attention = [], jax.nn.dot_product_attention

    def kernel(q, k, v, key_value_seq_lengths=None, implementation=None):
        assert implementation == "cudnn"
        calls.append((q.shape, k.shape))
        valid = jnp.arange(k.shape[1])[None] < key_value_seq_lengths[:, None]
        return xla_attention(q, k, v, mask=valid[:, None, None, :], implementation="xla")

    monkeypatch.setattr(layers.jax.nn, "dot_product_attention", kernel)
    rng = np.random.default_rng(1)
    q = rng.normal(size=(4, 33, 2, 8)).astype(np.float32)
    k = rng.normal(size=(4, 33, 2, 8)).astype(np.float32)
    v = rng.normal(size=(4, 33, 2, 8)).astype(np.float32)
    lengths = np.array([33, 5, 1, 17])
    kv_mask = np.arange(33)[None] < lengths[:, None]  # prefix masks, as the bucketing produces
    out = layers.attention_fn("cudnn")(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v),
                                       mask=jnp.asarray(kv_mask)[:, None, None, :])
    m = layers.CUDNN_SEQ_MULTIPLE
    assert calls == [((4, 40, 2, 8), (4, 40, 2, 8))] and 40 % m == 0
    np.testing.assert_allclose(np.asarray(out), _np_masked_attention(q, k, v, kv_mask), atol=1e-5)


def test_attention_impl_and_remat_keep_the_function():
    """attention_impl='xla', remat=True and unet_conv_impl='lax' change how, not what, the model computes."""
    base = model_config("tiny")
    obs, spec, _ = example_batch(base, B=2, N=64, H=5, K=3)
    spec = spec.replace(step_mask=spec.step_mask.at[1, 3:].set(False),
                        keypoint_mask=spec.keypoint_mask.at[0, 2:].set(False))
    params = init_params(base, jax.random.PRNGKey(0), (obs, spec))
    x, tau = _noise_tau(jax.random.PRNGKey(1))

    def run(**kw):
        c = model_config("tiny")
        c.update(kw)
        model = COILPolicy(c)
        loss = lambda p: jnp.mean(model.apply(p, obs, spec, x, tau) ** 2)  # noqa: E731
        return jax.jit(jax.value_and_grad(loss))(params)

    l0, g0 = run()
    for kw in ({"attention_impl": "xla"}, {"remat": True}, {"unet_conv_impl": "lax"}):
        l1, g1 = run(**kw)
        np.testing.assert_allclose(l1, l0, rtol=1e-5, err_msg=str(kw))
        for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g0)):
            np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-4, err_msg=str(kw))


@pytest.mark.parametrize("impl", ["matmul", "lax"])
@pytest.mark.parametrize("k,stride,padding,T", [(5, 1, "SAME", 16), (1, 1, "SAME", 8), (3, 2, (1, 1), 16),
                                                 (3, 2, (1, 1), 4)])
def test_conv1d_matches_float64_direct_convolution(k, stride, padding, T, impl):
    from coil_jax.policy.unet import Conv1d

    rng = np.random.default_rng(k + T)
    x = rng.normal(size=(2, T, 6))
    w, b = rng.normal(size=(k, 6, 7)), rng.normal(size=7)
    lo, hi = ((k - 1) // 2, k - 1 - (k - 1) // 2) if padding == "SAME" else padding
    xp = np.pad(x, ((0, 0), (lo, hi), (0, 0)))
    t_out = (T + lo + hi - k) // stride + 1
    ref = np.stack([np.einsum("bkc,kcf->bf", xp[:, t * stride:t * stride + k], w) for t in range(t_out)], 1) + b
    params = {"params": {"kernel": jnp.asarray(w, jnp.float32), "bias": jnp.asarray(b, jnp.float32)}}
    out = Conv1d(7, k, strides=stride, padding=padding, impl=impl).apply(params, jnp.asarray(x, jnp.float32))
    np.testing.assert_allclose(np.asarray(out), ref, atol=1e-4)


@pytest.mark.parametrize("impl", ["matmul", "lax"])
def test_conv1d_upsampling_equals_flax_conv_transpose(impl):
    import flax.linen as nn
    from coil_jax.policy.unet import Conv1d

    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 4, 6)), jnp.float32)
    ref = nn.ConvTranspose(7, (4,), strides=(2,), padding="SAME")
    params = ref.init(jax.random.PRNGKey(1), x)
    params = jax.tree.map(lambda a: a + 0.1, params)  # non-zero bias too
    out = Conv1d(7, 4, padding=(2, 2), input_dilation=2, impl=impl).apply(params, x)
    assert out.shape == (2, 8, 7)
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref.apply(params, x)), atol=1e-5)
