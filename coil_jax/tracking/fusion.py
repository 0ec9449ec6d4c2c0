"""Multi-view keypoint tracking: any 2D point tracker + per-camera depth -> 3D keypoints (paper App. "Point
Tracker Implementation Details").

Camera convention (OpenCV pinhole): camera frame x right, y down, z forward (optical axis). Intrinsics
`K [3, 3]` map camera points to pixels `(u, v) = (fx x/z + cx, fy y/z + cy)`, u = column, v = row, with pixel
centres at integer coordinates; a pixel (u, v) lies in an image of size (H, W) iff -0.5 <= u < W - 0.5 and
-0.5 <= v < H - 0.5 (its nearest pixel is (round(v), round(u))). Extrinsics `T_base_cam [4, 4]` map camera-frame
points to the robot base frame: p_base = T[:3, :3] p_cam + T[:3, 3]. Depth maps hold the z coordinate in the
camera frame (metres, not the ray length); 0, negative or non-finite values mean "no measurement".

The rule (`MultiViewTracker`):
  init: project each keypoint's start c_{0,k} into every camera; it is initialised on camera c iff the
        projection falls inside the image, in front of the camera, and |measured depth - projected depth|
        <= depth_threshold (otherwise that camera sees an occluder, or nothing, at that pixel).
  step: step each camera's 2D tracker; for each keypoint take, among the cameras it was initialised on, the one
        with the highest confidence (>= min_confidence, inside the image, valid depth at the tracked pixel) and
        back-project its 2D point with that camera's depth. If no camera qualifies, the keypoint is flagged not
        visible and its last fused position is held (the policy always needs a position).
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Sequence

import numpy as np

if TYPE_CHECKING:
    from coil_jax.tracking.trackers import PointTracker2D


# ---------------------------------------------------------------------------------------------- camera geometry
def _check_camera(K, T_base_cam):
    K = np.asarray(K, np.float64)
    T = np.asarray(T_base_cam, np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K: expected intrinsics of shape [3, 3], got {K.shape}")
    if T.shape != (4, 4):
        raise ValueError(f"T_base_cam: expected extrinsics of shape [4, 4], got {T.shape}")
    return K, T


def project(points, K, T_base_cam) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame points [N, 3] -> pixels uv [N, 2] (u = column, v = row) and camera depth z [N].

    Points behind the camera (z <= 0) get uv = NaN."""
    K, T = _check_camera(K, T_base_cam)
    p = np.asarray(points, np.float64).reshape(-1, 3)
    r, t = T[:3, :3], T[:3, 3]
    cam = (p - t) @ r  # R^T (p - t), row-vector form
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * cam[:, 0] / z + K[0, 1] * cam[:, 1] / z + K[0, 2],
                       K[1, 1] * cam[:, 1] / z + K[1, 2]], axis=-1)
    uv[z <= 0] = np.nan
    return uv, z


