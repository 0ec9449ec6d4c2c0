"""Held-out validation: which episodes the trainer never sees, and how well the policy imitates them.

`split_episodes` holds out a fixed, seeded fraction of the dataset's episodes (whole episodes, so no frame
of a held-out demonstration leaks into training). `Validator` draws a fixed set of held-out frames once and,
every `config.val_every` steps, runs one jitted program on them with the EMA parameters:

| metric | meaning |
|---|---|
| `val/loss` | the flow-matching loss (same augmentation and tau / noise law as training, fixed key) |
| `val/pos_err` | metres: mean over valid chunk steps of the distance between the sampled chunk's TCP |
|  | position target (Euler, `model.num_sampling_steps`) and the demonstration's |
| `val/rot_err_deg` | degrees: the same for the TCP orientation (angle of R_pred^T R_demo) |
| `val/grip_err` | mean absolute error of the gripper command g in [0, 1] |
| `val/pos_err_hold` | reference: `pos_err` of a policy that holds the current TCP position for the whole chunk |
| `val/pos_err_closed`, | `pos_err` and `pos_err_hold` on the chunks whose demonstrated gripper command is closed |
| `val/pos_err_hold_closed` | (g >= 0.5) at every valid step: the hand carries something the whole chunk |
| `val/rot_err_hold` | reference: `rot_err_deg` of holding the current TCP orientation for the whole chunk |
| `val/pos_err_other_spec` | `pos_err` when each example gets another example's spec (the batch's previous one, moved |
|  | so that its first step's keypoint centroid sits on this example's tracked-keypoint centroid), |
|  | same observation and same noise |

`pos_err` well below `pos_err_hold` means the policy predicts where the demonstration goes, not just where
the hand is. While carrying, the motion is what the spec asks for (random primitives) or what the task
implies (scripted demos); `pos_err_closed` near `pos_err_hold_closed` is a policy that has not learned it.
`pos_err_other_spec` near `pos_err` is a policy that does not read its spec: it predicts the motion from
the scene alone (enough for one stereotyped task, never for random primitives); it costs one more
sampling pass per validation batch. Each metric is pooled over the batches' valid chunk entries (the loss:
the mean of the batches' losses). The same metrics on fixed frames of *training* episodes (`fit/*`, config
`fit_batches`) tell under- from over-fitting: `fit/pos_err` near `pos_err_hold` is a model (or data) that cannot fit what it
sees; `fit/pos_err` far below `val/pos_err` is one that memorises. The same metrics on the *first* frame of held-out
episodes (`start/*`, config `start_batches`: episodes drawn with replacement, each at t = 0) isolate the
decisions a policy makes at home, where nothing has moved yet: where to reach (`start/pos_err` against
`start/pos_err_hold`) and how to turn the hand for the grasp (`start/rot_err_deg` against
`start/rot_err_hold`: the grasp's yaw must come from the object, not from the proprioception). Pooled over all
frames, a policy that copies the current orientation, and continues a turn once begun, scores a small
`rot_err_deg` whatever yaw it starts turning to. These are open-loop imitation errors:
closed-loop success is `experiments.evaluate`'s job.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from coil_jax.control.ik import rot6d_to_matrix
from coil_jax.policy import flow
from coil_jax.policy.actions import TCP_POS, TCP_ROT, actions_from_model
from coil_jax.train import augment, normalize, sharding
from coil_jax.train.sampler import Sampler

METRICS = ("loss", "pos_err", "rot_err_deg", "grip_err", "pos_err_hold", "pos_err_closed", "pos_err_hold_closed",
           "rot_err_hold", "pos_err_other_spec")
# Offsets of the validation samplers' seeds: their frames must not be the training sampler's draws.
VAL_SEED_OFFSET = 7_919
FIT_SEED_OFFSET = 15_401
START_SEED_OFFSET = 23_173


def split_episodes(num_episodes: int, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train ids, held-out ids), both sorted int64: floor(fraction * E) episodes held out at random
    (seeded), at least one left for training. fraction in [0, 1)."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"config.val_fraction must be in [0, 1), got {fraction}")
    n_val = min(int(np.floor(fraction * num_episodes)), num_episodes - 1)
    perm = np.random.default_rng([int(seed), 104_729]).permutation(num_episodes)
    return np.sort(perm[n_val:]).astype(np.int64), np.sort(perm[:n_val]).astype(np.int64)


def chunk_errors(pred, target, mask):
    """Error sums of action chunks. pred / target: [B, Ta, 10] un-normalised, mask [B, Ta].

    Returns {'pos_err' (m), 'rot_err_deg', 'grip_err'}: each a (sum, count) pair over the valid (b, t)
    entries, so that batches pool exactly (the mean is sum / count).
    """
    pos = _pos_err(pred, target)
    rot = _rot_err_deg(pred[..., 3:9], target[..., 3:9])
    grip = jnp.abs(jnp.clip(pred[..., 9], 0.0, 1.0) - target[..., 9])
    return {"pos_err": _masked_sum(pos, mask), "rot_err_deg": _masked_sum(rot, mask),
            "grip_err": _masked_sum(grip, mask)}


def _rot_err_deg(r6_a, r6_b):
    """[..., 6] rot6d pairs -> [...] the angle (deg) of R_a^T R_b."""
    r_a, r_b = rot6d_to_matrix(r6_a), rot6d_to_matrix(r6_b)
    cos = (jnp.trace(jnp.swapaxes(r_a, -1, -2) @ r_b, axis1=-2, axis2=-1) - 1.0) / 2.0
    return jnp.degrees(jnp.arccos(jnp.clip(cos, -1.0, 1.0)))


def _pos_err(pred, target):
    return jnp.linalg.norm(pred[..., :3] - target[..., :3], axis=-1)


def _masked_sum(x, mask):
    m = mask.astype(jnp.float32)
    return jnp.sum(x * m), jnp.sum(m)


def closed_chunks(target, mask):
    """[B, Ta, 10], [B, Ta] -> [B] bool: the demonstrated gripper is closed (g >= 0.5) at every valid step."""
    m = mask.astype(bool)
    return jnp.all((target[..., 9] >= 0.5) | ~m, axis=1) & jnp.any(m, axis=1)


def other_spec(spec, keypoints):
    """Each example's spec replaced by the previous example's (cyclically), translated so that its first step's
    valid-keypoint centroid sits on this example's tracked-keypoint centroid: a spec of another motion at
    this example's place. spec: SpecBatch [B, H, K, 3]; keypoints [B, K, 3]. B = 1 returns the spec itself."""
    rolled = jax.tree.map(lambda a: jnp.roll(a, 1, axis=0), spec)

    def centroid(x, kp_mask):
        w = kp_mask[:, :, None].astype(x.dtype)
        return jnp.sum(x * w, 1) / jnp.maximum(jnp.sum(w, 1), 1.0)  # [B, 3]

    shift = centroid(keypoints, spec.keypoint_mask) - centroid(rolled.targets[:, 0], rolled.keypoint_mask)
    # This example's keypoint mask stays (it also masks u); the rolled spec's steps and motion come along.
    return spec.replace(targets=rolled.targets + shift[:, None, None], step_mask=rolled.step_mask)


