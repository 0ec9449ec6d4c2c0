"""Ways to make a `Spec`: sparse (user interface), dense (demonstration tracks), resampling, keypoint sampling.

All inputs and outputs are in the robot base frame, metres.
"""
from __future__ import annotations

import numpy as np

from coil_jax.spec.spec import DEFAULT_WORKSPACE, MIN_SEPARATION, Spec, SpecError, Workspace


# ---------------------------------------------------------------------------------------------- geometry helpers
def _as_points(x, name: str, n: int | None = None) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or (n is not None and a.shape[0] != n):
        want = f"[{n if n is not None else 'N'}, 3]"
        raise SpecError(f"{name}: expected shape {want}, got {a.shape}")
    if not np.isfinite(a).all():
        raise SpecError(f"{name}: contains non-finite values")
    return a


def _rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    """Rodrigues. rv [3] -> R [3, 3]."""
    theta = np.linalg.norm(rv)
    if theta < 1e-12:
        return np.eye(3)
    k = rv / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


def _matrix_to_rotvec(r: np.ndarray) -> np.ndarray:
    """R [3, 3] -> rotation vector [3] (angle in [0, pi])."""
    cos = np.clip((np.trace(r) - 1) / 2, -1.0, 1.0)
    theta = np.arccos(cos)
    if theta < 1e-9:
        return np.zeros(3)
    if np.pi - theta < 1e-6:
        # Near pi the antisymmetric part vanishes; take the axis from the symmetric part.
        m = (r + np.eye(3)) / 2
        axis = m[np.argmax(np.diag(m))]
        return theta * axis / np.linalg.norm(axis)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * np.sin(theta))
    return theta * w


def kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Best rigid transform with dst ~= R @ src + t. src, dst [N, 3] -> R [3, 3], t [3].

    With N = 1 it is a pure translation; with collinear points the rotation about that line is the
    minimal one (SVD picks it)."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    cs, cd = src.mean(0), dst.mean(0)
    if len(src) == 1:
        return np.eye(3), cd - cs
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cd - r @ cs


# ---------------------------------------------------------------------------------------------- sparse
def sparse_spec(keypoints, waypoints, rotations=None, num_steps: int | None = None, moving=None,
                object_ids=None, names=None, workspace: Workspace | None = DEFAULT_WORKSPACE,
                meta: dict | None = None) -> Spec:
    """A spec from keypoints picked on a point cloud plus a few target waypoints (as from a UI).

    keypoints: [K, 3] initial positions (step 0 of the spec).
    waypoints: either [W, 3] targets for the *centroid* of the moving keypoints, applied rigidly (all moving
        keypoints translate, and rotate about the centroid by `rotations`), or [W, K, 3] explicit per-keypoint
        targets.
    rotations: optional, with [W, 3] waypoints: [W, 3] rotation vectors (rad) or [W, 3, 3] matrices, the
        object's orientation change at each waypoint relative to the start (about the start centroid).
    num_steps: None -> H = W + 1 (start + waypoints, rigid). An int -> interpolate the waypoint path to that
        many steps (positions linearly, rotations along the geodesic, spaced by arc length of the centroid).
    moving: optional [K] bool; keypoints with False stay at their start (a "keep still" constraint, e.g. on a
        second object). Default: all move.
    Returns Spec with targets [H, K, 3].
    """
    kp = _as_points(keypoints, "keypoints")
    k = len(kp)
    wp = np.asarray(waypoints, np.float64)
    if wp.ndim == 3:
        if wp.shape[1:] != (k, 3):
            raise SpecError(f"waypoints: expected [W, {k}, 3] per-keypoint targets, got {wp.shape}")
        if rotations is not None:
            raise SpecError("rotations: only valid with centroid waypoints [W, 3]")
        targets = np.concatenate([kp[None], wp], 0)
    else:
        wp = _as_points(wp, "waypoints")
        move = np.ones(k, bool) if moving is None else np.asarray(moving, bool)
        if move.shape != (k,):
            raise SpecError(f"moving: expected shape [{k}], got {move.shape}")
        if not move.any():
            raise SpecError("moving: at least one keypoint must move")
        w = len(wp)
        if rotations is None:
            rots = np.tile(np.eye(3), (w, 1, 1))
        else:
            rots = np.asarray(rotations, np.float64)
            if rots.shape == (w, 3):
                rots = np.stack([_rotvec_to_matrix(r) for r in rots])
            elif rots.shape != (w, 3, 3):
                raise SpecError(f"rotations: expected [{w}, 3] rotation vectors or [{w}, 3, 3], got {rots.shape}")
        center = kp[move].mean(0)
        rel = kp - center
        rots = np.concatenate([np.eye(3)[None], rots], 0)  # step 0: identity
        path = np.concatenate([center[None], wp], 0)  # [W+1, 3] centroid targets
        if num_steps is not None:
            if num_steps < 2:
                raise SpecError(f"num_steps: expected >= 2, got {num_steps}")
            s = _arc_param(path[:, None, :])
            u = np.linspace(0.0, 1.0, num_steps)
            idx = np.clip(np.searchsorted(s, u, side="right") - 1, 0, len(s) - 2)
            frac = np.where(s[idx + 1] > s[idx], (u - s[idx]) / np.maximum(s[idx + 1] - s[idx], 1e-12), 0.0)
            new_path, new_rots = [], []
            for i, f in zip(idx, frac):
                new_path.append((1 - f) * path[i] + f * path[i + 1])
                # Geodesic between consecutive orientations: R_i exp(f log(R_i^T R_{i+1})).
                delta = _matrix_to_rotvec(rots[i].T @ rots[i + 1])
                new_rots.append(rots[i] @ _rotvec_to_matrix(f * delta))
            path, rots = np.stack(new_path), np.stack(new_rots)
        moved = path[:, None, :] + np.einsum("hij,kj->hki", rots, rel)
        targets = np.where(move[None, :, None], moved, kp[None])
    return Spec(targets=targets, object_ids=object_ids, names=names, workspace=workspace,
                meta=dict(meta or {}, source="sparse"))


