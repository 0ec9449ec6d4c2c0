"""coil-jax: Correspondence-Oriented Imitation Learning in JAX/MJX."""
from coil_jax import _platform  # noqa: F401  (must run before jax initialises)
from coil_jax._platform import enable_compilation_cache

__all__ = ["enable_compilation_cache", "infer", "load_policy"]


def __getattr__(name):
    # Lazy: importing the simulator or the data tools should not build the policy stack.
    if name in ("infer", "load_policy"):
        from coil_jax.policy import inference

        return getattr(inference, name)
    raise AttributeError(f"module 'coil_jax' has no attribute {name!r}")
