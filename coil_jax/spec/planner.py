"""Spec generators driven by language (the paper's "VLM + COIL" row).

A `SpecPlanner` is any callable `(observation: PlannerObservation, instruction: str) -> Spec`. Two ship here:

* `ScriptedPlanner`: a small grammar for the simulated tasks. It picks keypoints uniformly on the visible
  surface of the named object and moves them rigidly to a named region (lift, carry, place), or pushes them
  along the table, optionally keeping another object still.
* `VLMPlanner`: plugs in a vision-language model. Give it `query_fn(prompt: str, images: list[np.ndarray])
  -> str`, a function that sends the prompt and camera images to your VLM (an HTTP client, a local model)
  and returns its text answer. The planner writes a prompt listing the scene's objects with their
  base-frame bounding boxes and asks for JSON
      {"object": "<name>", "waypoints": [[x, y, z], ...], "keep_still": ["<name>", ...]}
  where waypoints are base-frame positions (m) of the object's centroid after the start. The answer is parsed
  (the first {...} block, so chatty answers work), names are checked against the scene, and the spec is built
  with `builders.sparse_spec` on keypoints sampled on that object. To change what the VLM returns (e.g. pixels
  to back-project, or per-keypoint targets), subclass and override `prompt` and `parse`.

Grammar of `ScriptedPlanner` (case-insensitive, "the" optional):
    (put|place|move|carry) <object> (in|into|on|onto|to) <region> [and keep <object> still]
    push <object> to <region> [and keep <object> still]
    lift <object> [by <metres>] [and keep <object> still]
<object> is a name in `observation.object_names`; <region> is a name in `observation.regions` or another
object's name (its bounding box: "on/onto" places on top, "in/into/to" on its floor).
"""
from __future__ import annotations

import dataclasses
import json
import re
from typing import Callable, Protocol

import numpy as np

from coil_jax.spec import builders
from coil_jax.spec.spec import DEFAULT_WORKSPACE, Spec, SpecError, Workspace


@dataclasses.dataclass(frozen=True)
class Region:
    """A target area in the base frame: `center` [3] (x, y of the spot; z of the surface to place on),
    `half_extent` [3] (for display and success checks)."""

    center: tuple[float, float, float]
    half_extent: tuple[float, float, float] = (0.05, 0.05, 0.0)


@dataclasses.dataclass
class PlannerObservation:
    """What a planner sees.

    points: [N, 3] point cloud, base frame; segmentation: [N] int object id per point (-1 background);
    object_names: {object id: name}; regions: {name: Region}; images: optional camera images for a VLM.
    """

    points: np.ndarray
    segmentation: np.ndarray
    object_names: dict[int, str]
    regions: dict[str, Region] = dataclasses.field(default_factory=dict)
    images: list = dataclasses.field(default_factory=list)
    points_mask: np.ndarray | None = None

    def object_id(self, name: str) -> int:
        key = name.strip().lower()
        for i, n in self.object_names.items():
            if n.lower() == key:
                return int(i)
        raise SpecError(f"instruction: unknown object {name!r}; scene has {sorted(self.object_names.values())}")

    def object_points(self, object_id: int) -> np.ndarray:
        sel = np.asarray(self.segmentation) == object_id
        if self.points_mask is not None:
            sel &= np.asarray(self.points_mask, bool)
        return np.asarray(self.points)[sel]


class SpecPlanner(Protocol):
    def __call__(self, observation: PlannerObservation, instruction: str) -> Spec: ...


def _keypoints_on(obs: PlannerObservation, object_id: int, k: int, rng, voxel: float) -> np.ndarray:
    idx = builders.sample_surface_keypoints(obs.points, obs.segmentation, object_id, k, rng=rng,
                                            points_mask=obs.points_mask, voxel=voxel)
    return np.asarray(obs.points, np.float64)[idx]


def _build(obs: PlannerObservation, moving_id: int, waypoints: np.ndarray, still_ids: list[int],
           k_moving: int, k_still: int, rng, voxel: float, num_steps, workspace, meta) -> Spec:
    """Keypoints on the moving object (then on each still object), moved rigidly along centroid waypoints."""
    kps, ids = [_keypoints_on(obs, moving_id, k_moving, rng, voxel)], [np.full(k_moving, moving_id)]
    for s in still_ids:
        kps.append(_keypoints_on(obs, s, k_still, rng, voxel))
        ids.append(np.full(k_still, s))
    kp = np.concatenate(kps)
    ids = np.concatenate(ids)
    names = tuple(f"{obs.object_names[int(o)]}_{i}" for i, o in enumerate(ids))
    # Waypoints are for the centroid of the *object's points*; shift to the keypoints' centroid.
    offset = kp[ids == moving_id].mean(0) - obs.object_points(moving_id).mean(0)
    return builders.sparse_spec(kp, waypoints + offset, num_steps=num_steps, moving=ids == moving_id,
                                object_ids=ids, names=names, workspace=workspace, meta=meta)


_PUT = re.compile(r"^(?:put|place|move|carry)\s+(?:the\s+)?(?P<obj>.+?)\s+(?P<prep>in|into|on|onto|to)\s+"
                  r"(?:the\s+)?(?P<region>.+?)$")
_PUSH = re.compile(r"^push\s+(?:the\s+)?(?P<obj>.+?)\s+to\s+(?:the\s+)?(?P<region>.+?)$")
_LIFT = re.compile(r"^lift\s+(?:the\s+)?(?P<obj>.+?)(?:\s+by\s+(?P<dz>[0-9.]+)\s*(?:m)?)?$")
_KEEP = re.compile(r"\s+(?:and|while)\s+keep(?:ing)?\s+(?:the\s+)?(?P<still>.+?)\s+still$")


