"""Trainer tests: augmentation invariants, normalisation, sampler, loss goes down, exact resume,
2-device == 1-device, NaN stop, inference bundle, and the CLI end to end (tiny model, synthetic data, CPU).

One compiled train step is shared by every in-process test (same program config, `loop._STEP_CACHE`); the
CLI subprocess gets the same program from the persistent compilation cache.
"""
import glob
import json
import logging
import os
import signal
import subprocess
import sys
import threading

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from coil_jax.data.dataset import Dataset, ShardedArray
from coil_jax.data.synthetic import GRASP_HEIGHT, make_synthetic_dataset
from coil_jax.train import augment, checkpoints, loop, normalize, optim, sharding, validate
from coil_jax.train.sampler import Sampler
from franka_scene import assets

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Applied to experiments/configs/train_default.py, in-process and as CLI flags (same compiled program).
OVERRIDES = {
    "per_device_batch_size": 4,
    "model.embed_dim": 16, "model.encoder_hidden": 16, "model.num_layers": 1, "model.num_heads": 2,
    "model.num_context_tokens": 8, "model.knn_k": 4, "model.action_horizon": 8,
    "model.unet_down_dims": (16, 32), "model.time_embed_dim": 16,
    "augment.h_max": 6, "augment.k_max": 4, "augment.h_buckets": (), "augment.k_buckets": (),
    "optim.lr": 3e-3, "optim.warmup_steps": 3,
    "log_every": 1, "checkpoint_every": 6, "max_to_keep": 20, "progress_bar": False, "fit_batches": 0,
}


def _set(config, key, value):
    *path, last = key.split(".")
    for p in path:
        config = config[p]
    config[last] = value


def tiny_config(data_dir, **extra):
    from experiments.configs.train_default import get_config

    c = get_config()
    c.data_dir = data_dir
    c.num_steps = 30
    for k, v in {**OVERRIDES, **extra}.items():
        _set(c, k, v)
    return c


def _flags(d):
    return [f"--config.{k}={v}" for k, v in d.items()]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return make_synthetic_dataset(str(tmp_path_factory.mktemp("synthetic")), num_episodes=8, episodes_per_shard=3,
                                  T=16, N=48, M=6, seed=3)


@pytest.fixture(scope="module")
def run_a(data_dir, tmp_path_factory):
    """The uninterrupted reference run: 30 steps, checkpoints every 6."""
    workdir = str(tmp_path_factory.mktemp("run_a"))
    out = loop.train(tiny_config(data_dir), workdir)
    return workdir, out


def _restore_state(workdir, step):
    """Checkpointed state as numpy (the way a fresh process would read it)."""
    import orbax.checkpoint as ocp

    mngr = ocp.CheckpointManager(os.path.join(workdir, "checkpoints"),
                                 item_handlers={"state": ocp.PyTreeCheckpointHandler()})
    meta = mngr.item_metadata(step)["state"]
    args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), meta)
    out = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.PyTreeRestore(restore_args=args)))["state"]
    mngr.close()
    return out


def _max_diff(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)))) for x, y in zip(la, lb))


# ------------------------------------------------------------------------------- data / normalisation

def test_synthetic_actions_follow_keypoints(data_dir):
    arrays = Dataset(data_dir).load_all()
    assert arrays["length"].shape == (8,) and arrays["points"].dtype == np.float16
    for e in range(8):
        L = int(arrays["length"][e])
        kp = arrays["keypoints"][e]
        nxt = np.minimum(np.arange(L) + 1, L - 1)
        want = kp[nxt].mean(1) + np.array([0, 0, GRASP_HEIGHT])
        np.testing.assert_allclose(arrays["actions"][e, :L, :3], want, atol=1e-6)
        assert np.all(arrays["actions"][e, :L - 1, 9] == 1) and arrays["actions"][e, L - 1, 9] == 0
        # The object actually moves (else the spec would carry no information).
        assert np.linalg.norm(kp[L - 1].mean(0) - kp[0].mean(0)) > 1e-3


def test_proprio_rot6d_is_first_two_columns():
    rng = np.random.default_rng(0)
    A = np.linalg.qr(rng.normal(size=(5, 3, 3)))[0]
    R = A * np.sign(np.linalg.det(A))[:, None, None]
    q = np.stack([assets.mat_to_quat(r) for r in R]) * rng.uniform(0.5, 2.0, (5, 1))  # not unit length
    r6 = normalize.quat_to_rot6d(q)
    np.testing.assert_allclose(r6, np.concatenate([R[:, :, 0], R[:, :, 1]], -1), atol=1e-12)
    p = normalize.proprio_features(rng.normal(size=(5, 7)), rng.normal(size=(5, 1)),
                                   np.concatenate([rng.normal(size=(5, 3)), q], -1))
    assert p.shape == (5, 17) and p.dtype == np.float32


