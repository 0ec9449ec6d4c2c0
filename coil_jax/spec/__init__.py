"""Task specifications (paper Sec. 3.1): the `Spec` type, builders, language planners and plotting.

`plot` is not imported here (it pulls in matplotlib); use `from coil_jax.spec.plot import plot_spec`.
"""
from coil_jax.spec.builders import (dense_spec_from_tracks, farthest_point_sampling, kabsch, resample_keypoints,
                                    resample_steps, sample_surface_keypoints, sparse_spec)
from coil_jax.spec.planner import PlannerObservation, Region, ScriptedPlanner, SpecPlanner, VLMPlanner
from coil_jax.spec.spec import (DEFAULT_WORKSPACE, MIN_SEPARATION, POINT_CLOUD_CROP, SCHEMA_VERSION, Spec, SpecError,
                                Workspace, stack_specs)

__all__ = [
    "DEFAULT_WORKSPACE", "MIN_SEPARATION", "POINT_CLOUD_CROP", "SCHEMA_VERSION", "PlannerObservation", "Region",
    "ScriptedPlanner", "Spec", "SpecError", "SpecPlanner", "VLMPlanner", "Workspace", "dense_spec_from_tracks",
    "farthest_point_sampling", "kabsch", "resample_keypoints", "resample_steps", "sample_surface_keypoints",
    "sparse_spec", "stack_specs",
]
