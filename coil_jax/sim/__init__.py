"""Batched MJX environment over per-env randomised scenes (see env.py and batch_model.py)."""
from coil_jax.sim.config import default_config, reference_config
from coil_jax.sim.env import NU, Env, EnvState, Scene

__all__ = ["Env", "EnvState", "Scene", "NU", "default_config", "reference_config"]