def test_norm_stats_match_float64_reference(data_dir):
    ds = Dataset(data_dir)
    stats = normalize.compute_norm_stats(ds.load_shard(i) for i in range(len(ds.shards)))
    a = ds.load_all()
    valid = np.arange(a["actions"].shape[1])[None] < a["length"][:, None]
    acts = a["actions"][valid].astype(np.float64)
    tcp = a["tcp_pose"][valid].astype(np.float64)
    R6 = normalize.quat_to_rot6d(tcp[:, 3:])
    prop = np.concatenate([a["joint_pos"][valid], a["gripper"][valid], tcp[:, :3], R6], -1).astype(np.float64)
    for name, x in (("action", acts), ("proprio", prop)):
        np.testing.assert_allclose(stats[f"{name}_mean"], x.mean(0), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(stats[f"{name}_std"], np.maximum(x.std(0), normalize.MIN_STD), rtol=1e-5,
                                   atol=1e-7)
    # Large offsets do not cancel (shift every action by 1e3); a constant dimension gets the std floor.
    s2 = normalize.compute_norm_stats([{"length": a["length"], "actions": a["actions"] + np.float32(1000.0),
                                        "proprio": np.zeros(a["actions"].shape[:2] + (17,))}])
    ref = (a["actions"] + np.float32(1000.0))[valid].astype(np.float64)
    np.testing.assert_allclose(s2["action_std"], np.maximum(ref.std(0), normalize.MIN_STD), rtol=1e-4)
    np.testing.assert_array_equal(s2["proprio_std"], np.float32(normalize.MIN_STD))
    # Round trip through JSON is exact.
    path = os.path.join(data_dir, "..", "norm.json")
    normalize.save_norm_stats(path, stats)
    back = normalize.load_norm_stats(path)
    for k in normalize.NORM_KEYS:
        np.testing.assert_array_equal(back[k], stats[k])


def test_relative_action_stats_match_a_loop_over_chunks(data_dir):
    arrays = Dataset(data_dir).load_all()
    proprio = normalize.proprio_features(arrays["joint_pos"], arrays["gripper"], arrays["tcp_pose"])
    Ta = 5
    got = normalize.compute_norm_stats([{"length": arrays["length"], "actions": arrays["actions"],
                                         "proprio": proprio}], action_positions="relative", action_horizon=Ta)
    rows = []
    for e, L in enumerate(arrays["length"]):
        for t in range(L):
            for i in range(Ta):
                a = arrays["actions"][e, min(t + i, L - 1)].astype(np.float64)
                rows.append(np.concatenate([a[:3] - proprio[e, t, 8:11], a[3:]]))
    rows = np.array(rows)
    np.testing.assert_allclose(got["action_mean"], rows.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got["action_std"], np.maximum(rows.std(0), normalize.MIN_STD), rtol=1e-4, atol=1e-6)
    absolute = normalize.compute_norm_stats([{"length": arrays["length"], "actions": arrays["actions"],
                                              "proprio": proprio}])
    assert np.all(got["action_std"][:3] < absolute["action_std"][:3])  # chunks move less than the hand roams
    np.testing.assert_allclose(got["proprio_mean"], absolute["proprio_mean"])


def test_sampler_deterministic_and_padded(data_dir):
    arrays = Dataset(data_dir).load_all()
    s = Sampler(arrays, batch_size=64, action_horizon=8, seed=5)
    b1, b2, b3 = s.batch(7), s.batch(7), s.batch(8)
    for k in b1:
        np.testing.assert_array_equal(b1[k], b2[k])
    assert not np.array_equal(b1["points"], b3["points"])
    ep, t = s.indices(7)
    L = arrays["length"][ep]
    assert np.all(t >= 0) and np.all(t < L)
    for i in range(64):
        n_valid = min(8, L[i] - t[i])
        assert b1["action_mask"][i].sum() == n_valid
        np.testing.assert_array_equal(b1["actions"][i, :n_valid], arrays["actions"][ep[i], t[i]:t[i] + n_valid])
        np.testing.assert_array_equal(b1["actions"][i, n_valid:],
                                      np.broadcast_to(arrays["actions"][ep[i], L[i] - 1], (8 - n_valid, 10)))
        np.testing.assert_array_equal(b1["visible"][i], arrays["visibility"][ep[i], t[i]].any(-1))
        np.testing.assert_array_equal(b1["tracks"][i], arrays["keypoints"][ep[i]])
    # Another host draws other examples.
    other = Sampler(arrays, batch_size=64, action_horizon=8, seed=5, process_index=1)
    assert not np.array_equal(other.indices(7)[1], t)
    # Uniform over valid frames: every episode is drawn in proportion to its length.
    counts = np.bincount(np.concatenate([s.indices(k)[0] for k in range(200)]), minlength=8)
    np.testing.assert_allclose(counts / counts.sum(), arrays["length"] / arrays["length"].sum(), atol=0.02)


def test_sampler_early_share(data_dir):
    arrays = Dataset(data_dir).load_all()
    L = arrays["length"]
    s = Sampler(arrays, batch_size=64, action_horizon=8, seed=5, early_fraction=0.25, early_frames=3)
    uniform = Sampler(arrays, batch_size=64, action_horizon=8, seed=5)
    eps, ts = zip(*(s.indices(k) for k in range(300)))
    eps, ts = np.concatenate(eps), np.concatenate(ts)
    assert np.all(ts >= 0) and np.all(ts < L[eps])
    # The uniform draw puts frame t < 3 at a rate of 3 / mean length; the early share adds 16 of 64 per batch.
    u_eps, u_ts = np.concatenate([uniform.indices(k)[0] for k in range(300)]), \
        np.concatenate([uniform.indices(k)[1] for k in range(300)])
    base = (u_ts < 3).mean()
    np.testing.assert_allclose(base, 3 * len(L) / L.sum(), atol=0.01)
    np.testing.assert_allclose((ts < 3).mean(), 0.25 + 0.75 * base, atol=0.01)
    # Exactly 16 early draws per batch (at least: a uniform draw may land there too), at varying places.
    counts = [(s.indices(k)[1] < 3).sum() for k in range(50)]
    assert min(counts) >= 16
    assert len({tuple(np.flatnonzero(s.indices(k)[1] < 3)) for k in range(5)}) > 1
    # Each frame t < 3 equally often among them, episodes uniform (not length-weighted).
    early = ts < 3
    np.testing.assert_allclose(np.bincount(ts[early], minlength=3) / early.sum(), 1 / 3, atol=0.03)
    np.testing.assert_array_equal(s.indices(9)[0], s.indices(9)[0])  # deterministic in (seed, step)
    # Validation views keep the data's own frame distribution.
    v = s.view(np.arange(len(L)), seed=5)
    np.testing.assert_array_equal(v.indices(4)[1], uniform.indices(4)[1])
    with pytest.raises(ValueError, match="early_fraction"):
        Sampler(arrays, batch_size=8, action_horizon=8, seed=0, early_fraction=1.5)
    with pytest.raises(ValueError, match="early_frames"):
        Sampler(arrays, batch_size=8, action_horizon=8, seed=0, early_fraction=0.5, early_frames=0)


def test_sampler_on_memory_mapped_clouds_equals_in_memory(data_dir):
    mapped = Sampler.from_dataset(data_dir, batch_size=32, action_horizon=8, seed=2)
    assert isinstance(mapped.points, ShardedArray)
    ram = Sampler(Dataset(data_dir).load_all(), batch_size=32, action_horizon=8, seed=2)
    for step in (0, 5):
        a, b = mapped.batch(step), ram.batch(step)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
            assert a[k].dtype == b[k].dtype


def test_sampler_draws_only_the_chosen_episodes(data_dir):
    arrays = Dataset(data_dir).load_all()
    chosen = np.array([1, 4, 6])
    s = Sampler(arrays, batch_size=64, action_horizon=8, seed=5, episodes=chosen)
    eps = np.concatenate([s.indices(k)[0] for k in range(200)])
    assert set(np.unique(eps)) == set(chosen)
    L = arrays["length"]
    counts = np.array([(eps == e).sum() for e in chosen])
    np.testing.assert_allclose(counts / counts.sum(), L[chosen] / L[chosen].sum(), atol=0.03)
    ep, t = s.indices(3)
    assert np.all(t >= 0) and np.all(t < L[ep])
    with pytest.raises(ValueError, match="episodes"):
        Sampler(arrays, batch_size=4, action_horizon=8, seed=5, episodes=[9])


def test_split_episodes():
    tr, va = validate.split_episodes(40, 0.1, seed=3)
    assert va.size == 4 and tr.size == 36 and not set(tr) & set(va) and set(tr) | set(va) == set(range(40))
    tr2, va2 = validate.split_episodes(40, 0.1, seed=3)
    np.testing.assert_array_equal(va, va2)
    assert not np.array_equal(va, validate.split_episodes(40, 0.1, seed=4)[1])
    assert validate.split_episodes(8, 0.05, seed=0)[1].size == 0  # floor: too few episodes, no validation
    assert validate.split_episodes(2, 0.9, seed=0)[0].size == 1  # one is always left for training
    with pytest.raises(ValueError, match="val_fraction"):
        validate.split_episodes(10, 1.0, seed=0)


def test_chunk_errors_match_numpy():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    B, Ta = 3, 5
    r_t = Rotation.random(B * Ta, random_state=1)
    delta = Rotation.from_rotvec(rng.normal(size=(B * Ta, 3)) * 0.3)
    r_p = delta * r_t
    def r6(r):
        m = r.as_matrix()
        return np.concatenate([m[:, :, 0], m[:, :, 1]], -1).reshape(B, Ta, 6)
    target = np.concatenate([rng.normal(size=(B, Ta, 3)), r6(r_t), rng.uniform(0, 1, (B, Ta, 1))], -1)
    pred = np.concatenate([target[..., :3] + rng.normal(size=(B, Ta, 3)) * 0.01, 2.0 * r6(r_p),  # any scale
                           rng.uniform(-0.5, 1.5, (B, Ta, 1))], -1)
    mask = rng.random((B, Ta)) > 0.3
    got = jax.device_get(validate.chunk_errors(jnp.asarray(pred, jnp.float32), jnp.asarray(target, jnp.float32),
                                               jnp.asarray(mask)))
    assert all(float(n) == mask.sum() for _, n in got.values())
    got = {k: float(s) / float(n) for k, (s, n) in got.items()}
    pos = np.linalg.norm(pred[..., :3] - target[..., :3], axis=-1)
    ang = np.degrees(delta.magnitude()).reshape(B, Ta)
    grip = np.abs(np.clip(pred[..., 9], 0, 1) - target[..., 9])
    assert got["pos_err"] == pytest.approx(pos[mask].mean(), rel=1e-5)
    assert got["rot_err_deg"] == pytest.approx(ang[mask].mean(), abs=0.05)
    assert got["grip_err"] == pytest.approx(grip[mask].mean(), rel=1e-5)


def test_closed_chunks_and_other_spec_match_numpy():
    from coil_jax.policy.types import SpecBatch

    rng = np.random.default_rng(5)
    B, Ta, H, K = 4, 6, 5, 7
    g = (rng.random((B, Ta)) > 0.2).astype(np.float32)
    g[0] = 1.0
    g[1], g[1, -1] = 1.0, 0.0  # opens at the last step, which the mask below hides: closed on its valid steps
    mask = np.ones((B, Ta), bool)
    mask[1, -1] = False
    mask[3] = False  # no valid step: not a chunk
    target = np.concatenate([rng.normal(size=(B, Ta, 9)), g[..., None]], -1).astype(np.float32)
    got = np.asarray(validate.closed_chunks(jnp.asarray(target), jnp.asarray(mask)))
    ref = np.array([np.all(target[b, mask[b], 9] >= 0.5) and mask[b].any() for b in range(B)])
    np.testing.assert_array_equal(got, ref)
    assert got[0] and got[1] and not got[3]

    targets = rng.normal(size=(B, H, K, 3)).astype(np.float32)
    step_mask = rng.random((B, H)) > 0.3
    step_mask[:, 0] = True
    kp_mask = rng.random((B, K)) > 0.4
    kp_mask[:, 0] = True
    u = rng.normal(size=(B, K, 3)).astype(np.float32)
    spec = SpecBatch(targets=jnp.asarray(targets), step_mask=jnp.asarray(step_mask), keypoint_mask=jnp.asarray(kp_mask))
    out = jax.device_get(validate.other_spec(spec, jnp.asarray(u)))
    for b in range(B):
        o = (b - 1) % B  # the spec of the previous example in the batch (cyclic roll by one)
        shift = u[b, kp_mask[b]].mean(0) - targets[o, 0, kp_mask[o]].mean(0)
        np.testing.assert_allclose(out.targets[b], targets[o] + shift, atol=1e-5)
        np.testing.assert_array_equal(out.step_mask[b], step_mask[o])
        np.testing.assert_array_equal(out.keypoint_mask[b], kp_mask[b])  # u's mask stays
    one = jax.tree.map(lambda a: a[:1], spec)
    np.testing.assert_allclose(validate.other_spec(one, jnp.asarray(targets[:1, 0])).targets, targets[:1], atol=1e-6)


# ----------------------------------------------------------------------------------------- augmentation

@pytest.fixture(scope="module")
def frame_samples():
    T, h_max = 20, 7
    lengths = jnp.asarray(np.random.default_rng(0).integers(1, T + 1, 4000), jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(0), lengths.shape[0])
    f = jax.jit(jax.vmap(lambda k, L: augment.select_frames(k, L, T, h_max, True)))
    frames, mask = f(keys, lengths)
    return np.asarray(lengths), np.asarray(frames), np.asarray(mask), h_max


def test_select_frames_invariants(frame_samples):
    lengths, frames, mask, h_max = frame_samples
    H = mask.sum(1)
    assert np.all(mask[:, :2])  # H >= 2
    assert np.all(np.diff(mask.astype(int), axis=1) <= 0)  # valid steps form a prefix
    for L, fr, h in zip(lengths, frames, H):
        assert 2 <= h <= h_max
        sel = fr[:h]
        assert sel[0] == 0 and sel[-1] == L - 1 and np.all(fr[h:] == L - 1)
        if L >= 2:
            assert np.all(np.diff(sel) > 0) and h <= L  # ordered, no repeats
        else:
            assert np.all(sel == 0)
    # H is spread over its whole range where the episode is long enough.
    long = lengths >= h_max
    assert set(H[long]) == set(range(2, h_max + 1))
    # Interior frames are all used: the subset is not always the same.
    L20 = frames[lengths == 20]
    assert len(np.unique(L20[:, 1])) > 10


def test_size_buckets_keep_h_and_k_uniform():
    import ml_collections

    cfg = ml_collections.ConfigDict({"h_max": 16, "k_min": 1, "k_max": 8, "h_buckets": (4, 8, 16),
                                     "k_buckets": (4, 8), "flow_randomization": True})
    buckets = augment.size_buckets(cfg)
    assert len(buckets) == 6 and abs(sum(p for _, p in buckets) - 1) < 1e-12
    # Exact marginals: P(H = h) = sum over buckets holding h of p / (values the bucket holds).
    pH, pK = np.zeros(17), np.zeros(9)
    for o, p in buckets:
        nh, nk = o["h_max"] - o["h_min"] + 1, o["k_max"] - o["k_min"] + 1
        for h in range(o["h_min"], o["h_max"] + 1):
            pH[h] += p / nh
        for k in range(o["k_min"], o["k_max"] + 1):
            pK[k] += p / nk
    np.testing.assert_allclose(pH[2:], 1 / 15)
    np.testing.assert_allclose(pK[1:], 1 / 8)
    # The per-step draw follows the probabilities, is a function of (seed, step), and differs per seed.
    draws = np.array([augment.draw_bucket(3, s, [p for _, p in buckets]) for s in range(6000)])
    np.testing.assert_allclose(np.bincount(draws, minlength=6) / 6000, [p for _, p in buckets], atol=0.015)
    assert augment.draw_bucket(3, 17, [p for _, p in buckets]) == draws[17]
    assert any(augment.draw_bucket(4, s, [p for _, p in buckets]) != draws[s] for s in range(20))
    # On the device, a bucket's specs have its shape and its H, K range (episodes long enough: no clipping).
    o = buckets[4][0]  # H in [9, 16], K in [1, 4]
    bc = augment.bucket_config(ml_collections.ConfigDict({**cfg.to_dict(), "sigma_visible": 0.0,
                                                           "sigma_occluded": 0.0, "keypoint_noise": False,
                                                           "point_noise": 0.0, "spurious_fraction": 0.0}), o)
    T, M = 40, 8
    ex = {"points": jnp.zeros((5, 3)), "points_mask": jnp.ones(5, bool), "keypoints": jnp.zeros((M, 3)),
          "visible": jnp.ones(M, bool), "keypoint_valid": jnp.ones(M, bool), "tracks": jnp.zeros((T, M, 3)),
          "length": jnp.int32(T), "proprio": jnp.zeros(17)}
    _, spec = jax.vmap(lambda k: augment.augment_example(k, ex, bc))(jax.random.split(jax.random.key(0), 300))
    H, K = np.asarray(spec["step_mask"]).sum(1), np.asarray(spec["keypoint_mask"]).sum(1)
    assert spec["targets"].shape == (300, 16, 4, 3)
    assert set(H) == set(range(9, 17)) and set(K) == set(range(1, 5))
    for bad, msg in (({"h_buckets": (8, 4, 16)}, "strictly increasing"), ({"h_buckets": (4, 8)}, "ending at 16"),
                     ({"k_buckets": (0, 8)}, r"in \[1, 8\]"), ({"flow_randomization": False}, "flow_randomization")):
        with pytest.raises(ValueError, match=msg):
            augment.size_buckets(ml_collections.ConfigDict({**cfg.to_dict(), **bad}))


def test_every_ablation_variant_of_the_gpu_preset_has_valid_size_buckets():
    from experiments import ablate
    from experiments.configs import train_gpu

    for v in ablate.PAPER:
        aug = ablate.variant_config(train_gpu.get_config(), v).augment
        assert len(augment.size_buckets(aug)) == (1 if v == "no_flow_randomization" else 4), v


def test_the_gpu_ablation_preset_trains_every_variant_with_the_pipeline_recipe_within_its_spec_range():
    """ablate_gpu.py: each variant is train_gpu_short.py with the variant's one change, one compiled step each,
    and every granularity it evaluates fits the trained 16 x 12 range (Dense would not: left out)."""
    from coil_jax.eval.specs import max_sizes
    from coil_jax.policy.config import validate
    from experiments import ablate
    from experiments.configs import ablate_gpu, train_gpu_short

    c, short = ablate_gpu.get_config(), train_gpu_short.get_config()
    assert set(c.variants) == set(ablate.PAPER) and c.episodes == 100 and c.task == "sweeping"
    assert tuple(c.granularities) == ("sparse", "medium")
    for g in c.granularities:
        H, K = max_sizes(g)
        assert H <= c.train.augment.h_max and K <= c.train.augment.k_max, g
    H, K = max_sizes("dense")
    assert H > c.train.augment.h_max or K > c.train.augment.k_max
    base = c.train.to_dict()
    base.pop("progress_bar")
    want = short.to_dict()
    want.pop("progress_bar")
    assert base == want
    for v in c.variants:
        vc = ablate.variant_config(c.train, v)
        assert len(augment.size_buckets(vc.augment)) == 1, v
        validate(vc.model)


def test_short_gpu_config_is_the_pipeline_recipe_in_one_padded_program():
    """train_gpu_short.py: the device pipeline's recipe; one compiled step, specs the evaluator's Sparse and
    Medium fit, a model config that validates and a trained range the model takes."""
    from coil_jax.eval.specs import GRANULARITIES
    from coil_jax.policy.config import check_spec_size, validate
    from coil_jax.train.loop import resolve_config
    from experiments.configs import train_gpu, train_gpu_short

    c, base = train_gpu_short.get_config(), train_gpu.get_config()
    assert len(augment.size_buckets(c.augment)) == 1 and not c.precompile
    assert (c.augment.h_max, c.augment.k_max) == (16, 12) and c.per_device_batch_size == 512
    assert c.model.embed_dim == base.model.embed_dim and c.model.dtype == "bfloat16"
    validate(c.model)
    c.augment.workspace_lo, c.augment.workspace_hi = (0.0, -0.5, 0.0), (1.0, 0.5, 0.6)
    r = resolve_config(c, {})
    assert (r.model.trained_h_max, r.model.trained_k_max) == (16, 12)
    # the evaluator's Sparse (5 x 5) and Medium (8 keypoints x 12 steps) fit the trained range; Dense does not
    for name in ("sparse", "medium"):
        k, h = GRANULARITIES[name]
        check_spec_size(r.model, h, k, name)
    with pytest.raises(ValueError, match="trained on"):
        check_spec_size(r.model, *GRANULARITIES["dense"][::-1], "dense")


@pytest.mark.parametrize("tau_beta", [(1.5, 1.0), (1.0, 1.5)])
def test_train_step_lowers_for_a_gpu_without_loops(tau_beta):
    """On a GPU XLA runs a while loop trip by trip from the host, outside the step's CUDA graph: on an H100 the
    short GPU config's step without its three loops ran 1.27x the samples/s (session 51). The step, lowered for
    CUDA with the GPU's unrolled loops, holds none: no cumulative sum, no rejection-sampled flow time."""
    from jax import export

    from benchmarks.bench_train import identity_norm, random_batch
    from coil_jax.policy.model import COILPolicy

    c = tiny_config("unused", **{"augment.workspace_lo": (0, -0.5, 0), "augment.workspace_hi": (1, 0.5, 0.6),
                                 "model.unroll_loops": True, "model.tau_beta_a": tau_beta[0],
                                 "model.tau_beta_b": tau_beta[1], "augment.h_buckets": (),
                                 "augment.k_buckets": ()})
    mesh = sharding.make_mesh()
    tx = optim.make_optimizer(c)
    state = jax.eval_shape(lambda: loop.create_train_state(c, c.model, tx, mesh))
    shapes = lambda t: jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), t)  # noqa: E731
    batch = shapes(random_batch(np.random.default_rng(0), 2, 48, 6, 16, c.model.action_horizon))
    step = loop.make_train_step(c, COILPolicy(c.model), tx, mesh)
    lowered = export.export(step, platforms=["cuda"])(state, batch, shapes(identity_norm()),
                                                     jax.ShapeDtypeStruct((), jnp.float32)).mlir_module()
    assert lowered.count("stablehlo.while") == 0


