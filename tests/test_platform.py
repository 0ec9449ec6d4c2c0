"""coil_jax._platform: the XLA flags set per jaxlib version, never overriding the user's."""
import pytest

from coil_jax import _platform


@pytest.mark.parametrize("version, expected", [
    ("0.10.4", "--xla_cpu_use_fusion_emitters=false"),
    ("0.11.2", "--xla_cpu_experimental_ynn_fusion_type="),
    ("0.12.1", "--xla_cpu_experimental_ynn_fusion_type="),
    ("0.9.0", ""),
])
def test_xla_flags_per_jaxlib_version(monkeypatch, version, expected):
    monkeypatch.setattr(_platform.importlib.metadata, "version", lambda name: version)
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    _platform._configure()
    assert _platform.os.environ["XLA_FLAGS"] == ("--xla_force_host_platform_device_count=2 " + expected).strip()


def test_a_users_setting_of_the_flag_is_kept(monkeypatch):
    monkeypatch.setattr(_platform.importlib.metadata, "version", lambda name: "0.12.1")
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_experimental_ynn_fusion_type=+individual_dot")
    _platform._configure()
    assert _platform.os.environ["XLA_FLAGS"] == "--xla_cpu_experimental_ynn_fusion_type=+individual_dot"
    monkeypatch.delenv("XLA_FLAGS")
    monkeypatch.setattr(_platform.importlib.metadata, "version", lambda name: "not-a-version")
    _platform._configure()  # unparseable: no flag, no error
    assert "XLA_FLAGS" not in _platform.os.environ


def test_threefry_layout_is_the_original_unless_the_user_chose(monkeypatch):
    import jax

    assert jax.config.jax_threefry_partitionable is False  # conftest imported coil_jax
    monkeypatch.setenv("JAX_THREEFRY_PARTITIONABLE", "true")  # a user's choice, read by jax at import
    monkeypatch.setattr(jax.config, "update", lambda *a: pytest.fail(f"jax.config.update{a} over the user's"))
    _platform._configure_threefry()
    monkeypatch.delenv("JAX_THREEFRY_PARTITIONABLE")
    calls = []
    monkeypatch.setattr(jax.config, "update", lambda *a: calls.append(a))
    _platform._configure_threefry()  # jax already imported: its flag is set directly
    assert calls == [("jax_threefry_partitionable", False)]
    assert _platform.os.environ["JAX_THREEFRY_PARTITIONABLE"] == "false"


def test_threefry_layout_applies_when_jax_is_imported_first_or_after():
    import subprocess
    import sys

    code = "import {}; import {}; import jax; print(jax.config.jax_threefry_partitionable)"
    env = {k: v for k, v in _platform.os.environ.items() if k != "JAX_THREEFRY_PARTITIONABLE"}
    for order in (("jax", "coil_jax"), ("coil_jax", "jax")):
        out = subprocess.run([sys.executable, "-c", code.format(*order)], env=env, capture_output=True,
                             text=True, check=True)
        assert out.stdout.strip() == "False", (order, out.stderr)
    out = subprocess.run([sys.executable, "-c", code.format("coil_jax", "jax")], capture_output=True, text=True,
                         check=True, env={**env, "JAX_THREEFRY_PARTITIONABLE": "true"})
    assert out.stdout.strip() == "True", out.stderr
