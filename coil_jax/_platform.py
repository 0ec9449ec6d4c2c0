"""Process-wide settings that must be applied before JAX initialises a backend or MuJoCo picks its
OpenGL platform.

Imported first by `coil_jax` and `franka_scene`, so every entry point gets them.
"""
import ctypes.util
import glob
import importlib.metadata
import os
import sys

# True when MUJOCO_GL was unset and this module chose EGL (coil_jax.data.render then knows it may repair a
# `mujoco` that was imported before coil_jax, with the GLFW default).
GL_DEFAULTED = False


# XLA's CPU backend (jaxlib 0.11 and 0.12) hands dots to the YNNPACK library by default (single small
# matmuls, "individual_dot", and dot fusions); MJX's many [E, nv, nv]-sized products pay a per-call cost
# there. With no YNN fusion, on the 2-core CPU at 64 envs: 1.26x the physics steps/s for both benchmark
# scenes (bench_sim), the same training step. XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=+individual_dot
# restores XLA's default (any setting of that flag by the user is kept).
_YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type"


def _add_xla_flag(flag: str) -> None:
    """Append `flag` to XLA_FLAGS unless the user already set that flag (to any value)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if flag.split("=")[0] not in flags:
        os.environ["XLA_FLAGS"] = (flags + " " + flag).strip()


def _jaxlib_version() -> tuple[int, int]:
    try:
        parts = importlib.metadata.version("jaxlib").split(".")
        return int(parts[0]), int(parts[1])
    except (importlib.metadata.PackageNotFoundError, ValueError, IndexError):
        return (0, 0)


def _configure() -> None:
    version = _jaxlib_version()
    # jaxlib 0.10.x runs MJX ~100x slower on the CPU with the fusion emitters; the flag
    # crashes jaxlib 0.11, so it is set only for 0.10.
    if version[:2] == (0, 10):
        _add_xla_flag("--xla_cpu_use_fusion_emitters=false")
    elif version >= (0, 11):  # the YNN flag exists from 0.11 (checked in 0.11.2 and 0.12.1)
        _add_xla_flag(_YNN_FLAG + "=")  # no YNN fusion of any type


# JAX's partitionable Threefry layout (its default since jax 0.5) is slow to compile on XLA:CPU for random
# arrays of more than one dimension: jax.random.bits of shape (2, 8, 10) compiled in 3.9 s against 0.3 s for
# (160,), and (2, 8, 10) in 0.3 s in the original layout (jaxlib 0.12.1, this 2-core CPU). Flax's
# initialisers, the flow noise and the augmentations all draw such arrays: the test_policy.py file compiled
# in 528 s against 658, its models' initialisation in 13-16 s against 30-36 (side by side, empty caches; the
# MJX files the same, 801 against 805 s). The original layout gives different (equally good) numbers and
# the same ones on every backend; it is not auto-partitioned, which costs nothing here: every random array
# a jitted step draws is either per example (vmapped over keys, partitioned with the batch) or small.
# JAX_THREEFRY_PARTITIONABLE=true (or any setting of it) keeps the user's choice.
_THREEFRY_ENV = "JAX_THREEFRY_PARTITIONABLE"


def _configure_threefry() -> None:
    if _THREEFRY_ENV in os.environ:
        return
    os.environ[_THREEFRY_ENV] = "false"  # read when jax is imported
    if "jax" in sys.modules:  # imported before coil_jax: its flag is already read
        sys.modules["jax"].config.update("jax_threefry_partitionable", False)


def _nvidia_present() -> bool:
    return os.path.exists("/proc/driver/nvidia/version") or bool(glob.glob("/dev/nvidia[0-9]*"))


def _configure_gl() -> None:
    """Headless offscreen rendering by default (`mujoco.Renderer`, read by `import mujoco`).

    Linux only, and only where the user set nothing: MUJOCO_GL=egl (the NVIDIA driver's EGL on a GPU
    machine; MuJoCo's GLFW default needs a display), and on a machine without an NVIDIA driver also
    LIBGL_ALWAYS_SOFTWARE=1 (Mesa's software rasteriser, which works on any CPU-only host; a Mesa GPU
    driver there may lack the EGL device platform MuJoCo needs). Explicit settings are never overridden.
    """
    global GL_DEFAULTED
    if not sys.platform.startswith("linux") or "MUJOCO_GL" in os.environ:
        return
    # Without an EGL loader (libEGL, e.g. a bare CUDA image), MUJOCO_GL=egl would make `import mujoco`
    # itself fail: keep MuJoCo's default there (rendering then falls back, simulation is unaffected).
    if ctypes.util.find_library("EGL") is None:
        return
    os.environ["MUJOCO_GL"] = "egl"
    GL_DEFAULTED = True
    if "LIBGL_ALWAYS_SOFTWARE" not in os.environ and not _nvidia_present():
        os.environ["LIBGL_ALWAYS_SOFTWARE"] = "1"


def enable_compilation_cache(path: str | None = None) -> None:
    """Persistent XLA compilation cache (MJX steps take ~20 s to compile on a CPU)."""
    import jax

    path = path or os.environ.get("COIL_JAX_CACHE") or os.path.expanduser("~/.cache/coil_jax/xla")
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


_CACHE_EVENTS: dict = {}


def count_cache_events() -> None:
    """Count this process's persistent-compilation-cache hits and misses from now on (idempotent): a run that
    was prepared ahead (an evaluation's `--prepare`) says whether it compiled anything (`cache_report`)."""
    if not _CACHE_EVENTS:
        import jax.monitoring

        _CACHE_EVENTS.update(hits=0, misses=0)
        names = {"/jax/compilation_cache/cache_hits": "hits", "/jax/compilation_cache/cache_misses": "misses"}

        def listen(event, **kwargs):
            if event in names:
                _CACHE_EVENTS[names[event]] += 1

        jax.monitoring.register_event_listener(listen)


def cache_report() -> str:
    """The counts since `count_cache_events`, as one phrase for a log line."""
    return (f"compilation cache so far: {_CACHE_EVENTS.get('hits', 0)} programs found, "
            f"{_CACHE_EVENTS.get('misses', 0)} compiled")


def fresh_trace_caches() -> None:
    """Empty JAX's tracing (staging) caches, not the compiled programs held by jitted functions, so that the
    next trace does not depend on what this process traced before.

    Why: the persistent compilation cache keys a program by its lowered module, and the module depends on the
    process's history: a jitted helper called at two places of one trace becomes one private function when
    both calls find the same cached jaxpr, two when an earlier trace left an entry for one of them. The policy
    rollout lowered after the oracle's rollout had 477 functions, in a fresh process 476, so another key and a
    compile the evaluation's preparation was meant to save (s52); lowered right after this call, both
    processes give one module, byte for byte (s53, CPU). Called before the first trace of each of the
    evaluator's rollouts (coil_jax.eval.rollout). Not in the training loop: there a program compiled ahead
    (`loop.compile_concurrently`) is served to the loop's call through the tracing caches this empties, and a
    training process traces the same things in the same order every time. jax.clear_caches() would also drop
    every compiled executable, which callers of earlier programs would then trace and load again.
    """
    try:
        from jax._src import util  # the staging caches' registry (what jax.clear_caches clears first)

        clear = util.clear_all_caches
    except (ImportError, AttributeError):  # another jax layout: the public call, which also drops executables
        import jax

        clear = jax.clear_caches
    clear()


_configure()
_configure_threefry()
_configure_gl()
