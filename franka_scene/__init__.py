"""The Franka FR3 tabletop scene: robot MJCF, procedural assets, cameras, scene sampler."""
from coil_jax import _platform  # noqa: F401
