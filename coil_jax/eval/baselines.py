"""Baselines in the same framework (same data, same policy architecture and trainer, same evaluation).

Paper Table 1 (Sec. 4.2, "Comparative Results" and "Task interface"):

  object_flow_2d   (Im2Flow2Act) the spec projected into one camera's image, depth dropped: every keypoint
                   (spec targets and tracked u) becomes the pseudo-point (u / W, v / H - 1/2, 0) of its pixel in
                   camera `camera` (`image_coords`); the policy is trained on a dataset whose keypoint tracks are
                   transformed the same way (`make_2d_dataset`).
  ee_path_2d       (RT-Trajectory: "conditioned on the motion of the end-effector in 2D and gripper actions")
                   the oracle's end-effector (TCP) path projected into the image, no object keypoints: the spec
                   is one "keypoint" following the projected TCP path, and u is the projected current TCP. Its
                   third coordinate carries the gripper (`GRIPPER_SCALE` x closure = 1 - opening / stroke, from
                   the measured opening), as RT-Trajectory's sketch marks where the gripper closes and opens.
                   Trained on the dataset's projected TCP paths (`make_2d_dataset`); at evaluation the spec is
                   the oracle's recorded path (`ee_path_specs`), resampled to the evaluation spec's H.
  heuristic_flow   (General Flow) no learning: after a scripted grasp (the oracle's own actions up to the end of
                   its lift: the paper aligns the gripper by hand), every chunk locates progress along the spec
                   as the spec step closest to the tracked keypoints of the grasped object, fits the rigid
                   transform (`kabsch`, with ICP-style outlier rejection) moving those keypoints onto the next
                   target step (the first >= 5 cm ahead), applies it to the TCP pose and sends that as the IK
                   target; it opens the gripper once the last step is reached within `RELEASE_TOL`
                   (`HeuristicFlowPolicy`). Only the dense setting applies (the paper's "--").

The learned policies are wrapped in `InterfacePolicy` (`.params`, `.infer`, like a LoadedPolicy): the
interface (COIL's 3D spec, the 2D object flow or the 2D end-effector path) is selected by an array in
`.params`, so every learned policy of one model config shares one compiled rollout program. The heuristic is
a `takes_step` policy reading `extra` (`heuristic_extra`).
"""
from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from coil_jax.spec.spec import Spec

BASELINES = ("object_flow_2d", "ee_path_2d", "heuristic_flow")
INTERFACES = ("coil", "object_flow_2d", "ee_path_2d")  # InterfacePolicy modes (index = params["mode"])
RELEASE_TOL = 0.02  # m
GRIPPER_STROKE = 0.085  # m, fully open (the scene's gripper)
GRIPPER_SCALE = 0.25  # pseudo-units of the ee_path_2d third coordinate for a fully closed gripper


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


def ee_pseudo_points(tcp_pos, opening, K, T_base_cam, width, height):
    """The ee_path_2d interface: TCP positions [..., 3] and gripper openings [...] (m) -> pseudo-points
    (u / W, v / H - 0.5, GRIPPER_SCALE * closure) [..., 3], closure = clip(1 - opening / stroke, 0, 1)."""
    xp = jnp if isinstance(tcp_pos, jax.Array) or isinstance(opening, jax.Array) else np
    p = image_coords(xp.asarray(tcp_pos), K, T_base_cam, width, height)
    closure = xp.clip(1.0 - xp.asarray(opening, p.dtype) / GRIPPER_STROKE, 0.0, 1.0)
    return xp.concatenate([p[..., :2], (GRIPPER_SCALE * closure)[..., None]], -1)