# ---------------------------------------------------------------------------------------------- dense
def dense_spec_from_tracks(tracks, visibility=None, num_steps: int | None = None, object_ids=None, names=None,
                           workspace: Workspace | None = DEFAULT_WORKSPACE, meta: dict | None = None) -> Spec:
    """A dense spec from 3D keypoint tracks of a demonstration.

    tracks: [T, K, 3] positions over the demonstration's frames.
    visibility: optional [T, K] bool; frames where a keypoint was not seen are filled by linear interpolation
        in time between its visible frames (held constant before the first / after the last). A keypoint seen
        in no frame is an error.
    num_steps: None keeps all T frames; an int resamples by arc length (`resample_steps`).
    """
    tr = np.asarray(tracks, np.float64)
    if tr.ndim != 3 or tr.shape[-1] != 3:
        raise SpecError(f"tracks: expected shape [T, K, 3], got {tr.shape}")
    t_len, k, _ = tr.shape
    if visibility is not None:
        vis = np.asarray(visibility, bool)
        if vis.shape != (t_len, k):
            raise SpecError(f"visibility: expected shape [{t_len}, {k}], got {vis.shape}")
        vis = vis & np.isfinite(tr).all(-1)
        tr = tr.copy()
        frames = np.arange(t_len)
        for j in range(k):
            seen = np.flatnonzero(vis[:, j])
            if seen.size == 0:
                raise SpecError(f"visibility: keypoint {j} is visible in no frame of the demonstration")
            for a in range(3):
                tr[:, j, a] = np.interp(frames, seen, tr[seen, j, a])
    spec = Spec(targets=tr, object_ids=object_ids, names=names, workspace=workspace,
                meta=dict(meta or {}, source="dense"))
    return spec if num_steps is None else resample_steps(spec, num_steps)


# ---------------------------------------------------------------------------------------------- resampling
def _arc_param(targets: np.ndarray) -> np.ndarray:
    """targets [H, K, 3] -> s [H] in [0, 1]: cumulative mean keypoint displacement, normalised.

    A spec that does not move at all gets the uniform parameter j / (H-1)."""
    step = np.linalg.norm(np.diff(targets, axis=0), axis=-1).mean(-1)  # [H-1]
    s = np.concatenate([[0.0], np.cumsum(step)])
    if s[-1] <= 1e-12:
        return np.linspace(0.0, 1.0, len(targets))
    return s / s[-1]