def test_training_with_size_buckets_resumes_exactly(data_dir, tmp_path):
    extra = {"augment.h_buckets": (3, 6), "augment.k_buckets": (), "num_steps": 6}
    probs = [p for _, p in augment.size_buckets(tiny_config(data_dir, **extra).augment)]
    assert len({augment.draw_bucket(0, s, probs) for s in range(6)}) == 2  # both programs run
    ref = loop.train(tiny_config(data_dir, **extra), str(tmp_path / "a"))
    assert all(np.isfinite(h["loss"]) for h in ref["history"])
    loop.train(tiny_config(data_dir, **extra), str(tmp_path / "b"), stop_at=3)
    # Resumed with the programs compiled when first drawn instead of at start-up: the same run.
    out = loop.train(tiny_config(data_dir, **extra, precompile=False), str(tmp_path / "b"))
    assert "compile" in ref["timings"] and "compile" not in out["timings"]
    assert _max_diff(jax.device_get(ref["state"]["params"]), jax.device_get(out["state"]["params"])) == 0.0


def test_training_with_an_early_share_resumes_exactly(data_dir, tmp_path):
    extra = {"early_fraction": 0.5, "early_frames": 2, "num_steps": 6}
    ref = loop.train(tiny_config(data_dir, **extra), str(tmp_path / "a"))
    loop.train(tiny_config(data_dir, **extra), str(tmp_path / "b"), stop_at=3)
    out = loop.train(tiny_config(data_dir, **extra), str(tmp_path / "b"))
    assert _max_diff(jax.device_get(ref["state"]["params"]), jax.device_get(out["state"]["params"])) == 0.0
    # the share reaches the sampler: other frames, other parameters than the uniform draw's
    uniform = loop.train(tiny_config(data_dir, num_steps=6), str(tmp_path / "c"))
    assert _max_diff(jax.device_get(ref["state"]["params"]), jax.device_get(uniform["state"]["params"])) > 0.0