# ---------------------------------------------------------------------------------------------- datasets
def make_2d_dataset(src: str, dst: str, mode: str, camera: Camera2D | None = None) -> str:
    """Rewrite a dataset (coil_jax.data.dataset) for a 2D baseline (idempotent: a complete `dst` is kept).

    mode "object_flow_2d": keypoints -> image pseudo-points (visibility kept);
    mode "ee_path_2d": keypoints -> one track, the projected TCP position with the gripper closure
    (`ee_pseudo_points`; visible everywhere)."""
    from coil_jax.data import dataset as ds

    if mode not in ("object_flow_2d", "ee_path_2d"):
        raise ValueError(f"mode: expected 'object_flow_2d' or 'ee_path_2d', got {mode!r}")
    camera = camera or default_camera()
    src_ds = ds.Dataset(src)
    meta = dict(src_ds.metadata)
    dims = dict(meta["dims"])
    if mode == "ee_path_2d":
        dims["M"] = 1
    own = ("schema_version", "dims", "fields", "frames", "cameras", "config", "seed", "code_version", "shards")
    new_meta = ds.make_metadata(dims, cameras=meta.get("cameras", {}),
                                config={"source": os.path.abspath(src), "baseline": mode,
                                        "source_config": meta.get("config", {})}, seed=int(meta.get("seed", 0)),
                                extra={k: v for k, v in meta.items() if k not in own})  # assets, scene rows
    shards = list(range(len(meta["shards"])))

    def make_shard(i):
        a = dict(src_ds.load_shard(i))
        if mode == "object_flow_2d":
            a["keypoints"] = camera(np.asarray(a["keypoints"], np.float32)).astype(np.float32)
        else:
            tcp = np.asarray(a["tcp_pose"], np.float32)[..., :3]
            opening = np.asarray(a["gripper"], np.float32)[..., 0]
            a["keypoints"] = ee_pseudo_points(tcp, opening, camera.K, camera.T_base_cam, camera.width,
                                              camera.height)[:, :, None].astype(np.float32)
            e, t = tcp.shape[:2]
            a["visibility"] = np.ones((e, t, 1, dims["C"]), bool)
            a["keypoint_slot"] = np.zeros((e, 1), np.int32)  # no object: slot 0 by convention (unused)
        return a, {"baseline": mode}

    ds.write_shards(dst, new_meta, len(shards), make_shard)
    return dst


# ---------------------------------------------------------------------------------------------- policies
class InterfaceInfer:
    """infer(params, obs, spec, keys) of an `InterfacePolicy`: the task interface chosen by params["mode"]
    (an index into INTERFACES, an array: one traced program serves every mode), then the inner `InferFn`.

      coil            obs and spec unchanged (3D, base frame)
      object_flow_2d  spec targets and tracked u -> image pseudo-points (`image_coords`)
      ee_path_2d      the spec is already in the pseudo-space (`ee_path_specs`); u of every keypoint slot is
                      the current TCP + gripper (`ee_pseudo_points` of proprio)
    """

    def __init__(self, inner):
        self.inner = inner

    def __call__(self, params, obs, spec, keys):
        cam, mode = params["camera"], params["mode"]
        args = (cam["K"], cam["T_base_cam"], cam["width"], cam["height"])
        targets = jnp.where(mode == 1, image_coords(spec.targets, *args), spec.targets)
        # proprio = [joints 7, gripper opening 1, tcp pos 3, tcp r6 6] (raw)
        ee = ee_pseudo_points(obs.proprio[:, 8:11], obs.proprio[:, 7], *args)
        kp = jnp.where(mode == 0, obs.keypoints,
                       jnp.where(mode == 1, image_coords(obs.keypoints, *args), ee[:, None]))
        return self.inner(params["inner"], obs.replace(keypoints=kp), spec.replace(targets=targets), keys)


_INTERFACE_INFER: dict = {}


def interface_infer(inner) -> InterfaceInfer:
    """One InterfaceInfer per inner InferFn (so the rollout's compiled-program cache is shared)."""
    key = id(inner)
    if key not in _INTERFACE_INFER or _INTERFACE_INFER[key].inner is not inner:
        _INTERFACE_INFER[key] = InterfaceInfer(inner)
    return _INTERFACE_INFER[key]


@dataclasses.dataclass(frozen=True)
class InterfacePolicy:
    """A LoadedPolicy behind one task interface (INTERFACES); `.params` / `.infer` like a LoadedPolicy."""

    params: dict
    infer: InterfaceInfer
    mode: str
    model_config: Any = None  # the inner policy's (spec size limits: Evaluator.run_policy checks them)

    def __call__(self, obs, spec, keys):
        return self.infer(self.params, obs, spec, keys)


def wrap_interface(loaded, mode: str, camera: Camera2D | None = None) -> InterfacePolicy:
    """loaded: a LoadedPolicy (trained on the dataset of its interface: `make_2d_dataset` for the 2D ones)."""
    if mode not in INTERFACES:
        raise ValueError(f"mode: expected one of {INTERFACES}, got {mode!r}")
    camera = camera or default_camera()
    params = {"inner": loaded.params, "mode": jnp.asarray(INTERFACES.index(mode), jnp.int32),
              "camera": {"K": jnp.asarray(camera.K, jnp.float32),
                         "T_base_cam": jnp.asarray(camera.T_base_cam, jnp.float32),
                         "width": jnp.asarray(camera.width, jnp.float32),
                         "height": jnp.asarray(camera.height, jnp.float32)}}
    return InterfacePolicy(params=params, infer=interface_infer(loaded.infer), mode=mode,
                           model_config=getattr(loaded, "model_config", None))


