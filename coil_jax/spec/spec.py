"""The correspondence-oriented task specification `c` (paper Sec. 3.1).

A `Spec` holds `targets [H, K, 3]`: the target 3D position of each of K keypoints at H ordered steps, in the
robot base frame (`fr3_link0`, metres; x forward, z up). `targets[0]` are the keypoints' initial positions
(where the tracker is initialised), `targets[H-1]` the goal. The policy only asks that steps are reached in
order, not at fixed times.

Validation (run on construction, raises `SpecError` naming the field):
  * shape: H >= 2 steps, K >= 1 keypoints, last axis 3; all values finite;
  * workspace: every target inside the axis-aligned `workspace` box (base frame);
  * keypoint identity ("unordered or duplicate keypoints"): the order of *steps* cannot be checked (a spec that
    moves backwards is a legal spec), so we check what makes the keypoint axis well defined:
      - `names` (if given) are K non-empty, unique strings;
      - `object_ids` (if given) are K non-negative ints, and keypoints of one object are contiguous along K
        (sorted by first appearance), so per-object slices are well defined and a keypoint list that
        interleaves objects is reported as unordered;
      - duplicates: no two keypoints may start within `min_separation` (1 mm) of each other (they would be
        the same tracked point with possibly contradicting targets).

Files: JSON (human-editable, floats written with shortest round-trip repr, so float64 is lossless) and npz;
both carry `schema_version` and the array dtype, so `Spec.load(Spec.save(...))` is bit-exact.
"""
from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import numpy as np

SCHEMA_VERSION = 1
MIN_SEPARATION = 1e-3  # m: two keypoints starting closer than this are duplicates


class SpecError(ValueError):
    """A spec that violates the contract; the message names the field and what was expected."""


@dataclasses.dataclass(frozen=True)
class Workspace:
    """Axis-aligned box in the robot base frame, metres. Default: generous Franka FR3 reach on a table at z=0."""

    lo: tuple[float, float, float] = (-0.3, -0.9, -0.1)
    hi: tuple[float, float, float] = (1.1, 0.9, 1.1)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """points [..., 3] -> bool [...]."""
        p = np.asarray(points)
        return np.all((p >= np.asarray(self.lo)) & (p <= np.asarray(self.hi)), axis=-1)


DEFAULT_WORKSPACE = Workspace()
# The crop of the point clouds the policy is trained on (the collector's and the evaluator's default, and
# the deployment loop's): above the table top (z > 4 mm, so the table is dropped), within the arm's reach.
POINT_CLOUD_CROP = Workspace(lo=(0.1, -0.65, 0.004), hi=(1.0, 0.65, 0.7))


