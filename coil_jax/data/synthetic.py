"""A tiny synthetic dataset in the dataset schema (no simulator, so none of the optional scene fields
`qpos` / `scene_*`: it cannot be replayed in MuJoCo), for trainer tests and smoke runs.

Each episode: a table (static grid of points) and one rigid object (a blob of points) that slides from a
random start to a random goal on the table while turning about z, along a smooth ease-in-out path.
M keypoints lie on the object and are tracked exactly. The "robot" holds the object from above, and its
action at frame t is a deterministic function of the keypoints' motion:

    position = mean(keypoints[t+1]) + (0, 0, GRASP_HEIGHT)
    rot6d    = first two columns of Rz(yaw[t+1]) @ Rx(pi)   (gripper pointing down, turning with the object)
    g        = 1 while the object moves, 0 on the last frame

so a policy conditioned on the spec (future tracks) and u_t can learn it exactly. Proprioception follows
the TCP (tcp_pose = the current frame's version of the action), visibility is random per camera.
"""
from __future__ import annotations

import numpy as np

from coil_jax.data import dataset as ds
from coil_jax.train.normalize import quat_to_rot6d
from franka_scene import assets as A

GRASP_HEIGHT = 0.1


def _rz(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def make_episode(rng: np.random.Generator, T: int, N: int, M: int, C: int, S: int, min_length: int):
    """One episode's arrays (no E axis), padded to T frames by repeating the last frame."""
    L = int(rng.integers(min_length, T + 1))
    start = np.array([rng.uniform(0.35, 0.65), rng.uniform(-0.25, 0.25), 0.03])
    goal = np.array([rng.uniform(0.35, 0.65), rng.uniform(-0.25, 0.25), 0.03])
    yaw0, dyaw = rng.uniform(-np.pi, np.pi), rng.uniform(-1.0, 1.0)
    s = np.minimum(np.arange(T), L - 1) / max(L - 1, 1)
    s = 3 * s**2 - 2 * s**3  # ease in / out
    centre = start + s[:, None] * (goal - start)  # [T, 3]
    yaw = yaw0 + s * dyaw  # [T]
    R = _rz(yaw)  # [T, 3, 3]

    n_obj = N // 2
    body = rng.uniform(-1, 1, (n_obj, 3)) * np.array([0.04, 0.025, 0.02])  # object points, body frame
    kp_body = body[rng.choice(n_obj, M, replace=False)]
    keypoints = centre[:, None] + np.einsum("tij,mj->tmi", R, kp_body)  # [T, M, 3]
    obj_pts = centre[:, None] + np.einsum("tij,nj->tni", R, body)
    n_table = N - n_obj
    table = np.concatenate([rng.uniform([0.2, -0.4], [0.8, 0.4], (n_table, 2)), np.zeros((n_table, 1))], -1)
    points = np.concatenate([obj_pts, np.broadcast_to(table, (T, n_table, 3))], axis=1)
    points_mask = rng.random((T, N)) > 0.1  # some invalid (padding) points per frame
    points = np.where(points_mask[..., None], points, 0.0)

    down = np.diag([1.0, -1.0, -1.0])  # Rx(pi)
    tcp_R = R @ down
    tcp_quat = np.stack([A.mat_to_quat(r) for r in tcp_R.reshape(-1, 3, 3)]).reshape(tcp_R.shape[:-2] + (4,))
    tcp_pos = keypoints.mean(axis=1) + np.array([0, 0, GRASP_HEIGHT])
    nxt = np.minimum(np.arange(T) + 1, L - 1)
    g = (np.arange(T) < L - 1).astype(np.float64)[:, None]
    actions = np.concatenate([tcp_pos[nxt], quat_to_rot6d(tcp_quat[nxt]), g], axis=-1)
    phases = np.arange(7) * 0.7
    joint_pos = 0.5 * np.sin(tcp_pos[:, :1] * 5 + tcp_pos[:, 1:2] * 3 + phases) + 0.2 * np.cos(yaw[:, None] + phases)
    gripper = 0.085 - 0.06 * g
    asset_kind = np.full(S, -1, np.int32)
    asset_kind[0] = 0
    return {
        "length": np.int32(L),
        "points": points.astype(np.float16),
        "points_mask": points_mask,
        "keypoints": keypoints.astype(np.float32),
        "visibility": rng.random((T, M, C)) < 0.7,
        "keypoint_slot": np.zeros(M, np.int32),
        "joint_pos": joint_pos.astype(np.float32),
        "gripper": gripper.astype(np.float32),
        "tcp_pose": np.concatenate([tcp_pos, tcp_quat], -1).astype(np.float32),
        "actions": actions.astype(np.float32),
        "primitive": np.int32(0),
        "asset_kind": asset_kind,
    }


def make_synthetic_dataset(root: str, num_episodes: int = 8, episodes_per_shard: int = 4, T: int = 24,
                           N: int = 64, M: int = 8, C: int = 2, S: int = 7, min_length: int | None = None,
                           seed: int = 0) -> str:
    """Writes a dataset of `num_episodes` synthetic episodes into `root`; returns root."""
    dims = {"T": T, "N": N, "M": M, "C": C, "S": S}
    min_length = max(2, T // 2) if min_length is None else min_length
    config = dict(kind="synthetic", num_episodes=num_episodes, episodes_per_shard=episodes_per_shard,
                  min_length=min_length, num_points=N)
    meta = ds.make_metadata(dims, cameras={"synthetic": {"num_cameras": C}}, config=config, seed=seed)
    num_shards = -(-num_episodes // episodes_per_shard)

    def make_shard(i):
        eps = []
        for e in range(i * episodes_per_shard, min((i + 1) * episodes_per_shard, num_episodes)):
            ep = make_episode(np.random.default_rng([seed, e]), T, N, M, C, S, min_length)
            ep["seed"] = np.int64(seed * 1_000_003 + e)
            eps.append(ep)
        return {k: np.stack([ep[k] for ep in eps]) for k in eps[0]}, {"synthetic": True}

    ds.write_shards(root, meta, num_shards, make_shard)
    return root
