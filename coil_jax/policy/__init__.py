"""COIL policy: model, rectified-flow loss and sampler, inference.

    from coil_jax.policy import COILPolicy, model_config, init_params, flow
"""
from coil_jax.policy import flow
from coil_jax.policy.config import model_config
from coil_jax.policy.model import COILPolicy, example_batch, init_params, param_count
from coil_jax.policy.types import Observation, PolicyParams, SpecBatch

__all__ = ["COILPolicy", "Observation", "PolicyParams", "SpecBatch", "example_batch", "flow", "init_params",
           "model_config", "param_count"]