def test_precompile_leaves_nothing_to_compile_in_the_loop(data_dir, tmp_path, caplog):
    """With precompile, the loop's calls of the train steps (two buckets), the validation program and the
    initialisation are served by jit's cache: XLA compiles (or loads from the persistent cache) none of
    them after the 'compile' phase. optim.b1 makes these programs this test's own."""
    cfg = tiny_config(data_dir, **{"augment.h_buckets": (3, 6), "num_steps": 6, "val_fraction": 0.25,
                                   "val_every": 3, "val_batches": 1, "fit_batches": 1, "start_batches": 1,
                                   "optim.b1": 0.85})
    caplog.set_level(logging.DEBUG)
    with jax.log_compiles(True):
        out = loop.train(cfg, str(tmp_path / "run"))
    msgs = [r.getMessage() for r in caplog.records]
    mark = next(i for i, m in enumerate(msgs) if m.startswith("start-up: compile"))
    ours = ("jit(step_fn)", "jit(fn)", "jit(init)")  # train step, validation program, initialisation

    def compiled(ms):
        return [m for m in ms if m.startswith("Finished XLA compilation of") and m.split()[4] in ours]

    before = {m.split()[4] for m in compiled(msgs[:mark])}
    assert before == set(ours), before
    assert compiled(msgs[mark:]) == []
    assert len(out["val_history"]) == 2 and len(out["history"]) == 6


_COMPILES: list = []
_COMPILE_THREADS: list = []


def _on_event(name, secs, **_):
    if name == "/jax/core/compile/backend_compile_duration":
        _COMPILES.append(name)
        _COMPILE_THREADS.append(threading.get_ident())


jax.monitoring.register_event_duration_secs_listener(_on_event)


def test_compile_concurrently_serves_the_later_calls():
    x = jnp.arange(12.0).reshape(3, 4)
    f = jax.jit(lambda a: jnp.tanh(a) * 3.0)
    g = jax.jit(lambda a, b: a @ b.T + 1.0)
    out = loop.compile_concurrently({"f": (f, (x,)), ("g", 1): (g, (x, x))})
    assert sorted(map(str, out)) == ["('g', 1)", "f"]
    np.testing.assert_allclose(np.asarray(out[("g", 1)](x, x)), np.asarray(x) @ np.asarray(x).T + 1.0, rtol=1e-6)
    n = len(_COMPILES)
    np.testing.assert_allclose(np.asarray(f(x)), np.tanh(np.asarray(x)) * 3.0, rtol=1e-6)
    g(x, x)
    assert len(_COMPILES) == n  # jit found both programs: nothing compiled again
    g(x[:2], x)  # a new shape still compiles (the listener sees compiles)
    assert len(_COMPILES) > n


