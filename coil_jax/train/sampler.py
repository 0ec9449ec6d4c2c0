"""Host-side training batches from a dataset (the fields in FIELDS).

A batch is a dict of numpy arrays (leading axis B = this host's share of the global batch):

| key | shape | dtype | meaning |
|---|---|---|---|
| `points` | [B, N, 3] | float32 | point cloud at t |
| `points_mask` | [B, N] | bool | valid points at t |
| `keypoints` | [B, M, 3] | float32 | all M tracks at t (u before selection / noise) |
| `visible` | [B, M] | bool | any camera sees the keypoint at t |
| `keypoint_valid` | [B, M] | bool | the track exists (all True in schema v1) |
| `tracks` | [B, T, M, 3] | float32 | the episode's dense tracks (spec source, frames >= length are padding) |
| `length` | [B] | int32 | valid frames of the episode |
| `proprio` | [B, 17] | float32 | raw proprioception at t (normalised on device) |
| `actions` | [B, Ta, 10] | float32 | raw actions a[t : t+Ta], padded with the episode's last action |
| `action_mask` | [B, Ta] | bool | False past the episode end |

(episode, t) is drawn uniformly over all valid frames of the chosen episodes (default: all), except that a fixed
share `early_fraction` of each batch (default 0) is drawn at an episode's start: a uniform episode, t uniform in
[0, early_frames). Why: a random primitive turns the hand to its grasp yaw in its first ~20 frames of ~140, and
by frame 8 (19% of the turn commanded, always in its final direction) the hand's own pose (proprioception) shows
which way it turns; only the frames before make the policy read the yaw from the object, ~6% of uniform draws
(docs/RESULTS.md, section 4). The batch of
step `s` on host `p` is a pure function of (seed, s, p): resuming at step s gives exactly the batches an
uninterrupted run would have seen, whatever happened before. The correspondence / noise augmentation is
not done here but on the device (`coil_jax.train.augment`), from these raw arrays.
"""
from __future__ import annotations

import copy

import numpy as np

from coil_jax.data.dataset import Dataset
from coil_jax.train.normalize import proprio_features

FIELDS = ("length", "points", "points_mask", "keypoints", "visibility", "joint_pos", "gripper", "tcp_pose",
          "actions")
# ~90% of a dataset's bytes: left on disk as memory maps (dataset.ShardedArray), gathered per batch, so a
# GPU-scale dataset (4096 envs x 64 shards: ~170k episodes, ~150 GB of clouds, estimated) trains on less RAM.
MMAP_FIELDS = ("points", "points_mask")