def resample_steps(spec: Spec, num_steps: int) -> Spec:
    """Arc-length resampling of the step axis to `num_steps` steps; start and goal are kept exactly.

    The parameter is the cumulative mean displacement over keypoints, so dense demonstration frames where
    nothing moves collapse and the output steps are evenly spaced in space. Intermediate targets are linear
    interpolations between the two bracketing input steps."""
    if num_steps < 2:
        raise SpecError(f"num_steps: expected >= 2 (start and goal), got {num_steps}")
    t = spec.targets.astype(np.float64)
    s = _arc_param(t)
    u = np.linspace(0.0, 1.0, num_steps)
    out = np.empty((num_steps,) + t.shape[1:])
    for i, ui in enumerate(u):
        j = int(np.clip(np.searchsorted(s, ui, side="right") - 1, 0, len(s) - 2))
        span = s[j + 1] - s[j]
        f = 0.0 if span <= 0 else (ui - s[j]) / span
        out[i] = (1 - f) * t[j] + f * t[j + 1]
    out[0], out[-1] = t[0], t[-1]
    return spec.replace(targets=out.astype(spec.targets.dtype))


def farthest_point_sampling(points, k: int, start: int | None = None) -> np.ndarray:
    """Indices [k] of a farthest-point subset of points [N, 3]. start: first index (default: the point
    farthest from the centroid, which makes the result deterministic)."""
    p = np.asarray(points, np.float64)
    n = len(p)
    if not 1 <= k <= n:
        raise SpecError(f"k: expected 1 <= k <= {n} points, got {k}")
    first = int(np.argmax(np.linalg.norm(p - p.mean(0), axis=1))) if start is None else int(start)
    idx = [first]
    dist = np.linalg.norm(p - p[first], axis=1)
    for _ in range(k - 1):
        nxt = int(np.argmax(dist))
        idx.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(p - p[nxt], axis=1))
    return np.asarray(idx)


def _allocate(counts: np.ndarray, k: int) -> np.ndarray:
    """Split k keypoints over groups proportionally to counts, at least one each (largest remainder)."""
    g = len(counts)
    if k < g:
        raise SpecError(f"k: need at least one keypoint per object ({g} objects), got k={k}")
    share = counts / counts.sum() * (k - g)
    alloc = np.floor(share).astype(int) + 1
    rem = k - alloc.sum()
    alloc[np.argsort(-(share - np.floor(share)))[:rem]] += 1
    return alloc


def resample_keypoints(spec: Spec, num_keypoints: int, surface_points=None, surface_object_ids=None) -> Spec:
    """Change K.

    Down (num_keypoints <= K): farthest-point subset of the initial positions, per object, each object keeping
    at least one keypoint and a share proportional to its keypoint count; order by object is kept.
    Up (num_keypoints > K): new keypoints are drawn (farthest point) from `surface_points` [P, 3] (the
    object's surface at the spec's start, e.g. the segmented point cloud), and their targets follow each
    object's rigid motion, fitted per step by Kabsch on that object's existing keypoints.
    `surface_object_ids` [P] says which object each surface point lies on (needed with object_ids).
    """
    k = spec.num_keypoints
    c = spec.targets.astype(np.float64)
    ids = spec.object_ids if spec.object_ids is not None else np.zeros(k, np.int64)
    objects = list(dict.fromkeys(ids.tolist()))  # first-appearance order (contiguous by validation)
    if num_keypoints < 1:
        raise SpecError(f"num_keypoints: expected >= 1, got {num_keypoints}")
    if num_keypoints <= k:
        counts = np.array([(ids == o).sum() for o in objects], float)
        alloc = _allocate(counts, num_keypoints) if num_keypoints >= len(objects) else None
        if alloc is None:  # fewer keypoints than objects: plain FPS over all
            keep = np.sort(farthest_point_sampling(c[0], num_keypoints))
        else:
            keep = []
            for o, a in zip(objects, alloc):
                members = np.flatnonzero(ids == o)
                keep.extend(np.sort(members[farthest_point_sampling(c[0, members], int(a))]).tolist())
            keep = np.asarray(keep)
        return spec.replace(targets=spec.targets[:, keep],
                            object_ids=None if spec.object_ids is None else spec.object_ids[keep],
                            names=None if spec.names is None else tuple(spec.names[i] for i in keep))
    if surface_points is None:
        raise SpecError(f"surface_points: needed to add keypoints (K={k} -> {num_keypoints})")
    sp = _as_points(surface_points, "surface_points")
    if spec.object_ids is not None and surface_object_ids is None:
        raise SpecError("surface_object_ids: needed with a multi-object spec (one id per surface point)")
    sids = np.zeros(len(sp), np.int64) if surface_object_ids is None else np.asarray(surface_object_ids)
    if sids.shape != (len(sp),):
        raise SpecError(f"surface_object_ids: expected shape [{len(sp)}], got {sids.shape}")
    counts = np.array([(ids == o).sum() for o in objects], float)
    alloc = _allocate(counts, num_keypoints)
    new_t, new_ids, new_names = [], [], []
    for o, a in zip(objects, alloc):
        members = np.flatnonzero(ids == o)
        extra = int(a) - len(members)
        cand = sp[sids == o]
        # Keep existing ones, then grow by farthest point from them over the object's surface.
        cand = cand[np.linalg.norm(cand[:, None] - c[0, members][None], axis=-1).min(1) > 2e-3]
        if extra > len(cand):
            raise SpecError(f"surface_points: object {o} has {len(cand)} new surface points, needs {extra}")
        chosen = []
        dist = np.linalg.norm(cand[:, None] - c[0, members][None], axis=-1).min(1)
        for _ in range(extra):
            j = int(np.argmax(dist))
            chosen.append(j)
            dist = np.minimum(dist, np.linalg.norm(cand - cand[j], axis=1))
        new0 = cand[chosen]  # [extra, 3]
        moved = []
        for h in range(spec.num_steps):
            r, t = kabsch(c[0, members], c[h, members])
            moved.append(new0 @ r.T + t)
        obj_t = np.concatenate([c[:, members], np.stack(moved)], axis=1)  # [H, a, 3]
        new_t.append(obj_t)
        new_ids.extend([o] * int(a))
        if spec.names is not None:
            new_names.extend([spec.names[i] for i in members] + [f"obj{o}_new{i}" for i in range(extra)])
    return spec.replace(targets=np.concatenate(new_t, axis=1).astype(spec.targets.dtype),
                        object_ids=None if spec.object_ids is None else np.asarray(new_ids),
                        names=None if spec.names is None else tuple(new_names))


