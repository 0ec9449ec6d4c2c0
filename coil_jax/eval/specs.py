"""Evaluation specs at the paper's granularities, from an oracle's dense ground-truth keypoint tracks.

As in the paper's ablation environment: roll out a scripted oracle, track 3D keypoints, then subsample in
space (farthest-point subset of the keypoints, per object: `coil_jax.spec.builders.resample_keypoints`)
and time (arc-length resampling of the track: `resample_steps`).

Granularities (num_keypoints, num_steps); a (lo, hi) pair is drawn uniformly per episode (inclusive):
    sparse       5,  5      medium       8, 12      dense       32, 32       (ablation table, Table 2)
    sparse_real  3-5, 2-5   medium_real  8-12, 16   dense_real  32, 32       (real-robot table, Table 1)
"""
from __future__ import annotations

import numpy as np

from coil_jax.spec import builders
from coil_jax.spec.spec import MIN_SEPARATION, Spec, stack_specs

GRANULARITIES: dict[str, tuple] = {
    "sparse": (5, 5),
    "medium": (8, 12),
    "dense": (32, 32),
    "sparse_real": ((3, 5), (2, 5)),
    "medium_real": ((8, 12), 16),
    "dense_real": (32, 32),
}
ABLATION_GRANULARITIES = ("sparse", "medium", "dense")
H_BUCKET, K_BUCKET = 32, 32  # every granularity fits one compiled policy program


def _draw(v, rng) -> int:
    if isinstance(v, tuple):
        return int(rng.integers(v[0], v[1] + 1))
    return int(v)


def _granularity(name: str) -> tuple:
    if name not in GRANULARITIES:
        raise ValueError(f"granularity: expected one of {sorted(GRANULARITIES)}, got {name!r}")
    return GRANULARITIES[name]


def granularity_sizes(name: str, rng: np.random.Generator) -> tuple[int, int]:
    """(K, H) for one episode of granularity `name`."""
    k, h = _granularity(name)
    return _draw(k, rng), _draw(h, rng)


def max_sizes(name: str) -> tuple[int, int]:
    """(H, K): the most steps and keypoints a spec of granularity `name` can have."""
    k, h = _granularity(name)
    hi = lambda v: v[1] if isinstance(v, tuple) else v  # noqa: E731
    return int(hi(h)), int(hi(k))


def spec_from_tracks(tracks, object_ids, num_keypoints: int, num_steps: int, length: int | None = None,
                     meta: dict | None = None) -> Spec:
    """A Spec [num_steps, num_keypoints, 3] from dense tracks.

    tracks [T, M, 3] ground-truth keypoint positions (base frame) over an oracle episode; object_ids [M] the
    slot each keypoint lies on; length: valid frames (default T). Keypoints are grouped by object (the Spec's
    contiguity rule), near-duplicates (< 2 mm apart at t = 0) dropped, then subsampled per object by FPS
    (each object keeps at least one keypoint) and the time axis resampled by arc length. If fewer distinct
    keypoints than `num_keypoints` exist, all are kept.
    """
    tr = np.asarray(tracks, np.float64)
    ids = np.asarray(object_ids, np.int64)
    if tr.ndim != 3 or tr.shape[-1] != 3:
        raise ValueError(f"tracks: expected shape [T, M, 3], got {tr.shape}")
    if ids.shape != (tr.shape[1],):
        raise ValueError(f"object_ids: expected shape [{tr.shape[1]}], got {ids.shape}")
    if length is not None:
        tr = tr[:int(length)]
    order = np.argsort(ids, kind="stable")
    tr, ids = tr[:, order], ids[order]
    keep = []
    for i in range(tr.shape[1]):
        if all(np.linalg.norm(tr[0, i] - tr[0, j]) > 2 * MIN_SEPARATION for j in keep):
            keep.append(i)
    tr, ids = tr[:, keep], ids[keep]
    spec = Spec(targets=tr, object_ids=ids, workspace=None, meta=dict(meta or {}))
    if num_keypoints < spec.num_keypoints:
        spec = builders.resample_keypoints(spec, num_keypoints)
    return builders.resample_steps(spec, num_steps)


def make_specs(tracks, lengths, object_ids, granularity: str, seed: int = 0) -> list[Spec]:
    """One spec per episode. tracks [E, T, M, 3]; lengths [E]; object_ids [E, M]."""
    rng = np.random.default_rng(seed)
    out = []
    for e in range(len(tracks)):
        k, h = granularity_sizes(granularity, rng)
        out.append(spec_from_tracks(tracks[e], object_ids[e], k, h, int(lengths[e]),
                                    meta={"granularity": granularity, "episode": e}))
    return out


def batch_specs(specs: list[Spec]):
    """Stack into the policy's SpecBatch padded to the common buckets (targets [E, 32, 32, 3])."""
    return stack_specs(specs, H_BUCKET, K_BUCKET)