@dataclasses.dataclass(frozen=True, eq=False)
class Spec:
    """Task specification c in R^{H x K x 3}, base frame.

    targets: [H, K, 3] float (float32 or float64; kept as given).
    object_ids: optional [K] int, the object (scene slot / segment id) each keypoint lies on.
    names: optional tuple of K unique strings.
    workspace: box every target must lie in; `None` skips that check (e.g. for a spec in another frame).
    meta: free-form JSON-serialisable dict (instruction, source, ...), saved with the spec.
    """

    targets: np.ndarray
    object_ids: np.ndarray | None = None
    names: tuple[str, ...] | None = None
    workspace: Workspace | None = DEFAULT_WORKSPACE
    meta: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        targets = np.asarray(self.targets)
        if not np.issubdtype(targets.dtype, np.floating):
            targets = targets.astype(np.float64)
        object.__setattr__(self, "targets", targets)
        if self.object_ids is not None:
            ids = np.asarray(self.object_ids)
            if ids.size and not np.issubdtype(ids.dtype, np.integer):
                if not np.all(np.equal(np.mod(ids, 1), 0)):
                    raise SpecError(f"object_ids: expected integers, got {ids.dtype} values {ids}")
            object.__setattr__(self, "object_ids", ids.astype(np.int64))
        if self.names is not None:
            object.__setattr__(self, "names", tuple(self.names))
        self.validate()

    # ------------------------------------------------------------------ validation
    def validate(self) -> None:
        t = self.targets
        if t.ndim != 3 or t.shape[-1] != 3:
            raise SpecError(f"targets: expected shape [H, K, 3], got {t.shape}")
        h, k, _ = t.shape
        if h < 2:
            raise SpecError(f"targets: expected H >= 2 steps (start and goal), got H={h}")
        if k < 1:
            raise SpecError(f"targets: expected K >= 1 keypoints, got K={k}")
        bad = ~np.isfinite(t)
        if bad.any():
            step, kp, _ = np.argwhere(bad)[0]
            raise SpecError(f"targets: non-finite value at step {step}, keypoint {kp}: {t[step, kp]}")
        if self.workspace is not None:
            inside = self.workspace.contains(t)
            if not inside.all():
                step, kp = np.argwhere(~inside)[0]
                raise SpecError(
                    f"targets: step {step}, keypoint {kp} at {t[step, kp].tolist()} is outside the workspace "
                    f"lo={list(self.workspace.lo)} hi={list(self.workspace.hi)} (base frame, m)")
        if self.names is not None:
            if len(self.names) != k:
                raise SpecError(f"names: expected {k} names (one per keypoint), got {len(self.names)}")
            for i, n in enumerate(self.names):
                if not isinstance(n, str) or not n:
                    raise SpecError(f"names: entry {i} must be a non-empty string, got {n!r}")
            if len(set(self.names)) != k:
                dup = sorted({n for n in self.names if self.names.count(n) > 1})
                raise SpecError(f"names: keypoint names must be unique, duplicated: {dup}")
        if self.object_ids is not None:
            ids = self.object_ids
            if ids.shape != (k,):
                raise SpecError(f"object_ids: expected shape [{k}], got {ids.shape}")
            if (ids < 0).any():
                raise SpecError(f"object_ids: expected non-negative ids, got {ids.tolist()}")
            # Contiguous groups: an id that reappears after another id started is interleaved.
            seen, prev = set(), None
            for i, o in enumerate(ids.tolist()):
                if o != prev and o in seen:
                    raise SpecError(
                        f"object_ids: keypoints are unordered: object {o} reappears at keypoint {i} after other "
                        f"objects; group each object's keypoints contiguously (got {ids.tolist()})")
                seen.add(o)
                prev = o
        # Duplicates: pairwise distances of the initial positions.
        c0 = t[0].astype(np.float64)
        d = np.linalg.norm(c0[:, None] - c0[None], axis=-1)
        d[np.diag_indices(k)] = np.inf
        if (d < MIN_SEPARATION).any():
            i, j = np.argwhere(d < MIN_SEPARATION)[0]
            raise SpecError(
                f"targets: duplicate keypoints {i} and {j}: initial positions {d[i, j] * 1e3:.3f} mm apart "
                f"(minimum {MIN_SEPARATION * 1e3:.0f} mm)")

    # ------------------------------------------------------------------ views
    @property
    def num_steps(self) -> int:
        return int(self.targets.shape[0])

    @property
    def num_keypoints(self) -> int:
        return int(self.targets.shape[1])

    H = num_steps
    K = num_keypoints

    @property
    def initial(self) -> np.ndarray:
        """[K, 3] c_0, where the tracker is initialised."""
        return self.targets[0]

    @property
    def goal(self) -> np.ndarray:
        """[K, 3] c_{H-1}."""
        return self.targets[-1]

    def replace(self, **changes) -> "Spec":
        return dataclasses.replace(self, **changes)

    def __eq__(self, other) -> bool:
        if not isinstance(other, Spec):
            return NotImplemented
        same_ids = (self.object_ids is None) == (other.object_ids is None) and (
            self.object_ids is None or np.array_equal(self.object_ids, other.object_ids))
        return (self.targets.dtype == other.targets.dtype and np.array_equal(self.targets, other.targets)
                and same_ids and self.names == other.names and self.workspace == other.workspace
                and self.meta == other.meta)

    # ------------------------------------------------------------------ policy batch
    def to_batch(self, h_bucket: int | None = None, k_bucket: int | None = None):
        """Padded batch of one: targets [1, Hb, Kb, 3] float32, step_mask [1, Hb], keypoint_mask [1, Kb]."""
        return stack_specs([self], h_bucket, k_bucket)

    # ------------------------------------------------------------------ I/O
    def to_dict(self) -> dict[str, Any]:
        return {
            "schema_version": SCHEMA_VERSION,
            "frame": "robot_base",
            "units": "m",
            "dtype": self.targets.dtype.name,
            "shape": list(self.targets.shape),
            "targets": self.targets.astype(np.float64).tolist(),
            "object_ids": None if self.object_ids is None else self.object_ids.tolist(),
            "names": None if self.names is None else list(self.names),
            "workspace": None if self.workspace is None else {"lo": list(self.workspace.lo),
                                                              "hi": list(self.workspace.hi)},
            "meta": self.meta,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Spec":
        version = d.get("schema_version")
        if version != SCHEMA_VERSION:
            raise SpecError(f"schema_version: expected {SCHEMA_VERSION}, got {version!r}")
        targets = np.asarray(d["targets"], dtype=np.float64).astype(d.get("dtype", "float64"))
        if "shape" in d and list(targets.shape) != list(d["shape"]):
            raise SpecError(f"targets: file says shape {d['shape']}, data has {list(targets.shape)}")
        ws = d.get("workspace")
        return cls(
            targets=targets,
            object_ids=None if d.get("object_ids") is None else np.asarray(d["object_ids"], np.int64),
            names=None if d.get("names") is None else tuple(d["names"]),
            workspace=None if ws is None else Workspace(tuple(map(float, ws["lo"])), tuple(map(float, ws["hi"]))),
            meta=dict(d.get("meta") or {}),
        )

    def save(self, path: str | os.PathLike) -> str:
        """Write `.json` or `.npz` (by extension). Returns the path."""
        path = os.fspath(path)
        if path.endswith(".json"):
            with open(path, "w") as f:
                json.dump(self.to_dict(), f, indent=1)
        elif path.endswith(".npz"):
            d = self.to_dict()
            np.savez(
                path,
                targets=self.targets,
                object_ids=self.object_ids if self.object_ids is not None else np.zeros(0, np.int64),
                header=np.asarray(json.dumps({k: v for k, v in d.items() if k not in ("targets", "object_ids")}
                                             | {"has_object_ids": self.object_ids is not None})),
            )
        else:
            raise SpecError(f"path: expected a .json or .npz file name, got {path!r}")
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Spec":
        path = os.fspath(path)
        if path.endswith(".json"):
            with open(path) as f:
                return cls.from_dict(json.load(f))
        if path.endswith(".npz"):
            with np.load(path, allow_pickle=False) as z:
                header = json.loads(str(z["header"]))
                if header.get("schema_version") != SCHEMA_VERSION:
                    raise SpecError(
                        f"schema_version: expected {SCHEMA_VERSION}, got {header.get('schema_version')!r}")
                targets = z["targets"]
                ids = z["object_ids"] if header.pop("has_object_ids") else None
            ws = header.get("workspace")
            return cls(targets=targets, object_ids=ids,
                       names=None if header.get("names") is None else tuple(header["names"]),
                       workspace=None if ws is None else Workspace(tuple(ws["lo"]), tuple(ws["hi"])),
                       meta=dict(header.get("meta") or {}))
        raise SpecError(f"path: expected a .json or .npz file name, got {path!r}")


def stack_specs(specs: list[Spec], h_bucket: int | None = None, k_bucket: int | None = None):
    """Pad and stack specs into the policy's SpecBatch.

    Returns `coil_jax.policy.types.SpecBatch` if that module exists, else a dict with the same keys:
      targets [B, Hb, Kb, 3] float32, step_mask [B, Hb] bool, keypoint_mask [B, Kb] bool.
    Padded steps repeat the last valid step and padded keypoints are zero; both are masked. A spec longer
    than its bucket is an error (resample it with `builders.resample_steps` / `resample_keypoints`).
    """
    if not specs:
        raise SpecError("specs: expected at least one spec")
    hb = h_bucket if h_bucket is not None else max(s.num_steps for s in specs)
    kb = k_bucket if k_bucket is not None else max(s.num_keypoints for s in specs)
    b = len(specs)
    targets = np.zeros((b, hb, kb, 3), np.float32)
    step_mask = np.zeros((b, hb), bool)
    keypoint_mask = np.zeros((b, kb), bool)
    for i, s in enumerate(specs):
        h, k = s.num_steps, s.num_keypoints
        if h > hb:
            raise SpecError(f"h_bucket: spec {i} has H={h} steps > bucket {hb}; resample it first")
        if k > kb:
            raise SpecError(f"k_bucket: spec {i} has K={k} keypoints > bucket {kb}; resample it first")
        targets[i, :h, :k] = s.targets
        targets[i, h:, :k] = s.targets[-1]
        step_mask[i, :h] = True
        keypoint_mask[i, :k] = True
    fields = {"targets": targets, "step_mask": step_mask, "keypoint_mask": keypoint_mask}
    try:
        from coil_jax.policy.types import SpecBatch  # the policy's container, when present
    except ImportError:
        return fields
    return SpecBatch(**fields)