# ---------------------------------------------------------------------------------------------- keypoint picking
def voxel_downsample_indices(points, voxel: float) -> np.ndarray:
    """Indices of one point per occupied voxel (the first), sorted. points [N, 3], voxel edge in m."""
    p = np.asarray(points, np.float64)
    keys = np.floor(p / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first)


def sample_surface_keypoints(points, segmentation, object_id: int, num_keypoints: int, rng=None,
                             points_mask=None, voxel: float = 0.005, method: str = "uniform") -> np.ndarray:
    """Keypoints uniformly on the visible surface of a segmented object (paper App. "keypoint selection").

    points: [N, 3] observed point cloud (base frame); segmentation: [N] int object id per point;
    points_mask: optional [N] valid points. A depth camera samples near surfaces more densely, so the object's
    points are first thinned to one per `voxel` (m), which makes the density uniform over the visible surface;
    then `method="uniform"` draws keypoints at random (rng: np.random.Generator or seed) and
    `method="fps"` takes a farthest-point (evenly spread, deterministic) subset.
    Returns indices [num_keypoints] into `points`.
    """
    p = _as_points(points, "points")
    seg = np.asarray(segmentation)
    if seg.shape != (len(p),):
        raise SpecError(f"segmentation: expected shape [{len(p)}], got {seg.shape}")
    sel = seg == object_id
    if points_mask is not None:
        sel &= np.asarray(points_mask, bool)
    cand = np.flatnonzero(sel)
    if cand.size == 0:
        raise SpecError(f"object_id: no visible points of object {object_id}")
    cand = cand[voxel_downsample_indices(p[cand], voxel)]
    if cand.size < num_keypoints:
        raise SpecError(f"num_keypoints: object {object_id} has {cand.size} surface voxels of {voxel} m, "
                        f"fewer than {num_keypoints}; lower voxel or num_keypoints")
    if method == "uniform":
        # Random order, greedily skipping points within 2 mm of one already taken: voxels that touch can hold
        # points closer than the spec's 1 mm duplicate limit.
        rng = np.random.default_rng(rng)
        taken = []
        for i in rng.permutation(cand):
            if all(np.linalg.norm(p[i] - p[j]) > 2 * MIN_SEPARATION for j in taken):
                taken.append(i)
                if len(taken) == num_keypoints:
                    return np.sort(np.asarray(taken))
        raise SpecError(f"num_keypoints: could not place {num_keypoints} separated keypoints on object {object_id}")
    if method == "fps":
        return cand[farthest_point_sampling(p[cand], num_keypoints)]
    raise SpecError(f"method: expected 'uniform' or 'fps', got {method!r}")
