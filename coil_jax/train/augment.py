"""On-device training augmentation (runs inside the jitted train step).

Paper, "Imitation Learning with Hindsight Correspondence Estimation" + appendix:

* correspondence augmentation ("flow randomisation"): from an episode's dense hindsight tracks
  (T frames x M keypoints) draw H in [2, H_max] and K in [K_min, K_max], then a temporally ordered
  subset of H frames (always containing the first and the last frame, so c[0] are the initial positions
  and c[H-1] the achieved goal) and K keypoints without replacement. The result is padded to the static
  buckets H_max / K_max with masks, so every batch has the same shapes and nothing recompiles.
* tracked-keypoint noise: Gaussian noise on u_t, larger for keypoints no camera sees at t (an online
  tracker is much worse on occluded points).
* point-cloud noise: per-point Gaussian jitter plus a fraction of valid points replaced by spurious
  points uniform in the workspace box (stereo-depth outliers).

Every function here is per example (no batch axis) and takes an explicit key; `augment_batch` vmaps
them over per-example keys, so an example's augmentation depends only on (key, example) and not on how
the batch is split over devices.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from coil_jax.policy.actions import actions_to_model
from coil_jax.policy.types import Observation, SpecBatch
from coil_jax.train import normalize


def _pad_to(x, n, fill):
    """x [L] -> [n] (truncate or pad with `fill`)."""
    if x.shape[0] >= n:
        return x[:n]
    return jnp.concatenate([x, jnp.full((n - x.shape[0],), fill, x.dtype)])


def select_frames(key, length, num_frames: int, h_max: int, randomize: bool = True, h_min: int = 2):
    """Choose the spec's time steps from the frames [0, length) of one episode.

    key: PRNG key; length: int32 scalar (valid frames, >= 1); num_frames: T, the padded episode length.
    Returns (frames [h_max] int32, step_mask [h_max] bool). frames[:H] are strictly increasing (for
    length >= 2), frames[0] = 0, frames[H-1] = length-1; padded entries repeat the last frame.
    H ~ U[h_min, h_max], clipped to the episode's length (h_min > 2: a size bucket, see `size_buckets`).
    randomize=False (the "w/o flow randomisation" ablation): H = min(h_max, length), evenly spaced.
    """
    length = jnp.maximum(jnp.asarray(length, jnp.int32), 1)
    last = length - 1
    h = jnp.clip(length, 2, h_max)  # upper bound for H; frames must be distinct
    slot = jnp.arange(h_max)
    if randomize:
        k_h, k_f = jax.random.split(key)
        h = jax.random.randint(k_h, (), jnp.minimum(h_min, h), h + 1)
        t = jnp.arange(num_frames)
        interior = (t >= 1) & (t < last)
        score = jnp.where(interior, jax.random.uniform(k_f, (num_frames,)), 2.0)
        rank = jnp.argsort(jnp.argsort(score))  # rank of each frame; interior frames rank first
        chosen = (t == 0) | (t == last) | (interior & (rank < h - 2))
        # Chosen frames in increasing order first, the rest after (pushed past T).
        order = jnp.argsort(jnp.where(chosen, t, num_frames + t)).astype(jnp.int32)
        frames = _pad_to(order, h_max, 0)
        frames = jnp.where(slot < jnp.sum(chosen), frames, last)
    else:
        frames = jnp.round(slot * last / jnp.maximum(h - 1, 1)).astype(jnp.int32)
        frames = jnp.minimum(frames, last)
    step_mask = slot < h
    frames = jnp.where(step_mask, frames, last).astype(jnp.int32)
    return frames, step_mask


def select_keypoints(key, valid, k_min: int, k_max: int, randomize: bool = True):
    """Choose K of the M tracked keypoints without replacement.

    key: PRNG key; valid: [M] bool (tracked keypoints that exist).
    Returns (index [k_max] int32, keypoint_mask [k_max] bool); index[:K] are distinct valid keypoints
    in random order, K in [k_min, k_max] (clipped to the number of valid ones).
    randomize=False: K = min(k_max, #valid), the first valid keypoints in order.
    """
    m = valid.shape[0]
    n_valid = jnp.sum(valid).astype(jnp.int32)
    k_hi = jnp.clip(n_valid, 1, k_max)
    slot = jnp.arange(k_max)
    idx = jnp.arange(m)
    if randomize:
        k_k, k_p = jax.random.split(key)
        k_lo = jnp.minimum(k_min, k_hi)
        k = jax.random.randint(k_k, (), k_lo, k_hi + 1)
        score = jnp.where(valid, jax.random.uniform(k_p, (m,)), 2.0)
        order = jnp.argsort(score)
    else:
        k = k_hi
        order = jnp.argsort(jnp.where(valid, idx, m + idx))
    index = _pad_to(order.astype(jnp.int32), k_max, 0)
    mask = (slot < k) & (slot < n_valid)
    return index, mask


def keypoint_noise(key, u, visible, sigma_visible: float, sigma_occluded: float):
    """u [K,3] + N(0, sigma^2) with sigma per keypoint from visible [K] bool."""
    sigma = jnp.where(visible, sigma_visible, sigma_occluded)[:, None].astype(u.dtype)
    return u + sigma * jax.random.normal(key, u.shape, u.dtype)


def point_cloud_noise(key, points, mask, sigma: float, spurious_fraction: float, lo, hi):
    """points [N,3], mask [N] -> points with jitter and spurious points (masked-out entries unchanged).

    Each valid point is replaced with probability `spurious_fraction` by a point uniform in [lo, hi]^3.
    """
    k_n, k_r, k_u = jax.random.split(key, 3)
    out = points + sigma * jax.random.normal(k_n, points.shape, points.dtype)
    if spurious_fraction > 0:
        replace = jax.random.bernoulli(k_r, spurious_fraction, mask.shape) & mask
        spur = jax.random.uniform(k_u, points.shape, points.dtype, jnp.asarray(lo, points.dtype),
                                  jnp.asarray(hi, points.dtype))
        out = jnp.where(replace[:, None], spur, out)
    return jnp.where(mask[:, None], out, points)


def augment_example(key, ex, cfg):
    """One example of a host batch -> (obs fields, spec fields) before proprio normalisation.

    ex: dict with 'points' [N,3], 'points_mask' [N], 'keypoints' [M,3] (u_t of all M tracks),
      'visible' [M], 'keypoint_valid' [M], 'tracks' [T,M,3], 'length' [], 'proprio' [P].
    cfg: the `augment` ConfigDict (read at trace time; all static).
    """
    k_f, k_k, k_u, k_p = jax.random.split(key, 4)
    T = ex["tracks"].shape[0]
    frames, step_mask = select_frames(k_f, ex["length"], T, cfg.h_max, cfg.flow_randomization,
                                      cfg.get("h_min", 2))
    kp, kp_mask = select_keypoints(k_k, ex["keypoint_valid"], cfg.k_min, cfg.k_max, cfg.flow_randomization)
    targets = ex["tracks"][frames][:, kp]  # [H_max, K_max, 3]
    u = ex["keypoints"][kp]
    if cfg.keypoint_noise:
        u = keypoint_noise(k_u, u, ex["visible"][kp], cfg.sigma_visible, cfg.sigma_occluded)
    points = ex["points"]
    if cfg.point_noise > 0 or cfg.spurious_fraction > 0:
        points = point_cloud_noise(k_p, points, ex["points_mask"], cfg.point_noise, cfg.spurious_fraction,
                                   tuple(cfg.workspace_lo), tuple(cfg.workspace_hi))
    obs = {"points": points, "points_mask": ex["points_mask"], "keypoints": u, "proprio": ex["proprio"]}
    spec = {"targets": targets, "step_mask": step_mask, "keypoint_mask": kp_mask}
    return obs, spec


def size_buckets(cfg) -> list[tuple[dict, float]]:
    """The static spec shapes a run trains with, and how often: [(overrides, probability)].

    Without `cfg.h_buckets` / `cfg.k_buckets` (empty): one shape, every spec padded to (h_max, k_max).
    With them (ascending, ending at h_max / k_max), a step's whole batch uses one bucket (i, j): every H in
    (h_buckets[i-1], h_buckets[i]] and K in (k_buckets[j-1], k_buckets[j]], padded to (h_buckets[i],
    k_buckets[j]). A bucket is drawn with probability proportional to the (H, K) values it holds, so over
    steps each example's (H, K) is still uniform on [2, h_max] x [k_min, k_max]; the transformer stops
    spending most of its work on padding (uniform H and K fill ~28% of a 33 x 32 grid). One compiled step
    per bucket. overrides: the augment entries of the bucket (h_min, h_max, k_min, k_max).
    """
    h_max, k_max, k_min = int(cfg.h_max), int(cfg.k_max), int(cfg.k_min)
    hb = tuple(int(x) for x in (cfg.get("h_buckets", ()) or (h_max,)))
    kb = tuple(int(x) for x in (cfg.get("k_buckets", ()) or (k_max,)))
    for name, b, top, low in (("h_buckets", hb, h_max, 2), ("k_buckets", kb, k_max, k_min)):
        if list(b) != sorted(set(b)) or b[-1] != top or b[0] < low:
            raise ValueError(f"augment.{name}: expected strictly increasing sizes in [{low}, {top}] ending "
                             f"at {top}, got {b}")
    if not cfg.flow_randomization and (len(hb) > 1 or len(kb) > 1):
        raise ValueError("augment.h_buckets / k_buckets: size buckets need flow_randomization=True "
                         "(without it every spec has H = h_max and K = k_max)")
    h_ranges = [(2 if i == 0 else hb[i - 1] + 1, hb[i]) for i in range(len(hb))]
    k_ranges = [(k_min if j == 0 else kb[j - 1] + 1, kb[j]) for j in range(len(kb))]
    n_h, n_k = h_max - 1, k_max - k_min + 1
    out = []
    for h_lo, h_hi in h_ranges:
        for k_lo, k_hi in k_ranges:
            p = (h_hi - h_lo + 1) / n_h * (k_hi - k_lo + 1) / n_k
            out.append(({"h_min": h_lo, "h_max": h_hi, "k_min": k_lo, "k_max": k_hi}, p))
    return out


def bucket_config(cfg, overrides: dict):
    """A copy of the augment config with a size bucket's entries (size_buckets)."""
    c = ml_collections.ConfigDict(cfg.to_dict())
    for k, v in overrides.items():
        c[k] = v
    return c


def draw_bucket(seed: int, step: int, probs) -> int:
    """The size bucket of step `step`: a function of (seed, step) only, the same on every host and on resume."""
    rng = np.random.default_rng([int(seed), int(step), 0x5B])
    return int(rng.choice(len(probs), p=np.asarray(probs) / np.sum(probs)))


AUG_KEYS = ("points", "points_mask", "keypoints", "visible", "keypoint_valid", "tracks", "length", "proprio")


def augment_batch(key, batch, cfg):
    """Host batch (leading axis B) -> (obs dict, spec dict), one independent key per example."""
    ex = {k: batch[k] for k in AUG_KEYS}
    B = batch["length"].shape[0]
    keys = jax.random.split(key, B)
    return jax.vmap(lambda k, e: augment_example(k, e, cfg))(keys, ex)


def make_policy_batch(batch, key, norm, aug_config, action_positions: str = "absolute"):
    """Host batch (sampler.py) on device -> (Observation, SpecBatch, normalised actions [B,Ta,A], mask).

    action_positions: the model config's; the actions become the model's representation before normalising.
    """
    obs_d, spec_d = augment_batch(key, batch, aug_config)
    obs = Observation(points=obs_d["points"], points_mask=obs_d["points_mask"], keypoints=obs_d["keypoints"],
                      proprio=normalize.normalize(obs_d["proprio"], norm["proprio_mean"], norm["proprio_std"]))
    spec = SpecBatch(**spec_d)
    actions = actions_to_model(batch["actions"], batch["proprio"], action_positions)
    actions = normalize.normalize(actions, norm["action_mean"], norm["action_std"])
    return obs, spec, actions, batch["action_mask"]
