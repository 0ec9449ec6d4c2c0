"""Policy batch types (docs/ARCHITECTURE.md "Policy batch"), as pytrees.

Coordinates are metres in the robot base frame and are NOT normalised; `proprio` is normalised with the
dataset's proprio mean/std by whoever builds the batch (trainer or `infer`).
"""
import jax
from flax import struct


@struct.dataclass
class Observation:
    points: jax.Array  # [B, N, 3] point cloud x
    points_mask: jax.Array  # [B, N] bool, valid points
    keypoints: jax.Array  # [B, K, 3] tracked keypoints u (same K and order as the spec)
    proprio: jax.Array  # [B, P] normalised proprioception


@struct.dataclass
class SpecBatch:
    targets: jax.Array  # [B, H, K, 3] correspondence spec c
    step_mask: jax.Array  # [B, H] bool, valid steps
    keypoint_mask: jax.Array  # [B, K] bool, valid keypoints (also masks u)


@struct.dataclass
class PolicyParams:
    """Everything `infer` needs, as one pytree; the model config rides along as static (hashable) JSON."""
    model: dict  # flax variables {"params": ...}
    action_mean: jax.Array  # [A]
    action_std: jax.Array  # [A]
    proprio_mean: jax.Array  # [P]
    proprio_std: jax.Array  # [P]
    config_json: str = struct.field(pytree_node=False, default="")


def check_batch(obs: Observation, spec: SpecBatch) -> None:
    """Static shape checks (works under jit); raises ValueError naming the field."""
    def need(cond, field, expected, got):
        if not cond:
            raise ValueError(f"{field}: expected shape {expected}, got {tuple(got)}")

    need(obs.points.ndim == 3 and obs.points.shape[-1] == 3, "points", "[B, N, 3]", obs.points.shape)
    B, N = obs.points.shape[:2]
    need(obs.points_mask.shape == (B, N), "points_mask", f"[B, N] = {(B, N)}", obs.points_mask.shape)
    need(spec.targets.ndim == 4 and spec.targets.shape[0] == B and spec.targets.shape[-1] == 3,
         "targets", f"[B={B}, H, K, 3]", spec.targets.shape)
    H, K = spec.targets.shape[1:3]
    need(obs.keypoints.shape == (B, K, 3), "keypoints", f"[B, K, 3] = {(B, K, 3)}", obs.keypoints.shape)
    need(obs.proprio.ndim == 2 and obs.proprio.shape[0] == B, "proprio", f"[B={B}, P]", obs.proprio.shape)
    need(spec.step_mask.shape == (B, H), "step_mask", f"[B, H] = {(B, H)}", spec.step_mask.shape)
    need(spec.keypoint_mask.shape == (B, K), "keypoint_mask", f"[B, K] = {(B, K)}", spec.keypoint_mask.shape)
