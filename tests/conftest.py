"""Shared test set-up: CPU only and a persistent compilation cache ($COIL_JAX_CACHE, default
~/.cache/coil_jax/xla), so MJX programs (~20 s each to compile on a CPU) compile once per machine."""
import gc
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import pytest  # noqa: E402

import coil_jax  # noqa: E402

coil_jax.enable_compilation_cache()


def _memory_maps() -> int:
    """How many memory maps this process holds (0 where /proc is absent)."""
    try:
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f)
    except OSError:
        return 0


def _map_limit() -> int:
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return 65530


_MAP_BUDGET = _map_limit() * 2 // 5


def _release_compiled_programs() -> None:
    jax.clear_caches()
    gc.collect()


# XLA:CPU maps each compiled kernel into its own pages (three memory maps apiece) and Linux caps a
# process at vm.max_map_count (65,530 by default). Measured on a clean clone: a worker that ran half the
# suite held ~64,000 maps, and a slower CI machine crossed the cap ("LLVM compilation error: Cannot
# allocate memory", a crashed worker); test_eval.py alone reached ~57,000 (an MJX task's oracle rollout
# is ~7,400 maps, a policy's ~4,000). Dropping the jit caches frees them; the persistent cache reloads a
# program in seconds.
@pytest.fixture(autouse=True, scope="module")
def _release_programs_after_each_file():
    yield
    _release_compiled_programs()


@pytest.fixture(autouse=True)
def _release_programs_near_the_map_cap():
    yield
    if _memory_maps() > _MAP_BUDGET:
        _release_compiled_programs()