def make_val_step(config, model, mesh):
    """jit(fn)(params, batch, norm, key) -> {METRICS: (sum, count)}; batch sharded on 'data', the rest replicated."""
    aug_config = config.augment
    use_mask = config.mask_padded_actions
    positions = config.model.get("action_positions", "absolute")

    def fn(params, batch, norm, key):
        k_aug, k_loss, k_noise = jax.random.split(key, 3)
        obs, spec, actions, mask = augment.make_policy_batch(batch, k_aug, norm, aug_config, positions)
        loss, _ = flow.loss(model, params, obs, spec, actions, k_loss, mask if use_mask else None)

        def sample(s):
            out = flow.sample(model, params, obs, s, k_noise)
            return actions_from_model(normalize.unnormalize(out, norm["action_mean"], norm["action_std"]),
                                      batch["proprio"], positions)

        pred = sample(spec)
        target = batch["actions"]
        out = chunk_errors(pred, target, mask)
        hold = batch["proprio"][:, None, TCP_POS]  # [B, 1, 3], broadcast over the chunk
        hold_err = jnp.linalg.norm(hold - target[..., :3], axis=-1)
        out["pos_err_hold"] = _masked_sum(hold_err, mask)
        closed = mask & closed_chunks(target, mask)[:, None]
        out["pos_err_closed"] = _masked_sum(_pos_err(pred, target), closed)
        out["pos_err_hold_closed"] = _masked_sum(hold_err, closed)
        hold_rot = jnp.broadcast_to(batch["proprio"][:, None, TCP_ROT], target[..., 3:9].shape)
        out["rot_err_hold"] = _masked_sum(_rot_err_deg(hold_rot, target[..., 3:9]), mask)
        out["pos_err_other_spec"] = _masked_sum(_pos_err(sample(other_spec(spec, obs.keypoints)), target), mask)
        out["loss"] = (loss, jnp.ones((), jnp.float32))
        return out

    repl, data = sharding.replicated(mesh), sharding.data_sharded(mesh)
    return jax.jit(fn, in_shardings=(repl, data, repl, repl), out_shardings=repl)


class Validator:
    """Fixed held-out frames (`num_batches` batches, placed on the devices once) and the compiled metric program.

    sampler: the training sampler; its arrays are shared, not copied (a view over `episodes`).
    seed_offset: VAL_SEED_OFFSET for held-out episodes, FIT_SEED_OFFSET for training ones (fixed frames
      that the training sampler may also draw), START_SEED_OFFSET for first frames; step_fn: a
      `make_val_step` program to share; first_frames: every frame is an episode's first (Sampler.view).
    """

    def __init__(self, sampler: Sampler, episodes, config, model, mesh, num_batches: int,
                 seed_offset: int = VAL_SEED_OFFSET, step_fn=None, first_frames: bool = False):
        view = sampler.view(episodes, seed=config.seed + seed_offset, first_frames=first_frames)
        self.batches = [sharding.shard_batch(view.batch(i), mesh) for i in range(int(num_batches))]
        self.key = jax.random.PRNGKey(config.seed + seed_offset)
        self.step_fn = step_fn or make_val_step(config, model, mesh)

    def __call__(self, params, norm) -> dict:
        """Each metric pooled over the batches (floats; NaN where no entry counts, e.g. no closed chunk)."""
        sums = {k: [0.0, 0.0] for k in METRICS}
        for i, b in enumerate(self.batches):
            m = jax.device_get(self.step_fn(params, b, norm, jax.random.fold_in(self.key, i)))
            for k in METRICS:
                sums[k][0] += float(m[k][0])
                sums[k][1] += float(m[k][1])
        return {k: s / n if n > 0 else float("nan") for k, (s, n) in sums.items()}