def test_compile_workers_by_backend_and_serial_compiles_stay_in_the_calling_thread():
    cfg = ml_collections.ConfigDict({"precompile_workers": 0})
    assert loop.precompile_workers(cfg, "gpu") == 1 and loop.precompile_workers(cfg, "tpu") == 1
    assert loop.precompile_workers(cfg, "cpu") is None  # one thread per program
    assert loop.precompile_workers(ml_collections.ConfigDict(), "cpu") is None  # configs from before the key
    cfg.precompile_workers = 3
    assert loop.precompile_workers(cfg, "gpu") == 3
    cfg.precompile_workers = -1
    with pytest.raises(ValueError, match="precompile_workers"):
        loop.precompile_workers(cfg, "cpu")
    x = jnp.arange(6.0)
    for workers, in_caller in ((1, True), (2, False)):
        jobs = {i: (jax.jit(lambda a, i=i: jnp.sin(a) + i + 10 * workers), (x,)) for i in range(2)}
        n = len(_COMPILE_THREADS)
        out = loop.compile_concurrently(jobs, workers)
        threads = _COMPILE_THREADS[n:]
        assert len(threads) == 2
        assert all(t == threading.get_ident() for t in threads) == in_caller
        for i in range(2):
            np.testing.assert_allclose(np.asarray(out[i](x)), np.sin(np.arange(6.0)) + i + 10 * workers, rtol=1e-6)


def test_select_frames_fixed_for_ablation():
    frames, mask = jax.vmap(lambda L: augment.select_frames(jax.random.PRNGKey(0), L, 20, 5, False))(
        jnp.asarray([1, 2, 3, 9, 20]))
    frames, mask = np.asarray(frames), np.asarray(mask)
    np.testing.assert_array_equal(mask.sum(1), [2, 2, 3, 5, 5])
    np.testing.assert_array_equal(frames[3], [0, 2, 4, 6, 8])
    np.testing.assert_array_equal(frames[4], [0, 5, 10, 14, 19])
    np.testing.assert_array_equal(frames[1, :2], [0, 1])


def test_select_keypoints_invariants():
    M, k_min, k_max = 10, 2, 6
    rng = np.random.default_rng(1)
    valid = rng.random((3000, M)) < 0.7
    valid[:, 0] = True
    keys = jax.random.split(jax.random.PRNGKey(1), valid.shape[0])
    idx, mask = jax.jit(jax.vmap(lambda k, v: augment.select_keypoints(k, v, k_min, k_max, True)))(
        keys, jnp.asarray(valid))
    idx, mask = np.asarray(idx), np.asarray(mask)
    K = mask.sum(1)
    assert np.all(np.diff(mask.astype(int), axis=1) <= 0)
    for v, ix, k in zip(valid, idx, K):
        n = v.sum()
        assert min(k_min, n) <= k <= min(k_max, n)
        chosen = ix[:k]
        assert len(set(chosen)) == k and np.all(v[chosen])
    assert set(K[valid.sum(1) >= k_max]) == set(range(k_min, k_max + 1))
    # Each valid keypoint is picked: the first slot is roughly uniform over the valid ones.
    assert len(np.unique(idx[:, 0])) == M
    # Fewer tracks than the bucket (M < k_max) pads with masked entries; ablation = first K_max in order.
    ix, m = augment.select_keypoints(jax.random.PRNGKey(0), jnp.ones(3, bool), 1, 5, False)
    np.testing.assert_array_equal(np.asarray(m), [1, 1, 1, 0, 0])
    np.testing.assert_array_equal(np.asarray(ix)[:3], [0, 1, 2])


def test_keypoint_noise_scales_with_visibility():
    n = 20000
    visible = jnp.asarray(np.arange(n) % 3 == 0)
    u = jnp.zeros((n, 3))
    noisy = np.asarray(augment.keypoint_noise(jax.random.PRNGKey(2), u, visible, 0.005, 0.03))
    vis = np.asarray(visible)
    assert np.std(noisy[vis]) == pytest.approx(0.005, rel=0.03)
    assert np.std(noisy[~vis]) == pytest.approx(0.03, rel=0.03)
    assert abs(np.mean(noisy[~vis])) < 1e-3


def test_point_cloud_noise():
    n = 20000
    pts = jnp.tile(jnp.asarray([[0.5, 0.0, 0.1]]), (n, 1))
    mask = jnp.asarray(np.arange(n) % 4 != 0)
    lo, hi = (0.0, -0.5, 0.0), (1.0, 0.5, 0.4)
    out = np.asarray(augment.point_cloud_noise(jax.random.PRNGKey(3), pts, mask, 0.003, 0.05, lo, hi))
    m = np.asarray(mask)
    np.testing.assert_array_equal(out[~m], np.asarray(pts)[~m])  # padding untouched
    d = np.linalg.norm(out[m] - np.asarray(pts)[m], axis=1)
    spurious = d > 0.05
    assert spurious.mean() == pytest.approx(0.05, abs=0.006)
    assert np.all(out[m][spurious] >= lo) and np.all(out[m][spurious] <= hi)
    assert np.std(out[m][~spurious] - np.asarray(pts)[m][~spurious]) == pytest.approx(0.003, rel=0.03)


def test_augment_batch_builds_consistent_spec(data_dir):
    arrays = Dataset(data_dir).load_all()
    batch = Sampler(arrays, batch_size=32, action_horizon=8, seed=0).batch(0)
    cfg = tiny_config(data_dir).augment
    cfg.workspace_lo, cfg.workspace_hi = (0.0, -1.0, 0.0), (1.0, 1.0, 0.5)
    obs, spec = jax.jit(lambda k, b: augment.augment_batch(k, b, cfg))(jax.random.PRNGKey(0), batch)
    H = np.asarray(spec["step_mask"]).sum(1)
    K = np.asarray(spec["keypoint_mask"]).sum(1)
    assert spec["targets"].shape == (32, cfg.h_max, cfg.k_max, 3)
    assert np.all((H >= 2) & (H <= cfg.h_max)) and np.all((K >= cfg.k_min) & (K <= cfg.k_max))
    tg = np.asarray(spec["targets"])
    for i in range(32):
        L = batch["length"][i]
        tracks = batch["tracks"][i]
        # Locate the chosen keypoints via c[0] (initial positions) and check c[H-1] is their final position.
        kp = [int(np.argmin(np.linalg.norm(tracks[0] - tg[i, 0, j], axis=-1))) for j in range(K[i])]
        assert len(set(kp)) == K[i]
        np.testing.assert_array_equal(tg[i, 0, :K[i]], tracks[0, kp])
        np.testing.assert_array_equal(tg[i, H[i] - 1, :K[i]], tracks[L - 1, kp])
        # u_t = the same keypoints at t, plus noise of ~cm scale at most.
        assert np.max(np.abs(np.asarray(obs["keypoints"])[i, :K[i]] - batch["keypoints"][i, kp])) < 0.2
    # Ablation switches: no randomisation and no noise -> u is exact and the spec deterministic.
    cfg2 = ml_collections.ConfigDict(cfg.to_dict())
    cfg2.flow_randomization, cfg2.keypoint_noise = False, False
    f2 = jax.jit(lambda k, b: augment.augment_batch(k, b, cfg2))
    o1, s1 = f2(jax.random.PRNGKey(0), batch)
    o2, s2 = f2(jax.random.PRNGKey(1), batch)
    np.testing.assert_array_equal(np.asarray(s1["targets"]), np.asarray(s2["targets"]))
    np.testing.assert_array_equal(np.asarray(o1["keypoints"]), batch["keypoints"][:, :cfg.k_max])
    assert np.all(np.asarray(s1["keypoint_mask"]).sum(1) == cfg.k_max)
    assert np.all(np.asarray(s1["step_mask"]).sum(1) == np.minimum(cfg.h_max, batch["length"]))


