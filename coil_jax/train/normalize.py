"""Proprioception features and action / proprioception normalisation statistics.

The policy sees `proprio` = [joint_pos (7), gripper (1), tcp position (3), tcp rot6d (6)] = 17 numbers,
and predicts actions [x, y, z, r6, g] = 10 numbers (docs/ARCHITECTURE.md). Both are standardised with a
per-dimension mean / std computed once over every valid frame of the training set. The statistics are
accumulated in float64 (sums over millions of frames in float32 lose digits) and saved next to the
checkpoint, so inference un-normalises with exactly the numbers training used.
"""
from __future__ import annotations

import json
import os

import numpy as np

from coil_jax.policy.actions import actions_to_model, check_action_positions

PROPRIO_DIM = 17
ACTION_DIM = 10
NORM_KEYS = ("action_mean", "action_std", "proprio_mean", "proprio_std")

# A dimension that never varies in the data (e.g. a fixed gripper) would divide by ~0; its normalised
# value is then ~0 anyway, so a floor on the std only keeps the numbers finite.
MIN_STD = 1e-4


def quat_to_rot6d(quat):
    """MuJoCo quaternion (w, x, y, z) -> first two rotation-matrix columns, flattened col0 then col1.

    quat: [..., 4] (need not be unit length) -> [..., 6]. numpy or jax.numpy arrays (uses only arithmetic).
    """
    xp = np if isinstance(quat, np.ndarray) else _jnp()
    q = quat / xp.linalg.norm(quat, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    col0 = xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], axis=-1)
    col1 = xp.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], axis=-1)
    return xp.concatenate([col0, col1], axis=-1)


def _jnp():
    import jax.numpy as jnp

    return jnp


def proprio_features(joint_pos, gripper, tcp_pose):
    """[..., 7], [..., 1], [..., 7] (pos + quat wxyz) -> proprio [..., 17] (float32)."""
    joint_pos = np.asarray(joint_pos, np.float64)
    gripper = np.asarray(gripper, np.float64)
    tcp_pose = np.asarray(tcp_pose, np.float64)
    feats = np.concatenate([joint_pos, gripper, tcp_pose[..., :3], quat_to_rot6d(tcp_pose[..., 3:7])], axis=-1)
    assert feats.shape[-1] == PROPRIO_DIM, feats.shape
    return feats.astype(np.float32)


class _Moments:
    """Streaming float64 sum / sum of squares per dimension (shifted by the first chunk's mean so
    the subtraction E[x^2] - E[x]^2 does not cancel catastrophically for large offsets)."""

    def __init__(self, dim):
        self.n = 0
        self.shift = None
        self.s1 = np.zeros(dim, np.float64)
        self.s2 = np.zeros(dim, np.float64)

    def add(self, x):
        x = np.asarray(x, np.float64).reshape(-1, self.s1.shape[0])
        if x.shape[0] == 0:
            return
        if self.shift is None:
            self.shift = x.mean(axis=0)
        d = x - self.shift
        self.n += x.shape[0]
        self.s1 += d.sum(axis=0)
        self.s2 += (d * d).sum(axis=0)

    def finish(self):
        assert self.n > 0, "no valid frames"
        m = self.s1 / self.n
        var = np.maximum(self.s2 / self.n - m * m, 0.0)
        return self.shift + m, np.sqrt(var)


def compute_norm_stats(episodes, min_std: float = MIN_STD, action_positions: str = "absolute",
                       action_horizon: int = 1) -> dict:
    """Mean / std of actions (in the model's representation) and proprioception over all valid frames.

    episodes: an iterable of dicts (one per shard or chunk) with 'length' [E], 'actions' [E,T,10], and
      either 'proprio' [E,T,17] or 'joint_pos' [E,T,7], 'gripper' [E,T,1], 'tcp_pose' [E,T,7];
      frames t >= length[e] are padding.
    action_positions "relative": the action statistics are those of every chunk entry a[t + i] (i <
      action_horizon, clamped at the episode's last frame as the sampler pads) taken relative to the TCP
      position at t, the targets the model is trained on.
    Returns {'action_mean','action_std' [10], 'proprio_mean','proprio_std' [17]} as float32 numpy arrays.
    """
    check_action_positions(action_positions)
    act, pro = _Moments(ACTION_DIM), _Moments(PROPRIO_DIM)
    for chunk in episodes:
        length = np.asarray(chunk["length"])
        actions = np.asarray(chunk["actions"])
        T = actions.shape[1]
        valid = np.arange(T)[None, :] < length[:, None]  # [E, T]
        if "proprio" in chunk:
            proprio = np.asarray(chunk["proprio"])
        else:
            proprio = proprio_features(chunk["joint_pos"], chunk["gripper"], chunk["tcp_pose"])
        pro.add(proprio[valid])
        if action_positions == "absolute":
            act.add(actions[valid])
            continue
        e_idx = np.arange(actions.shape[0])[:, None]
        for i in range(int(action_horizon)):
            ti = np.minimum(np.arange(T)[None, :] + i, np.maximum(length[:, None] - 1, 0))  # [E, T]
            act.add(actions_to_model(actions[e_idx, ti][:, :, None], proprio, action_positions)[:, :, 0][valid])
    a_mean, a_std = act.finish()
    p_mean, p_std = pro.finish()
    out = {"action_mean": a_mean, "action_std": np.maximum(a_std, min_std),
           "proprio_mean": p_mean, "proprio_std": np.maximum(p_std, min_std)}
    return {k: v.astype(np.float32) for k, v in out.items()}


def normalize(x, mean, std):
    return (x - mean) / std


def unnormalize(x, mean, std):
    return x * std + mean


def save_norm_stats(path: str, stats: dict) -> None:
    """JSON (human-readable, exact round trip of float32 through Python floats)."""
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump({k: np.asarray(stats[k], np.float64).tolist() for k in NORM_KEYS}, f, indent=1)
    os.replace(tmp, path)


def load_norm_stats(path: str) -> dict:
    with open(path) as f:
        raw = json.load(f)
    return {k: np.asarray(raw[k], np.float32) for k in NORM_KEYS}