def backproject(uv, z, K, T_base_cam) -> np.ndarray:
    """Pixels uv [N, 2] with camera depth z [N] -> base-frame points [N, 3]."""
    K, T = _check_camera(K, T_base_cam)
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    z = np.asarray(z, np.float64).reshape(-1)
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    x = (uv[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    cam = np.stack([x * z, y * z, z], axis=-1)
    return cam @ T[:3, :3].T + T[:3, 3]


def inside_image(uv, image_size) -> np.ndarray:
    """uv [N, 2], image_size (H, W) -> bool [N] (NaN is outside)."""
    h, w = image_size
    uv = np.asarray(uv, np.float64)
    with np.errstate(invalid="ignore"):
        return (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)


def sample_depth(depth, uv, edge_threshold: float = 0.01) -> np.ndarray:
    """Depth [N] at sub-pixel uv [N, 2] of depth [H, W]; NaN where outside or not measured.

    Bilinear between the 4 surrounding pixel centres when all are measured and within `edge_threshold` (m) of
    each other (a smooth surface); otherwise the nearest pixel, so depth edges are never blended into points
    floating between foreground and background."""
    d = np.asarray(depth, np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth: expected shape [H, W], got {d.shape}")
    h, w = d.shape
    d = np.where(np.isfinite(d) & (d > 0), d, np.nan)
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    ok = inside_image(uv, d.shape)
    out = np.full(len(uv), np.nan)
    u, v = uv[ok, 0], uv[ok, 1]
    nearest = d[np.round(v).astype(int), np.round(u).astype(int)]
    c0 = np.clip(np.floor(u).astype(int), 0, w - 1)
    r0 = np.clip(np.floor(v).astype(int), 0, h - 1)
    c1, r1 = np.minimum(c0 + 1, w - 1), np.minimum(r0 + 1, h - 1)
    fu, fv = np.clip(u - c0, 0, 1), np.clip(v - r0, 0, 1)
    corners = np.stack([d[r0, c0], d[r0, c1], d[r1, c0], d[r1, c1]], -1)
    weights = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], -1)
    finite = np.isfinite(corners)
    spread = np.where(finite, corners, -np.inf).max(-1) - np.where(finite, corners, np.inf).min(-1)
    smooth = finite.all(-1) & (spread <= edge_threshold)
    bilinear = np.sum(np.where(finite, corners, 0.0) * weights, -1)
    out[ok] = np.where(smooth, bilinear, nearest)
    return out


def splat_depth(points, K, T_base_cam, image_size, radius_px: int = 1) -> np.ndarray:
    """Z-buffer rendering of a dense point set (e.g. sampled surfaces) into a depth map [H, W] (0 = empty).

    Each point covers a (2r+1)^2 pixel square; the nearest point wins. For synthetic cameras in tests and
    fake robots."""
    h, w = image_size
    uv, z = project(points, K, T_base_cam)
    front = z > 0
    uv, z = uv[front], z[front]
    depth = np.full(h * w, np.inf)
    base_c = np.round(uv[:, 0]).astype(int)
    base_r = np.round(uv[:, 1]).astype(int)
    for dr in range(-radius_px, radius_px + 1):
        for dc in range(-radius_px, radius_px + 1):
            r, c = base_r + dr, base_c + dc
            ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
            np.minimum.at(depth, r[ok] * w + c[ok], z[ok])
    depth[~np.isfinite(depth)] = 0.0
    return depth.reshape(h, w)


# ---------------------------------------------------------------------------------------------- views and results
@dataclasses.dataclass
class CameraView:
    """One camera's frame: image [H, W, 3] (what the 2D tracker sees; may be None for synthetic trackers),
    depth [H, W] (camera z, m), K [3, 3], T_base_cam [4, 4]."""

    image: np.ndarray | None
    depth: np.ndarray
    K: np.ndarray
    T_base_cam: np.ndarray

    @property
    def image_size(self) -> tuple[int, int]:
        return tuple(np.asarray(self.depth).shape[:2])


@dataclasses.dataclass
class FusedKeypoints:
    """points [K, 3] base frame; visible [K] bool; camera [K] int (-1: none); confidence [K];
    uv [K, 2] the chosen camera's 2D point (NaN where none)."""

    points: np.ndarray
    visible: np.ndarray
    camera: np.ndarray
    confidence: np.ndarray
    uv: np.ndarray


class MultiViewTracker:
    """Fuses one `PointTracker2D` per camera into 3D keypoint tracks (rule in the module docstring).

    trackers: one tracker per camera, same order as the views passed to `init`/`step`.
    depth_threshold: m, max |measured - projected| depth to initialise a keypoint on a camera.
    min_confidence: below this a camera's 2D point is not used.
    """

    def __init__(self, trackers: Sequence["PointTracker2D"], depth_threshold: float = 0.02,
                 min_confidence: float = 0.5):
        if len(trackers) < 1:
            raise ValueError("trackers: expected at least one tracker (one per camera)")
        self.trackers = list(trackers)
        self.depth_threshold = float(depth_threshold)
        self.min_confidence = float(min_confidence)
        self.init_mask = None  # [K, C] bool, set by init
        self.last = None

    def _check_views(self, views: Sequence[CameraView]):
        if len(views) != len(self.trackers):
            raise ValueError(f"views: expected {len(self.trackers)} camera views (one per tracker), got {len(views)}")

    def init(self, views: Sequence[CameraView], keypoints) -> FusedKeypoints:
        """keypoints [K, 3]: the spec's start c_0 (base frame). Returns the start as the first fused state;
        `self.init_mask [K, C]` records which cameras track which keypoint."""
        self._check_views(views)
        kp = np.asarray(keypoints, np.float64)
        if kp.ndim != 2 or kp.shape[1] != 3:
            raise ValueError(f"keypoints: expected shape [K, 3], got {kp.shape}")
        k, n_cam = len(kp), len(views)
        self.init_mask = np.zeros((k, n_cam), bool)
        self.query_index = []  # per camera: indices of the keypoints its tracker follows
        for c, (view, tracker) in enumerate(zip(views, self.trackers)):
            uv, z = project(kp, view.K, view.T_base_cam)
            measured = sample_depth(view.depth, uv)
            with np.errstate(invalid="ignore"):
                ok = inside_image(uv, view.image_size) & (z > 0) & (np.abs(measured - z) <= self.depth_threshold)
            self.init_mask[:, c] = ok
            idx = np.flatnonzero(ok)
            self.query_index.append(idx)
            if idx.size:
                tracker.init(view.image, uv[idx])
        seen = self.init_mask.any(1)
        first = np.where(seen, np.argmax(self.init_mask, axis=1), -1)
        self.last = FusedKeypoints(points=kp.copy(), visible=seen, camera=first,
                                   confidence=seen.astype(np.float64), uv=np.full((k, 2), np.nan))
        return self.last

    def step(self, views: Sequence[CameraView]) -> FusedKeypoints:
        if self.init_mask is None:
            raise RuntimeError("MultiViewTracker.step called before init")
        self._check_views(views)
        k, n_cam = self.init_mask.shape
        conf = np.full((k, n_cam), -np.inf)
        uvs = np.full((k, n_cam, 2), np.nan)
        depth = np.full((k, n_cam), np.nan)
        for c, (view, tracker) in enumerate(zip(views, self.trackers)):
            idx = self.query_index[c]
            if idx.size == 0:
                continue
            pts, cf = tracker.step(view.image)
            pts = np.asarray(pts, np.float64).reshape(-1, 2)
            cf = np.asarray(cf, np.float64).reshape(-1)
            if pts.shape[0] != idx.size or cf.shape[0] != idx.size:
                raise ValueError(f"tracker {c}: expected {idx.size} points [Q, 2] and confidences [Q], got "
                                 f"{pts.shape} and {cf.shape}")
            d = sample_depth(view.depth, pts)
            usable = np.isfinite(d) & (cf >= self.min_confidence)
            conf[idx, c] = np.where(usable, cf, -np.inf)
            uvs[idx, c] = pts
            depth[idx, c] = d
        best = np.argmax(conf, axis=1)
        rows = np.arange(k)
        visible = np.isfinite(conf[rows, best])
        points = self.last.points.copy()
        for c in range(n_cam):
            sel = visible & (best == c)
            if sel.any():
                points[sel] = backproject(uvs[sel, c], depth[sel, c], views[c].K, views[c].T_base_cam)
        self.last = FusedKeypoints(
            points=points, visible=visible, camera=np.where(visible, best, -1),
            confidence=np.where(visible, conf[rows, best], 0.0),
            uv=np.where(visible[:, None], uvs[rows, best], np.nan))
        return self.last