def wrap_2d(loaded, mode: str, camera: Camera2D | None = None) -> InterfacePolicy:
    """A 2D baseline ("object_flow_2d" or "ee_path_2d") around its LoadedPolicy."""
    if mode not in ("object_flow_2d", "ee_path_2d"):
        raise ValueError(f"mode: expected 'object_flow_2d' or 'ee_path_2d', got {mode!r}")
    return wrap_interface(loaded, mode, camera)


def ee_path_specs(oracle: dict, specs: list[Spec], camera: Camera2D | None = None) -> list[Spec]:
    """Conditioning specs of the ee_path_2d baseline: the oracle's recorded TCP path and gripper opening in
    the pseudo-space of `ee_pseudo_points`, arc-length resampled to each evaluation spec's H."""
    from coil_jax.spec import builders

    camera = camera or default_camera()
    out = []
    for e, s in enumerate(specs):
        n = int(oracle["length"][e])
        path = ee_pseudo_points(np.asarray(oracle["tcp"][e], np.float64)[:n],
                                np.asarray(oracle["gripper"][e], np.float64)[:n], camera.K, camera.T_base_cam,
                                camera.width, camera.height)
        base = Spec(targets=path[:, None], workspace=None)
        out.append(builders.resample_steps(base, s.num_steps))
    return out


def kabsch(p, q, w):
    """Weighted least-squares rigid fit q ~ R p + t (no reflection). p, q [K, 3], w [K] >= 0 -> R [3, 3], t [3].

    numpy or jax arrays. Minimises sum_k w_k ||R p_k + t - q_k||^2: centroids pc, qc; H = sum w (p - pc)(q - qc)^T
    = U S V^T; R = V diag(1, 1, det(V U^T)) U^T; t = qc - R pc."""
    xp = jnp if any(isinstance(x, jax.Array) for x in (p, q, w)) else np
    w = w / xp.maximum(w.sum(), 1e-9)
    pc, qc = (w[:, None] * p).sum(0), (w[:, None] * q).sum(0)
    h = ((p - pc) * w[:, None]).T @ (q - qc)
    u, _, vt = xp.linalg.svd(h)
    d = xp.sign(xp.linalg.det(vt.T @ u.T))
    d = xp.where(d == 0, 1.0, d)
    r = vt.T @ xp.diag(xp.stack([xp.ones_like(d), xp.ones_like(d), d])) @ u.T
    return r, qc - r @ pc


def _trimmed(d, w, keep: float):
    """Mean of the `keep` fraction of smallest d[..., K] over the entries with w > 0 (outlier-robust)."""
    n = jnp.maximum(jnp.ceil(keep * jnp.sum(w > 0)), 1.0)
    srt = jnp.sort(jnp.where(w > 0, d, jnp.inf), axis=-1)
    take = jnp.arange(d.shape[-1]) < n
    return jnp.sum(jnp.where(take, srt, 0.0), -1) / n


def robust_kabsch(p, q, w, keep: float = 0.5, tol: float = 0.01):
    """`kabsch`, refitted on the inliers of a first fit: the `keep` fraction with the smallest residuals,
    plus every keypoint within `tol` (m). ICP-style rejection of bad correspondences: a tracked keypoint
    that is lost (held at its start by the tracker) or far off while occluded."""
    r, t = kabsch(p, q, w)
    res = jnp.linalg.norm(p @ r.T + t - q, axis=-1)
    srt = jnp.sort(jnp.where(w > 0, res, jnp.inf))
    n = jnp.maximum(jnp.ceil(keep * jnp.sum(w > 0)), 1.0).astype(jnp.int32)
    inlier = (w > 0) & ((res <= srt[n - 1]) | (res < tol))
    return kabsch(p, q, w * inlier)


