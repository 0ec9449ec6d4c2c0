"""Shared test set-up: CPU only and a persistent compilation cache ($COIL_JAX_CACHE, default
~/.cache/coil_jax/xla), so MJX programs (~20 s each to compile on a CPU) compile once per machine."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import coil_jax  # noqa: E402

coil_jax.enable_compilation_cache()