@dataclasses.dataclass
class ScriptedPlanner:
    """Language -> Spec for the simulated tasks (grammar in the module docstring).

    Pick-and-place: start, lifted by `lift_height`, above the target, placed (H = 4, or `num_steps` by
    interpolation). The placed centroid height keeps the object's bottom `clearance` above the region surface.
    """

    num_keypoints: int = 8
    num_still_keypoints: int = 4
    lift_height: float = 0.12
    clearance: float = 0.005
    num_steps: int | None = None
    voxel: float = 0.005
    seed: int = 0
    workspace: Workspace | None = DEFAULT_WORKSPACE

    def _target_surface(self, obs: PlannerObservation, name: str, prep: str) -> np.ndarray:
        key = name.strip().lower()
        for rname, r in obs.regions.items():
            if rname.lower() == key:
                return np.asarray(r.center, np.float64)
        pts = obs.object_points(obs.object_id(name))
        if len(pts) == 0:
            raise SpecError(f"instruction: target object {name!r} has no visible points")
        lo, hi = pts.min(0), pts.max(0)
        z = hi[2] if prep in ("on", "onto") else lo[2] + 0.01
        return np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, z])

    def __call__(self, observation: PlannerObservation, instruction: str) -> Spec:
        text = " ".join(instruction.strip().lower().rstrip(".").split())
        rng = np.random.default_rng(self.seed)
        still = []
        m = _KEEP.search(text)
        if m:
            still = [observation.object_id(m["still"])]
            text = text[:m.start()]
        meta = {"instruction": instruction, "planner": "scripted"}
        if m := _LIFT.match(text):
            oid = observation.object_id(m["obj"])
            c = observation.object_points(oid).mean(0)
            dz = float(m["dz"]) if m["dz"] else self.lift_height
            wps = np.array([c + [0.0, 0.0, dz]])
        elif (m := _PUSH.match(text)) or (m := _PUT.match(text)):
            oid = observation.object_id(m["obj"])
            pts = observation.object_points(oid)
            c = pts.mean(0)
            surface = self._target_surface(observation, m["region"], m.groupdict().get("prep") or "to")
            if text.startswith("push"):
                wps = np.array([[surface[0], surface[1], c[2]]])  # slide on the table at the same height
            else:
                above_bottom = c[2] - pts[:, 2].min()
                place = np.array([surface[0], surface[1], surface[2] + self.clearance + above_bottom])
                carry_z = max(c[2], place[2]) + self.lift_height
                wps = np.array([[c[0], c[1], carry_z], [place[0], place[1], carry_z], place])
        else:
            raise SpecError(f"instruction: cannot parse {instruction!r}; see coil_jax.spec.planner for the grammar")
        return _build(observation, oid, wps, still, self.num_keypoints, self.num_still_keypoints, rng,
                      self.voxel, self.num_steps, self.workspace, meta)


@dataclasses.dataclass
class VLMPlanner:
    """Spec from a vision-language model's JSON answer (see the module docstring for the protocol)."""

    query_fn: Callable[[str, list], str]
    num_keypoints: int = 8
    num_still_keypoints: int = 4
    num_steps: int | None = None
    voxel: float = 0.005
    seed: int = 0
    workspace: Workspace | None = DEFAULT_WORKSPACE

    def prompt(self, obs: PlannerObservation, instruction: str) -> str:
        lines = ["You control a robot arm. Coordinates are in the robot base frame, metres: x forward, "
                 "y left, z up; the table top is z = 0.", "Objects (name: bbox min, bbox max):"]
        for oid, name in sorted(obs.object_names.items()):
            pts = obs.object_points(oid)
            if len(pts):
                lines.append(f"- {name}: {np.round(pts.min(0), 3).tolist()}, {np.round(pts.max(0), 3).tolist()}")
        for rname, r in obs.regions.items():
            lines.append(f"- region {rname}: center {list(r.center)}")
        lines.append(f"Task: {instruction}")
        lines.append('Answer with JSON only: {"object": <name to move>, "waypoints": [[x, y, z], ...] '
                     '(positions of that object\'s centroid after the start, in order), '
                     '"keep_still": [<names of objects that must not move>]}')
        return "\n".join(lines)

    def parse(self, obs: PlannerObservation, answer: str) -> tuple[int, np.ndarray, list[int]]:
        m = re.search(r"\{.*\}", answer, flags=re.S)
        if not m:
            raise SpecError(f"VLM answer: no JSON object found in {answer[:200]!r}")
        try:
            d = json.loads(m.group(0))
        except json.JSONDecodeError as e:
            raise SpecError(f"VLM answer: invalid JSON ({e}) in {m.group(0)[:200]!r}") from e
        if "object" not in d or "waypoints" not in d:
            raise SpecError(f"VLM answer: expected keys 'object' and 'waypoints', got {sorted(d)}")
        wps = np.asarray(d["waypoints"], np.float64)
        if wps.ndim != 2 or wps.shape[1] != 3 or len(wps) < 1:
            raise SpecError(f"VLM answer: waypoints must be [W >= 1, 3], got shape {wps.shape}")
        return obs.object_id(d["object"]), wps, [obs.object_id(n) for n in d.get("keep_still", [])]

    def __call__(self, observation: PlannerObservation, instruction: str) -> Spec:
        answer = self.query_fn(self.prompt(observation, instruction), list(observation.images))
        oid, wps, still = self.parse(observation, answer)
        meta = {"instruction": instruction, "planner": "vlm", "answer": answer}
        return _build(observation, oid, wps, still, self.num_keypoints, self.num_still_keypoints,
                      np.random.default_rng(self.seed), self.voxel, self.num_steps, self.workspace, meta)