class HeuristicFlowPolicy:
    """General-Flow-style path follower (module docstring). Called as (obs, spec, keys, t, extra) with
    extra = `heuristic_extra(...)`: grasp_actions [E, Tg, 10] (the scripted grasp, replayed for t < Tg) and
    fit_mask [E, K] (the spec keypoints on the grasped object; all-False falls back to the moving ones).

    Each chunk (after the grasp), on the fitted keypoints u (tracked) and the spec c [H, K, 3]:
      progress  j = argmin_i D_i, D_i = the mean distance ||u_k - c_ik|| over the best `keep` half of the
                keypoints (robust to lost / badly tracked ones): the closest spec step;
      target    the first step after j at least `lookahead` from u (pure pursuit; a dense spec's steps are
                ~2 cm apart, less than a chunk's motion at the oracle's pace), else the last step;
      motion    (R, t) = `robust_kabsch`(u -> c_target); the TCP pose target is (R tcp + t, R R_tcp), sent to
                the IK controller for the whole chunk; the gripper stays closed until j is the last step and
                D_j < RELEASE_TOL, then opens.
    """

    takes_step = True

    def __init__(self, horizon: int = 8, lookahead: float = 0.05, keep: float = 0.5):
        self.horizon = horizon
        self.lookahead = lookahead
        self.keep = keep

    def heuristic(self, obs, spec, fit_mask=None):
        if fit_mask is None:
            fit_mask = jnp.zeros(spec.keypoint_mask.shape, bool)

        def one(u, c, sm, km, fm, proprio):
            moved = jnp.linalg.norm(c[-1] - c[0], axis=-1)  # padded steps repeat the last valid one
            moving = km & (moved > 0.01)
            w = jnp.where((km & fm).any(), km & fm, jnp.where(moving.any(), moving, km)).astype(jnp.float32)
            dist = _trimmed(jnp.linalg.norm(c - u[None], axis=-1), w[None], self.keep)  # [H]
            steps = jnp.arange(c.shape[0])
            dist = jnp.where(sm, dist, jnp.inf)
            j = jnp.argmin(dist)
            last = jnp.sum(sm) - 1
            ahead = (steps > j) & sm & (dist >= self.lookahead)
            nxt = jnp.where(ahead.any(), jnp.argmax(ahead), last)
            r, t = robust_kabsch(u, c[nxt], w, self.keep)
            tcp = proprio[8:11]
            col0, col1 = proprio[11:14], proprio[14:17]
            new_pos = r @ tcp + t
            done = (j == last) & (dist[j] < RELEASE_TOL)
            g = jnp.where(done, 0.0, 1.0)
            return jnp.concatenate([new_pos, r @ col0, r @ col1, g[None]])

        a = jax.vmap(one)(obs.keypoints, spec.targets, spec.step_mask, spec.keypoint_mask, fit_mask, obs.proprio)
        return jnp.repeat(a[:, None], self.horizon, axis=1)

    def __call__(self, obs, spec, keys, t, extra):
        grasp = extra["grasp_actions"]  # [E, Tg, 10]
        tg = grasp.shape[1]
        ts = t + jnp.arange(self.horizon)
        scripted = grasp[:, jnp.clip(ts, 0, tg - 1)]
        follow = self.heuristic(obs, spec, extra.get("fit_mask"))
        return jnp.where((ts < tg)[None, :, None], scripted, follow)


def grasped_slot(task) -> int:
    """The slot the oracle grasps (coil_jax.eval.oracle.initial_plan): the tool when sweeping, else the object."""
    return task.tool if task.goal == "sweep" else task.obj


def grasp_extra(oracle: dict, task) -> dict:
    """The oracle's actions up to the end of its lift (its scripted grasp): {"grasp_actions": [E, Tg, 10]}."""
    from coil_jax.eval import oracle as oracle_lib

    t_lift = int(sum((oracle_lib.SWEEP_TIMES if task.goal == "sweep" else oracle_lib.PICK_TIMES)[:4]))
    return {"grasp_actions": jnp.asarray(oracle["actions"][:, :t_lift])}


def heuristic_extra(oracle: dict, specs: list[Spec], task) -> dict:
    """extra of HeuristicFlowPolicy: the scripted grasp and which spec keypoints lie on the grasped object."""
    from coil_jax.eval import specs as specs_lib

    fit = np.zeros((len(specs), specs_lib.K_BUCKET), bool)
    slot = grasped_slot(task)
    for e, s in enumerate(specs):
        if s.object_ids is not None:
            fit[e, :s.num_keypoints] = np.asarray(s.object_ids) == slot
    return {**grasp_extra(oracle, task), "fit_mask": jnp.asarray(fit)}
