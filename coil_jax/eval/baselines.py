"""Baselines in the same framework (same data, same policy architecture and trainer, same evaluation).

  object_flow_2d   (in the spirit of Im2Flow2Act) the spec projected into one camera's image, depth dropped:
                   every keypoint (spec targets and tracked u) becomes the pseudo-point (u / W, v / H - 1/2, 0)
                   of its pixel in camera `camera`; the policy is trained on a dataset whose keypoint tracks
                   are transformed the same way (`make_2d_dataset`).
  ee_path_2d       (in the spirit of RT-Trajectory) the oracle's end-effector (TCP) path projected into the
                   image, no object keypoints: the spec is one "keypoint" following the projected TCP path,
                   and u is the projected current TCP. Trained on the dataset's projected TCP paths.
  heuristic_flow   (in the spirit of General Flow) no learning: after a scripted grasp (the oracle's own
                   actions up to the end of its lift, as the paper aligns the gripper by hand), every chunk
                   locates progress along the spec by the closest spec step to the tracked keypoints (centroid
                   of the moving keypoints), fits the rigid transform (Kabsch) that moves the tracked moving
                   keypoints onto the next step's targets, applies it to the TCP pose and sends that as the
                   IK target; it opens the gripper once the last step is reached within 2 cm.

The learned baselines are `LoadedPolicy`-like wrappers (`.params`, `.infer`), so the rollout passes their
weights as jit arguments; the heuristic is a `takes_step` policy reading `extra["grasp_actions"]`.
"""
from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np

from coil_jax.spec.spec import Spec

BASELINES = ("object_flow_2d", "ee_path_2d", "heuristic_flow")
RELEASE_TOL = 0.02  # m


# ---------------------------------------------------------------------------------------------- projection
def image_coords(points, K, T_base_cam, width: int, height: int):
    """Base-frame points [..., 3] -> pseudo-points (u / W, v / H - 0.5, 0) [..., 3] in camera (K, T_base_cam).

    Works on numpy and jax arrays. Depth is dropped; points behind the camera map to their (mirrored)
    projection, which cannot happen for table-top points and the side cameras."""
    xp = jnp if isinstance(points, jax.Array) else np
    K = xp.asarray(K, points.dtype)
    T = xp.asarray(T_base_cam, points.dtype)
    cam = (points - T[:3, 3]) @ T[:3, :3]
    z = xp.maximum(cam[..., 2], 1e-6)
    u = K[0, 0] * cam[..., 0] / z + K[0, 2]
    v = K[1, 1] * cam[..., 1] / z + K[1, 2]
    return xp.stack([u / width, v / height - 0.5, xp.zeros_like(u)], -1)


@dataclasses.dataclass(frozen=True)
class Camera2D:
    K: np.ndarray
    T_base_cam: np.ndarray
    width: int
    height: int

    def __call__(self, points):
        return image_coords(points, self.K, self.T_base_cam, self.width, self.height)


def default_camera(index: int = 0, width: int = 64, height: int = 36) -> Camera2D:
    from franka_scene import cameras as cam_lib

    c = cam_lib.make_cameras(width, height)[index]
    return Camera2D(np.asarray(c.K, np.float32), np.asarray(c.T_base_cam, np.float32), width, height)


# ---------------------------------------------------------------------------------------------- datasets
def make_2d_dataset(src: str, dst: str, mode: str, camera: Camera2D | None = None) -> str:
    """Rewrite a schema-v1 dataset for a 2D baseline (idempotent: an existing complete `dst` is kept).

    mode "object_flow_2d": keypoints -> image pseudo-points (visibility kept);
    mode "ee_path_2d": keypoints -> one track, the projected TCP position (visible everywhere)."""
    from coil_jax.data import dataset as ds

    if mode not in ("object_flow_2d", "ee_path_2d"):
        raise ValueError(f"mode: expected 'object_flow_2d' or 'ee_path_2d', got {mode!r}")
    camera = camera or default_camera()
    src_ds = ds.Dataset(src)
    meta = dict(src_ds.metadata) if hasattr(src_ds, "metadata") else ds.load_metadata(src)
    dims = dict(meta["dims"])
    if mode == "ee_path_2d":
        dims["M"] = 1
    new_meta = ds.make_metadata(dims, cameras=meta.get("cameras", {}),
                                config={"source": os.path.abspath(src), "baseline": mode,
                                        "source_config": meta.get("config", {})}, seed=int(meta.get("seed", 0)))
    shards = list(range(len(meta["shards"])))

    def make_shard(i):
        a = dict(src_ds.load_shard(i))
        if mode == "object_flow_2d":
            a["keypoints"] = camera(np.asarray(a["keypoints"], np.float32)).astype(np.float32)
        else:
            tcp = np.asarray(a["tcp_pose"], np.float32)[..., :3]
            a["keypoints"] = camera(tcp)[:, :, None].astype(np.float32)
            e, t = tcp.shape[:2]
            a["visibility"] = np.ones((e, t, 1, dims["C"]), bool)
            a["keypoint_slot"] = np.full((e, 1), -1, np.int32)
        return a, {"baseline": mode}

    ds.write_shards(dst, new_meta, len(shards), make_shard)
    return dst