def test_policy_batch_with_relative_action_positions(data_dir):
    """The train / validation steps' targets in "relative" mode: the same normalised chunk shifted by the
    current TCP position (over the action std), everything else identical."""
    arrays = Dataset(data_dir).load_all()
    batch = Sampler(arrays, batch_size=4, action_horizon=8, seed=0).batch(1)
    cfg = tiny_config(data_dir).augment
    cfg.workspace_lo, cfg.workspace_hi = (0.0, -1.0, 0.0), (1.0, 1.0, 0.5)
    rng = np.random.default_rng(0)
    norm = {"action_mean": rng.normal(size=10).astype(np.float32),
            "action_std": rng.uniform(0.5, 2, 10).astype(np.float32),
            "proprio_mean": np.zeros(17, np.float32), "proprio_std": np.ones(17, np.float32)}
    key = jax.random.PRNGKey(2)
    oa, sa, aa, ma = augment.make_policy_batch(batch, key, norm, cfg, "absolute")
    orel, srel, ar, mr = augment.make_policy_batch(batch, key, norm, cfg, "relative")
    shift = np.zeros((4, 1, 10), np.float32)
    shift[:, 0, :3] = batch["proprio"][:, 8:11] / norm["action_std"][:3]
    np.testing.assert_allclose(np.asarray(aa) - np.asarray(ar), np.broadcast_to(shift, aa.shape), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(orel.keypoints), np.asarray(oa.keypoints))
    np.testing.assert_array_equal(np.asarray(srel.targets), np.asarray(sa.targets))
    np.testing.assert_array_equal(np.asarray(mr), np.asarray(ma))


def test_lr_schedule_matches_optax():
    c = ml_collections.ConfigDict({"num_steps": 100, "optim": {"lr": 2e-3, "warmup_steps": 10,
                                                                "final_lr_ratio": 0.1}})
    ref = optax.warmup_cosine_decay_schedule(0.0, 2e-3, 10, 100, 2e-4)
    for s in (0, 1, 5, 10, 11, 50, 99, 100, 150):
        assert optim.lr_at(c, s) == pytest.approx(float(ref(s)), rel=1e-5, abs=1e-12)


# ------------------------------------------------------------------------------------------- training

def test_training_lowers_loss(run_a):
    _, out = run_a
    losses = np.array([h["loss"] for h in out["history"]])
    assert len(losses) == 30 and np.all(np.isfinite(losses))
    first, last = losses[:5].mean(), losses[-5:].mean()
    assert last < 0.8 * first, (first, last)
    assert out["history"][-1]["samples_per_s"] > 0


def test_each_logged_step_splits_its_wall_time_into_host_dispatch_and_wait(run_a):
    """The step's wall time (from the interval's throughput) holds its three measured parts: each non-negative,
    together no more than the step (the logging itself is the rest)."""
    _, out = run_a
    timed = [h for h in out["history"] if np.isfinite(h["samples_per_s"])]
    assert len(timed) >= 25
    for h in timed:
        parts = [h["host_ms"], h["dispatch_ms"], h["wait_ms"]]
        assert min(parts) >= 0.0 and h["step_ms"] > 0, h
        assert sum(parts) <= h["step_ms"] * (1 + 1e-9), h


def test_resume_is_exact(run_a, data_dir, tmp_path):
    workdir_a, _ = run_a
    workdir = str(tmp_path / "run_b")
    cfg = tiny_config(data_dir)
    loop.train(cfg, workdir, stop_at=3)  # "killed" after step 3 (its checkpoint is on disk)
    assert checkpoints.Checkpointer(os.path.join(workdir, "checkpoints")).all_steps() == [3]
    out = loop.train(tiny_config(data_dir), workdir, stop_at=6)  # fresh objects, state from disk
    assert int(out["state"]["step"]) == 6
    ref = _restore_state(workdir_a, 6)
    got = _restore_state(workdir, 6)
    assert _max_diff(ref, got) == 0.0  # params, EMA, optimiser state, step, rng: bitwise
    assert _max_diff(ref["params"], jax.device_get(out["state"]["params"])) == 0.0
    # The 6-step state really differs from the 3-step one (the comparison can fail).
    assert _max_diff(_restore_state(workdir, 3)["params"], got["params"]) > 1e-4


def test_two_devices_match_one(data_dir, tmp_path):
    one = str(tmp_path / "one")
    two = str(tmp_path / "two")
    loop.train(tiny_config(data_dir, **{"optim.warmup_steps": 0}), one, stop_at=1)
    script = (
        "import sys, jax; sys.path.insert(0, %r); assert jax.device_count() == 2, jax.devices();"
        "import coil_jax, os; coil_jax.enable_compilation_cache(os.environ['COIL_JAX_CACHE']);"
        "from tests.test_train import tiny_config; from coil_jax.train import loop;"
        "loop.train(tiny_config(%r, **{'optim.warmup_steps': 0, 'per_device_batch_size': 2}), %r, stop_at=1)"
    ) % (REPO, data_dir, two)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    env.setdefault("COIL_JAX_CACHE", os.path.join(REPO, ".jax_cache"))
    r = subprocess.run([sys.executable, "-c", script], cwd=REPO, env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-4000:]
    a, b = _restore_state(one, 1), _restore_state(two, 1)
    # The all-reduced gradient equals the 1-device one up to float32 summation order (Adam's first moment
    # after one step is (1 - b1) * grad).
    b1 = tiny_config(data_dir).optim.b1
    ga = jax.tree.map(lambda m: m / (1 - b1), a["opt_state"][1]["mu"])
    gb = jax.tree.map(lambda m: m / (1 - b1), b["opt_state"][1]["mu"])
    assert _max_diff(ga, gb) < 1e-6
    assert max(float(np.abs(x).max()) for x in jax.tree.leaves(ga)) > 1e-3  # gradients are not ~0
    # Parameters after the step agree within 1e-5 wherever the gradient is above float noise. (Where it is
    # ~1e-10 -- e.g. attention key biases, whose true gradient is exactly 0 -- Adam's first step
    # g / (|g| + eps) amplifies summation-order noise to O(lr); those entries are covered by the check above.)
    for name in ("params", "ema_params"):
        for pa, pb, g in zip(jax.tree.leaves(a[name]), jax.tree.leaves(b[name]), jax.tree.leaves(ga)):
            sel = np.abs(g) > 1e-5
            assert np.all(np.abs(pa - pb)[sel] < 1e-5), name
    n_checked = sum(int((np.abs(g) > 1e-5).sum()) for g in jax.tree.leaves(ga))
    assert n_checked > 0.8 * sum(g.size for g in jax.tree.leaves(ga))
    init = jax.device_get(loop.create_train_state(
        tiny_config(data_dir), tiny_config(data_dir).model, optim.make_optimizer(tiny_config(data_dir)),
        loop.sharding.make_mesh())["params"])
    assert _max_diff(init, a["params"]) > 1e-4  # the step moved the parameters


