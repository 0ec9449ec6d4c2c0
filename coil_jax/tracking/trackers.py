"""2D point trackers: the protocol, a synthetic tracker for tests, and an adapter for real online trackers.

`PointTracker2D` (one instance per camera):
    init(image, queries)  image [H, W, 3] uint8 (or None for synthetic), queries [Q, 2] pixels (u = column,
                          v = row; OpenCV convention, see `coil_jax.tracking.fusion`).
    step(image) -> (points [Q, 2] pixels, confidence [Q] in [0, 1])   for the next frame, same query order.

Plugging in a real tracker (BootsTAP/TAPIR online, CoTracker online) with `OnlineTrackerAdapter`; nothing here
imports or downloads them. Write two functions around the model:
    init_fn(image, queries_uv [Q, 2]) -> state
    step_fn(state, image) -> (state, points_uv [Q, 2], confidence [Q])
  * TAPIR / BootsTAP online (tapnet's `online_model_init` / `online_model_predict`): queries are (t, y, x), so
    pass `np.stack([zeros, uv[:, 1], uv[:, 0]], -1)`; the model returns tracks (x, y), `occlusion` logits and
    `expected_dist` logits; use `tapir_confidence(occlusion, expected_dist)` (tapnet's own visibility rule:
    visible iff (1 - sigmoid(occ)) * (1 - sigmoid(dist)) > 0.5). Resize frames to the model's resolution and
    scale points back.
  * CoTracker online (`CoTrackerOnlinePredictor`): it processes windows of `step` frames; keep a frame buffer
    in the state, feed it every `step` frames and return the latest prediction between calls; queries are
    (t, x, y); confidence = visibility (times the confidence output in CoTracker3).
"""
from __future__ import annotations

from typing import Any, Callable, Protocol

import numpy as np

from coil_jax.tracking.fusion import inside_image, project


class PointTracker2D(Protocol):
    def init(self, image, queries: np.ndarray) -> None: ...

    def step(self, image) -> tuple[np.ndarray, np.ndarray]: ...


def tapir_confidence(occlusion_logits, expected_dist_logits) -> np.ndarray:
    """TAPIR/BootsTAP outputs -> confidence in [0, 1]: (1 - sigmoid(occlusion)) * (1 - sigmoid(expected_dist))."""
    occ = 1.0 / (1.0 + np.exp(-np.asarray(occlusion_logits, np.float64)))
    dist = 1.0 / (1.0 + np.exp(-np.asarray(expected_dist_logits, np.float64)))
    return (1.0 - occ) * (1.0 - dist)


class OnlineTrackerAdapter:
    """Wraps a functional online tracker (see the module docstring) as a `PointTracker2D`."""

    def __init__(self, init_fn: Callable[[Any, np.ndarray], Any],
                 step_fn: Callable[[Any, Any], tuple[Any, np.ndarray, np.ndarray]]):
        self.init_fn, self.step_fn = init_fn, step_fn
        self.state = None
        self.num_queries = None

    def init(self, image, queries):
        q = np.asarray(queries, np.float64)
        if q.ndim != 2 or q.shape[1] != 2:
            raise ValueError(f"queries: expected pixel queries of shape [Q, 2] (u, v), got {q.shape}")
        self.num_queries = len(q)
        self.state = self.init_fn(image, q)

    def step(self, image):
        if self.state is None:
            raise RuntimeError("OnlineTrackerAdapter.step called before init")
        self.state, pts, conf = self.step_fn(self.state, image)
        pts = np.asarray(pts, np.float64)
        conf = np.clip(np.asarray(conf, np.float64), 0.0, 1.0)
        if pts.shape != (self.num_queries, 2) or conf.shape != (self.num_queries,):
            raise ValueError(f"step_fn: expected points [{self.num_queries}, 2] and confidence [{self.num_queries}], "
                             f"got {pts.shape} and {conf.shape}")
        return pts, conf


class SyntheticTracker:
    """A stand-in for a learned tracker: projects ground-truth 3D points into its camera.

    source(t) -> (points [M, 3] base frame, occluded [M] bool) gives the true scene points at frame t (t = 0 at
    init, +1 per step); the caller decides occlusion (a schedule in tests, a depth test in a fake robot).
    init associates each pixel query with the nearest projected true point (within `assoc_px`; farther queries
    are lost: confidence 0 forever). step returns the projection plus Gaussian pixel noise; a query whose point
    is occluded, behind the camera or outside the image gets `occluded_confidence` and a drifting guess
    (noise `occluded_noise_px`), as real trackers do. The image argument is ignored.
    """

    def __init__(self, K, T_base_cam, image_size, source: Callable[[int], tuple[np.ndarray, np.ndarray]],
                 pixel_noise: float = 0.0, visible_confidence: float = 0.95, occluded_confidence: float = 0.05,
                 occluded_noise_px: float = 5.0, assoc_px: float = 3.0, seed: int = 0):
        self.K = np.asarray(K, np.float64)
        self.T = np.asarray(T_base_cam, np.float64)
        self.image_size = tuple(image_size)
        self.source = source
        self.pixel_noise = pixel_noise
        self.visible_confidence = visible_confidence
        self.occluded_confidence = occluded_confidence
        self.occluded_noise_px = occluded_noise_px
        self.assoc_px = assoc_px
        self.rng = np.random.default_rng(seed)
        self.t = 0
        self.assoc = None

    def init(self, image, queries):
        q = np.asarray(queries, np.float64).reshape(-1, 2)
        self.t = 0
        pts, _ = self.source(0)
        uv, _ = project(pts, self.K, self.T)
        d = np.linalg.norm(q[:, None] - uv[None], axis=-1)
        d = np.where(np.isfinite(d), d, np.inf)
        nearest = np.argmin(d, axis=1)
        self.assoc = np.where(d[np.arange(len(q)), nearest] <= self.assoc_px, nearest, -1)
        self.last_uv = q.copy()

    def step(self, image):
        if self.assoc is None:
            raise RuntimeError("SyntheticTracker.step called before init")
        self.t += 1
        pts, occluded = self.source(self.t)
        occluded = np.asarray(occluded, bool)
        q = len(self.assoc)
        lost = self.assoc < 0
        a = np.where(lost, 0, self.assoc)
        uv, z = project(pts[a], self.K, self.T)
        seen = ~lost & ~occluded[a] & (z > 0) & inside_image(uv, self.image_size)
        out = np.where(seen[:, None], uv + self.pixel_noise * self.rng.standard_normal((q, 2)),
                       self.last_uv + self.occluded_noise_px * self.rng.standard_normal((q, 2)))
        conf = np.where(seen, self.visible_confidence, np.where(lost, 0.0, self.occluded_confidence))
        self.last_uv = np.where(seen[:, None], out, self.last_uv)
        return out, conf
