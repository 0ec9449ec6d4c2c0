"""Multi-view keypoint tracking: 2D point trackers fused with per-camera depth (paper App. tracker details)."""
from coil_jax.tracking.fusion import (CameraView, FusedKeypoints, MultiViewTracker, backproject, inside_image,
                                      project, sample_depth, splat_depth)
from coil_jax.tracking.trackers import OnlineTrackerAdapter, PointTracker2D, SyntheticTracker, tapir_confidence

__all__ = [
    "CameraView", "FusedKeypoints", "MultiViewTracker", "OnlineTrackerAdapter", "PointTracker2D",
    "SyntheticTracker", "backproject", "inside_image", "project", "sample_depth", "splat_depth",
    "tapir_confidence",
]