def test_validation_on_held_out_episodes(data_dir, tmp_path, caplog):
    workdir = str(tmp_path / "val")
    cfg = tiny_config(data_dir, val_fraction=0.25, val_every=3, val_batches=2, num_steps=6, fit_batches=2,
                      start_batches=1)
    caplog.set_level(logging.INFO, logger="coil_jax")
    out = loop.train(cfg, workdir)
    # Without a progress bar the log shows the start-up phases, every logged step and each validation pass.
    t = out["timings"]
    phases = ("load", "sampler", "compile", "state", "first_step")
    assert all(t[k] > 0 for k in phases) and len(t["validation"]) == 2
    lines = [r.getMessage() for r in caplog.records if r.name == "coil_jax.train.loop"]
    assert [m.split(" took")[0] for m in lines if m.startswith("start-up")] == [f"start-up: {k}" for k in phases]
    assert [m.split(" loss")[0] for m in lines if m.startswith("step") and " loss " in m] == [
        f"step {i}/6" for i in range(1, 7)]
    assert sum(" validation (" in m for m in lines) == 2
    with open(os.path.join(workdir, "checkpoints", "split.json")) as f:
        split = json.load(f)
    _, held_out = validate.split_episodes(8, 0.25, cfg.seed)
    assert split == {"num_episodes": 8, "val_episodes": held_out.tolist()} and len(held_out) == 2
    assert [r["step"] for r in out["val_history"]] == [3, 6]
    always = [k for k in validate.METRICS if "closed" not in k]  # a tiny batch may hold no closed chunk
    for r in out["val_history"]:
        assert all(np.isfinite(r[k]) for k in always)
        assert 0 < r["pos_err_hold"] < 1.0 and r["pos_err"] > 0 and 0 <= r["grip_err"] <= 1
        assert r["pos_err_other_spec"] > 0
    # The held-out validation frames are fixed: the hold-still reference does not depend on the parameters.
    assert out["val_history"][0]["pos_err_hold"] == pytest.approx(out["val_history"][1]["pos_err_hold"], rel=1e-6)
    # The in-sample metrics are over fixed frames of training episodes only: their hold-still reference is
    # that of the frames a training-split sampler with the fit seed draws (numpy).
    train_ids = np.setdiff1d(np.arange(8), held_out)
    fit = Sampler.from_dataset(data_dir, batch_size=cfg.per_device_batch_size,
                               action_horizon=cfg.model.action_horizon, episodes=train_ids,
                               seed=cfg.seed + validate.FIT_SEED_OFFSET)
    from scipy.spatial.transform import Rotation

    def hold_errors(b):
        """(position [B, Ta] m, rotation [B, Ta] deg) of holding the current TCP pose against the chunk (scipy)."""
        def mat(r6):  # rot6d [..., 6] -> [..., 3, 3] by Gram-Schmidt
            a1, a2 = r6[..., :3], r6[..., 3:]
            b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
            a2 = a2 - (b1 * a2).sum(-1, keepdims=True) * b1
            b2 = a2 / np.linalg.norm(a2, axis=-1, keepdims=True)
            return np.stack([b1, b2, np.cross(b1, b2)], -1)

        now = mat(b["proprio"][:, 11:17].astype(np.float64))[:, None]
        demo = mat(b["actions"][..., 3:9].astype(np.float64))
        rel = Rotation.from_matrix(np.broadcast_to(now, demo.shape).reshape(-1, 3, 3)).inv() * \
            Rotation.from_matrix(demo.reshape(-1, 3, 3))
        return (np.linalg.norm(b["proprio"][:, None, 8:11] - b["actions"][..., :3], axis=-1),
                np.degrees(rel.magnitude()).reshape(demo.shape[:2]))

    d_all, r_all, m_all, closed_all = [], [], [], []
    for i in range(2):
        assert np.isin(fit.indices(i)[0], train_ids).all()
        b = fit.batch(i)
        d, r = hold_errors(b)
        d_all.append(d)
        r_all.append(r)
        m_all.append(b["action_mask"].astype(bool))
        closed_all.append(np.all((b["actions"][..., 9] >= 0.5) | ~m_all[-1], axis=1) & m_all[-1].any(1))
    d, dr, m, closed = map(np.concatenate, (d_all, r_all, m_all, closed_all))
    mc = m & closed[:, None]
    # The first-frame metrics are over t = 0 of held-out episodes, drawn with replacement (numpy reference).
    start = Sampler.from_dataset(data_dir, batch_size=cfg.per_device_batch_size,
                                 action_horizon=cfg.model.action_horizon, episodes=train_ids, seed=0).view(
        held_out, seed=cfg.seed + validate.START_SEED_OFFSET, first_frames=True)
    ep, t = start.indices(0)
    assert np.isin(ep, held_out).all() and (t == 0).all()
    first = start.batch(0)
    ds, rs = hold_errors(first)
    ms = first["action_mask"].astype(bool)
    for r in out["val_history"]:
        assert r["start_pos_err_hold"] == pytest.approx(ds[ms].mean(), rel=1e-5)
        assert r["start_rot_err_hold"] == pytest.approx(rs[ms].mean(), abs=0.05)  # float32 arccos near 0 deg
        assert np.isfinite(r["start_pos_err"]) and np.isfinite(r["start_rot_err_deg"])
    for r in out["val_history"]:
        assert all(np.isfinite(r["fit_" + k]) for k in always)
        # Pooled over both batches' valid chunk entries (and over the closed chunks' ones).
        assert r["fit_pos_err_hold"] == pytest.approx(d[m].mean(), rel=1e-5)
        if mc.any():
            assert r["fit_pos_err_hold_closed"] == pytest.approx(d[mc].mean(), rel=1e-5)
        else:
            assert np.isnan(r["fit_pos_err_hold_closed"])
        assert r["fit_rot_err_hold"] == pytest.approx(dr[m].mean(), abs=0.05)  # float32 arccos near 0 deg
    # Normalisation statistics come from the training split only.
    arrays = Dataset(data_dir).load_all()
    tr = np.setdiff1d(np.arange(8), held_out)
    ref = normalize.compute_norm_stats([{k: arrays[k][tr] for k in ("length", "actions")}
                                        | {"proprio": normalize.proprio_features(
                                            arrays["joint_pos"][tr], arrays["gripper"][tr], arrays["tcp_pose"][tr])}],
                                       action_horizon=cfg.model.action_horizon)
    np.testing.assert_allclose(out["norm_stats"]["action_mean"], ref["action_mean"], rtol=1e-6)
    np.testing.assert_allclose(out["norm_stats"]["action_std"], ref["action_std"], rtol=1e-6)
    # Resuming on a dataset whose split differs is refused, naming the file.
    with pytest.raises(ValueError, match="split.json"):
        loop.train(tiny_config(data_dir, val_fraction=0.4, val_every=3, val_batches=2, num_steps=9), workdir)


def test_sigterm_checkpoints_the_step_in_flight_and_resume_is_exact(run_a, data_dir, tmp_path, monkeypatch):
    orig = Sampler.batch

    def batch_then_sigterm(self, step):
        if step == 3:  # a real SIGTERM to this process, as `timeout` or a scheduler sends it
            os.kill(os.getpid(), signal.SIGTERM)
        return orig(self, step)

    monkeypatch.setattr(Sampler, "batch", batch_then_sigterm)
    previous = signal.getsignal(signal.SIGTERM)
    workdir = str(tmp_path / "term")
    out = loop.train(tiny_config(data_dir), workdir)  # 30 steps, checkpoints every 6
    assert out["stopped_at"] == 4 and int(out["state"]["step"]) == 4
    assert signal.getsignal(signal.SIGTERM) is previous  # the handler is uninstalled
    # Step 4 is no checkpoint_every step: it is on disk only because of the signal.
    assert checkpoints.Checkpointer(os.path.join(workdir, "checkpoints")).all_steps() == [4]
    monkeypatch.undo()
    out = loop.train(tiny_config(data_dir), workdir, stop_at=6)
    assert out["stopped_at"] is None
    assert _max_diff(_restore_state(run_a[0], 6), _restore_state(workdir, 6)) == 0.0


def test_final_checkpoint_is_saved_before_the_final_validation(data_dir, tmp_path, monkeypatch):
    # A kill during the last validation (on a GPU its first call compiles for a minute, past `timeout -k`'s
    # grace) must not lose the run's last steps: here that validation raises instead.
    def dies(self, params, norm):
        raise KeyboardInterrupt("killed during validation")

    monkeypatch.setattr(validate.Validator, "__call__", dies)
    workdir = str(tmp_path / "final")
    cfg = tiny_config(data_dir, val_fraction=0.25, val_every=1000, val_batches=1, num_steps=4, checkpoint_every=3)
    with pytest.raises(KeyboardInterrupt, match="during validation"):
        loop.train(cfg, workdir)
    # Step 4 is no checkpoint_every step: only the end of the run saves it.
    assert checkpoints.Checkpointer(os.path.join(workdir, "checkpoints")).all_steps() == [3, 4]
    # val_every = 0: no validation, not even the last step's (the same episodes still held out)
    out = loop.train(tiny_config(data_dir, val_fraction=0.25, val_every=0, val_batches=1, num_steps=4,
                                 checkpoint_every=3), str(tmp_path / "none"))
    assert out["val_history"] == [] and out["history"][-1]["step"] == 4
    with pytest.raises(ValueError, match=r"config.val_every: expected >= 1 .* or 0 \(none\), got -1"):
        loop.train(tiny_config(data_dir, val_every=-1, num_steps=1), str(tmp_path / "bad"))


