"""Shared test set-up: CPU only and a persistent compilation cache ($COIL_JAX_CACHE, default
~/.cache/coil_jax/xla), so MJX programs (~20 s each to compile on a CPU) compile once per machine."""
import gc
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import pytest  # noqa: E402

import coil_jax  # noqa: E402

coil_jax.enable_compilation_cache()


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop every jit cache after each test file.

    XLA:CPU maps each compiled kernel into its own pages (three memory maps apiece) and Linux caps a
    process at vm.max_map_count (65,530 by default). A worker that runs half the suite kept ~64,000
    maps and, on a slower machine, crossed the cap: "LLVM compilation error: Cannot allocate memory"
    and a crashed worker. Files share no compiled function worth keeping (the persistent cache
    reloads one in well under a second), so freeing them per file keeps a worker near one file's
    peak.
    """
    yield
    jax.clear_caches()
    gc.collect()
