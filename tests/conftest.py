"""Shared test set-up: CPU only and a persistent compilation cache."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import coil_jax  # noqa: E402

coil_jax.enable_compilation_cache(
    os.environ.get("COIL_JAX_CACHE") or os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
