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


_configure()
_configure_gl()
