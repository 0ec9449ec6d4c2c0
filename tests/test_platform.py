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