# ---------------------------------------------------------------------------------------------- policies
@dataclasses.dataclass(frozen=True)
class Projected2DPolicy:
    """Wraps a LoadedPolicy trained on a 2D dataset: projects the spec and u before calling it."""

    params: object
    inner_infer: object
    camera: Camera2D
    mode: str

    def infer(self, params, obs, spec, keys):
        proj = lambda p: image_coords(p, self.camera.K, self.camera.T_base_cam, self.camera.width,
                                      self.camera.height)
        targets = proj(spec.targets)
        if self.mode == "ee_path_2d":
            tcp = proj(obs.proprio[:, 8:11])  # proprio = [joints 7, gripper 1, tcp pos 3, tcp r6 6]
            kp = jnp.broadcast_to(tcp[:, None], obs.keypoints.shape)
        else:
            kp = proj(obs.keypoints)
        return self.inner_infer(params, obs.replace(keypoints=kp), spec.replace(targets=targets), keys)

    def __call__(self, obs, spec, keys):
        return self.infer(self.params, obs, spec, keys)


def wrap_2d(loaded, mode: str, camera: Camera2D | None = None) -> Projected2DPolicy:
    return Projected2DPolicy(params=loaded.params, inner_infer=loaded.infer, camera=camera or default_camera(),
                             mode=mode)


def ee_path_specs(oracle: dict, specs: list[Spec]) -> list[Spec]:
    """Conditioning specs of the ee_path_2d baseline: the oracle's TCP path, resampled to each eval spec's H."""
    from coil_jax.spec import builders

    out = []
    for e, s in enumerate(specs):
        path = np.asarray(oracle["tcp"][e], np.float64)[:int(oracle["length"][e])]
        base = Spec(targets=path[:, None], workspace=None)
        out.append(builders.resample_steps(base, s.num_steps))
    return out


def _kabsch(p, q, w):
    """Weighted rigid fit q ~ R p + t. p, q [K, 3], w [K] -> R [3, 3], t [3]."""
    w = w / jnp.maximum(w.sum(), 1e-9)
    pc, qc = (w[:, None] * p).sum(0), (w[:, None] * q).sum(0)
    h = ((p - pc) * w[:, None]).T @ (q - qc)
    u, _, vt = jnp.linalg.svd(h)
    d = jnp.sign(jnp.linalg.det(vt.T @ u.T))
    r = vt.T @ jnp.diag(jnp.array([1.0, 1.0, 1.0]).at[2].set(d)) @ u.T
    return r, qc - r @ pc


class HeuristicFlowPolicy:
    """General-Flow-style path follower (module docstring). Called as (obs, spec, keys, t, extra)."""

    takes_step = True

    def __init__(self, horizon: int = 8):
        self.horizon = horizon

    def heuristic(self, obs, spec):
        def one(u, c, sm, km, proprio):
            moved = jnp.linalg.norm(c[-1] - c[0], axis=-1)  # padded steps repeat the last valid one
            w = (km & (moved > 0.01)).astype(jnp.float32)
            w = jnp.where(w.sum() > 0, w, km.astype(jnp.float32))
            cen_u = (w[:, None] * u).sum(0) / w.sum()
            cen_c = (w[None, :, None] * c).sum(1) / w.sum()  # [H, 3]
            d = jnp.where(sm, jnp.linalg.norm(cen_c - cen_u, axis=-1), jnp.inf)
            j = jnp.argmin(d)
            last = jnp.sum(sm) - 1
            nxt = jnp.minimum(j + 1, last)
            r, t = _kabsch(u, c[nxt], w)
            tcp = proprio[8:11]
            col0, col1 = proprio[11:14], proprio[14:17]
            new_pos = r @ tcp + t
            done = (j == last) & (d[j] < RELEASE_TOL)
            g = jnp.where(done, 0.0, 1.0)
            return jnp.concatenate([new_pos, r @ col0, r @ col1, g[None]])

        a = jax.vmap(one)(obs.keypoints, spec.targets, spec.step_mask, spec.keypoint_mask, obs.proprio)
        return jnp.repeat(a[:, None], self.horizon, axis=1)

    def __call__(self, obs, spec, keys, t, extra):
        grasp = extra["grasp_actions"]  # [E, Tg, 10]
        tg = grasp.shape[1]
        ts = t + jnp.arange(self.horizon)
        scripted = grasp[:, jnp.clip(ts, 0, tg - 1)]
        return jnp.where((ts < tg)[None, :, None], scripted, self.heuristic(obs, spec))


def grasp_extra(oracle: dict, task) -> dict:
    """extra for HeuristicFlowPolicy: the oracle's actions up to the end of its lift (its scripted grasp)."""
    from coil_jax.eval import oracle as oracle_lib

    t_lift = int(sum((oracle_lib.SWEEP_TIMES if task.name == "sweeping" else oracle_lib.PICK_TIMES)[:4]))
    return {"grasp_actions": jnp.asarray(oracle["actions"][:, :t_lift])}