class Sampler:
    """Uniform (episode, frame) sampler over a dataset held in host memory.

    arrays: dict with the fields in FIELDS, concatenated over shards (see `from_dataset`).
    batch_size: examples per call on this host; action_horizon: Ta.
    episodes: the episode indices to draw from (default: all); e.g. the training split (validate.py).
    early_fraction: share of each batch drawn at t < early_frames of a uniformly drawn episode (module docstring):
      round(early_fraction * batch_size) examples, at places in the batch drawn at random.
    """

    def __init__(self, arrays: dict, batch_size: int, action_horizon: int, seed: int, process_index: int = 0,
                 episodes=None, early_fraction: float = 0.0, early_frames: int = 8):
        if not 0.0 <= early_fraction <= 1.0:
            raise ValueError(f"early_fraction: expected a share in [0, 1], got {early_fraction!r}")
        if int(early_frames) < 1:
            raise ValueError(f"early_frames: expected an integer >= 1, got {early_frames!r}")
        self.early_count = int(round(early_fraction * int(batch_size)))
        self.early_frames = int(early_frames)
        self.batch_size = int(batch_size)
        self.action_horizon = int(action_horizon)
        self.seed = int(seed)
        self.process_index = int(process_index)
        self.length = np.asarray(arrays["length"], np.int32)
        if self.length.shape[0] == 0:
            raise ValueError("dataset has no episodes")
        self.points = arrays["points"]  # float16 (in memory or a ShardedArray of memory maps); cast per batch
        self.points_mask = arrays["points_mask"]
        self.keypoints = np.asarray(arrays["keypoints"], np.float32)
        self.visible = np.asarray(arrays["visibility"]).any(axis=-1)  # [E, T, M]
        self.actions = np.asarray(arrays["actions"], np.float32)
        self.proprio = proprio_features(arrays["joint_pos"], arrays["gripper"], arrays["tcp_pose"])
        self.num_frames = int(self.keypoints.shape[1])
        self.first_frames = False
        self._choose(episodes)

    def _choose(self, episodes) -> None:
        E = self.length.shape[0]
        self.episodes = np.arange(E, dtype=np.int64) if episodes is None else np.asarray(episodes, np.int64)
        if self.episodes.ndim != 1 or self.episodes.size == 0 or self.episodes.min() < 0 or self.episodes.max() >= E:
            raise ValueError(f"episodes: expected a non-empty 1-D list of indices in [0, {E}), got {episodes!r}")
        # Frame f of the concatenation of the chosen episodes' valid frames belongs to the j-th chosen
        # episode, j = searchsorted(ends, f, 'right').
        self.ends = np.cumsum(self.length[self.episodes].astype(np.int64))
        self.total_frames = int(self.ends[-1])

    def view(self, episodes, seed: int, first_frames: bool = False) -> "Sampler":
        """A sampler over other episodes of the same in-memory arrays (shared, not copied), with its own seed.
        first_frames: draw episodes uniformly (with replacement), each at its first frame t = 0. A view draws
        no early share (validation measures the data's own frame distribution)."""
        other = copy.copy(self)
        other.seed = int(seed)
        other.early_count = 0
        other.first_frames = bool(first_frames)
        other._choose(episodes)
        return other

    @classmethod
    def from_dataset(cls, root: str, **kw) -> "Sampler":
        return cls(Dataset(root).load_all(FIELDS, mmap=MMAP_FIELDS), **kw)

    def indices(self, step: int):
        """(episode [B], t [B]) of step `step` on this host; deterministic in (seed, step, process)."""
        rng = np.random.default_rng([self.seed, int(step), self.process_index])
        if self.first_frames:
            ep = self.episodes[rng.integers(0, self.episodes.size, size=self.batch_size)]
            return ep.astype(np.int64), np.zeros(self.batch_size, np.int64)
        f = rng.integers(0, self.total_frames, size=self.batch_size)
        j = np.searchsorted(self.ends, f, side="right")
        ep = self.episodes[j]
        t = f - (self.ends[j] - self.length[ep])
        if self.early_count:
            at = rng.permutation(self.batch_size)[:self.early_count]
            ep[at] = self.episodes[rng.integers(0, self.episodes.size, size=at.size)]
            t[at] = np.floor(rng.uniform(size=at.size) * np.minimum(self.early_frames, self.length[ep[at]]))
        return ep.astype(np.int64), t.astype(np.int64)

    def gather(self, ep, t) -> dict:
        """The batch dict (module docstring) of the given (episode, frame) pairs."""
        length = self.length[ep]
        steps = t[:, None] + np.arange(self.action_horizon)[None, :]
        action_mask = steps < length[:, None]
        steps = np.minimum(steps, (length - 1)[:, None])  # pad with the last action
        M = self.keypoints.shape[2]
        return {
            "points": self.points[ep, t].astype(np.float32),
            "points_mask": np.asarray(self.points_mask[ep, t], bool),
            "keypoints": self.keypoints[ep, t],
            "visible": self.visible[ep, t],
            "keypoint_valid": np.ones((ep.shape[0], M), bool),
            "tracks": self.keypoints[ep],
            "length": length.astype(np.int32),
            "proprio": self.proprio[ep, t],
            "actions": self.actions[ep[:, None], steps],
            "action_mask": action_mask,
        }

    def batch(self, step: int) -> dict:
        return self.gather(*self.indices(step))

    def state(self, next_step: int) -> dict:
        """JSON-able position, saved with each checkpoint (the step is the whole position)."""
        return {"seed": self.seed, "next_step": int(next_step), "batch_size": self.batch_size,
                "process_index": self.process_index}
