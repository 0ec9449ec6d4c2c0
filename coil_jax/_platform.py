"""Process-wide JAX settings that must be applied before JAX initialises a backend.

Imported first by `coil_jax` and `franka_scene`, so every entry point gets them.
"""
import importlib.metadata
import os


def _configure() -> None:
    try:
        jaxlib_version = importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:
        jaxlib_version = ""
    # jaxlib 0.10.x runs MJX ~100x slower on the CPU with the fusion emitters; the flag
    # crashes jaxlib 0.11, so it is set only for 0.10.
    if jaxlib_version.startswith("0.10."):
        flag = "--xla_cpu_use_fusion_emitters=false"
        flags = os.environ.get("XLA_FLAGS", "")
        if flag not in flags:
            os.environ["XLA_FLAGS"] = (flags + " " + flag).strip()


def enable_compilation_cache(path: str | None = None) -> None:
    """Persistent XLA compilation cache (MJX steps take ~20 s to compile on a CPU)."""
    import jax

    path = path or os.environ.get("COIL_JAX_CACHE") or os.path.expanduser("~/.cache/coil_jax/xla")
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


_configure()