def test_nan_stops_without_saving(data_dir, tmp_path, monkeypatch):
    orig = Sampler.batch

    def bad_batch(self, step):
        b = orig(self, step)
        if step == 1:
            b["actions"] = np.full_like(b["actions"], np.nan)
        return b

    monkeypatch.setattr(Sampler, "batch", bad_batch)
    workdir = str(tmp_path / "nan")
    with pytest.raises(FloatingPointError, match="step 1"):
        loop.train(tiny_config(data_dir, checkpoint_every=1), workdir, stop_at=4)
    ck = checkpoints.Checkpointer(os.path.join(workdir, "checkpoints"))
    assert ck.all_steps() == [1]
    st = _restore_state(workdir, 1)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(st["params"]))


def load_policy_spec_limits(ckpt_dir):
    from coil_jax.policy.config import spec_limits
    from coil_jax.policy.inference import load_policy

    return spec_limits(load_policy(ckpt_dir).model_config)


def test_resolve_config_refuses_an_augment_range_beyond_the_model():
    from coil_jax.train.loop import resolve_config

    c = tiny_config("unused", **{"augment.k_max": 40, "augment.workspace_lo": (0, 0, 0),
                                 "augment.workspace_hi": (1, 1, 1)})
    with pytest.raises(ValueError, match="augment.k_max = 40 exceeds model.k_max = 32"):
        resolve_config(c, {})


def test_the_workspace_box_is_the_datas_rounded_outward_and_clipped_to_the_crop():
    """The spurious points' box (a constant of the compiled step): the valid points' bounding box rounded outward
    to the 5 cm grid, so datasets whose extremes differ by millimetres share it (and one compiled program), and
    clipped to the collector's crop box where the dataset names it."""
    from coil_jax.train.loop import WORKSPACE_GRID, resolve_config, workspace_box

    rng = np.random.default_rng(0)
    pts = rng.uniform([0.12, -0.43, 0.01], [0.81, 0.47, 0.38], size=(6, 2, 40, 3)).astype(np.float32)
    mask = rng.uniform(size=pts.shape[:3]) < 0.8
    pts[0, 0, 0], mask[0, 0, 0] = (5.0, 5.0, 5.0), False  # an invalid point counts for nothing
    raw_lo, raw_hi = (np.array(b) for b in workspace_box(pts, mask, grid=None))
    np.testing.assert_allclose(raw_lo, pts[mask].min(0), atol=1e-6)
    np.testing.assert_allclose(raw_hi, pts[mask].max(0), atol=1e-6)
    lo, hi = (np.array(b) for b in workspace_box(pts, mask))
    assert np.all(lo <= raw_lo) and np.all(hi >= raw_hi)
    assert np.all(raw_lo - lo < WORKSPACE_GRID) and np.all(hi - raw_hi < WORKSPACE_GRID)
    np.testing.assert_allclose(lo / WORKSPACE_GRID, np.round(lo / WORKSPACE_GRID), atol=1e-9)
    np.testing.assert_allclose(hi / WORKSPACE_GRID, np.round(hi / WORKSPACE_GRID), atol=1e-9)
    moved = pts.copy()
    moved[mask] += rng.uniform(-0.002, 0.002, size=moved[mask].shape)  # another dataset of the same scenes
    moved[mask] = np.clip(moved[mask], raw_lo, raw_hi)
    assert workspace_box(moved, mask) == workspace_box(pts, mask)
    # a box already on the grid stays (no float step outward)
    on_grid = np.zeros((1, 1, 2, 3), np.float32)
    on_grid[0, 0, 1] = (0.5, 0.25, 0.75)
    assert workspace_box(on_grid, np.ones((1, 1, 2), bool)) == ((0.0, 0.0, 0.0), (0.5, 0.25, 0.75))
    c = tiny_config("unused")
    crop = {"crop_low": [0.1, -0.42, 0.004], "crop_high": [1.0, 0.65, 0.7]}
    out = resolve_config(c, {"points": pts, "points_mask": mask}, crop)
    np.testing.assert_allclose(out.augment.workspace_lo, np.maximum(lo, crop["crop_low"]))
    np.testing.assert_allclose(out.augment.workspace_hi, np.minimum(hi, crop["crop_high"]))
    assert out.augment.workspace_lo[0] == 0.1 and out.augment.workspace_lo[1] == -0.42
    # without crop settings (synthetic data): the rounded box
    out = resolve_config(c, {"points": pts, "points_mask": mask})
    np.testing.assert_allclose(out.augment.workspace_lo, lo)


def test_load_inference_bundle(run_a, data_dir):
    workdir, out = run_a
    ema, cfg, stats = checkpoints.load_inference_bundle(os.path.join(workdir, "checkpoints"))
    assert jax.tree.structure(ema) == jax.tree.structure(out["state"]["ema_params"])
    assert _max_diff(ema, jax.device_get(out["state"]["ema_params"])) == 0.0
    assert all(isinstance(x, np.ndarray) for x in jax.tree.leaves(ema))
    assert cfg.model.embed_dim == 16 and tuple(cfg.model.unet_down_dims) == (16, 32)
    assert len(cfg.augment.workspace_lo) == 3  # resolved from the data
    # the trained spec range travels with the model config: infer refuses larger specs (test_infer)
    assert (cfg.model.trained_h_max, cfg.model.trained_k_max) == (6, 4)
    assert load_policy_spec_limits(os.path.join(workdir, "checkpoints")) == (6, 4)
    # The data's observation settings travel with the checkpoint (evaluation uses them).
    from coil_jax.data.dataset import load_metadata, observation_settings

    obs = observation_settings(load_metadata(data_dir))
    assert obs["num_points"] == 48
    assert cfg.observation.to_dict() == {k: tuple(v) if isinstance(v, list) else v for k, v in obs.items()}
    from coil_jax.eval import rollout
    from coil_jax.policy.inference import load_policy, random_policy

    assert rollout.policy_eval_config(load_policy(os.path.join(workdir, "checkpoints"))).num_points == 48
    assert rollout.policy_eval_config(random_policy()) == rollout.EvalConfig()  # no data: the defaults
    assert set(stats) == set(normalize.NORM_KEYS) and stats["action_mean"].shape == (10,)
    for k in normalize.NORM_KEYS:
        np.testing.assert_array_equal(stats[k], out["norm_stats"][k])
    # The EMA differs from the raw params, and is usable by the model.
    assert _max_diff(ema, jax.device_get(out["state"]["params"])) > 0
    from coil_jax.policy import flow
    from coil_jax.policy.model import COILPolicy, example_batch

    obs, spec, _ = example_batch(cfg.model, B=2, N=32, H=3, K=2)
    a = flow.sample(COILPolicy(cfg.model), ema, obs, spec, jax.random.PRNGKey(0), num_steps=2)
    assert a.shape == (2, 8, 10) and np.all(np.isfinite(np.asarray(a)))


def test_cli_end_to_end(data_dir, run_a, tmp_path):
    workdir = str(tmp_path / "cli")
    flags = {**OVERRIDES, "data_dir": data_dir, "workdir": workdir, "num_steps": 4, "log_every": 2,
             "checkpoint_every": 2}
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.setdefault("COIL_JAX_CACHE", os.path.join(REPO, ".jax_cache"))
    r = subprocess.run([sys.executable, "-m", "experiments.train",
                        "--config=experiments/configs/train_default.py", *_flags(flags)],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-4000:]
    assert "final step 4" in r.stdout
    ck = os.path.join(workdir, "checkpoints")
    assert checkpoints.Checkpointer(ck).all_steps() == [2, 4]
    with open(os.path.join(ck, "config.json")) as f:
        assert json.load(f)["num_steps"] == 4
    events = glob.glob(os.path.join(workdir, "tb", "events.out.tfevents.*"))
    assert events and os.path.getsize(events[0]) > 0
    tags = _event_tags(events[0])
    assert {"train/loss", "train/lr", "train/grad_norm", "train/samples_per_s"} <= tags


def _event_tags(path):
    import struct

    from tensorboardX.proto import event_pb2

    tags = set()
    with open(path, "rb") as f:
        while True:
            head = f.read(12)
            if len(head) < 12:
                break
            (n,) = struct.unpack("Q", head[:8])
            data = f.read(n)
            f.read(4)
            ev = event_pb2.Event()
            ev.ParseFromString(data)
            for v in ev.summary.value:
                tags.add(v.tag)
    return tags
