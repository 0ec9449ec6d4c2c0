"""Simulated multi-camera keypoint tracker (vectorised JAX), for closed-loop evaluation.

It applies the paper's multi-camera rule (App. "Point Tracker Implementation Details";
`coil_jax.tracking.MultiViewTracker` is the deployment version on real depth images) to ground truth:

  init   a keypoint is initialised on camera c iff it is visible there at t = 0: `labels.visibility` says
         "projects inside the image and the ray from the camera hits nothing more than `tol` before it",
         which is exactly "measured depth and reprojected depth agree" for a ray-cast depth camera.
  step   every initialised camera reports a confidence: visible -> high (U[0.75, 1]), occluded -> low
         (U[0, 0.25]); the keypoint takes the camera of highest confidence. The estimate is the true point
         plus Gaussian noise, anisotropic as a back-projected stereo measurement is: `sigma` across the
         chosen camera's ray and `depth_ratio * sigma` along it.
  noise  sigma = sigma_visible while the chosen camera sees the keypoint; when every initialised camera is
         occluded (confidence < min_confidence) the tracker still reports its guess, with
         sigma = min(sigma_visible + occluded_growth * n, sigma_max), n = consecutive occluded steps
         (the error of a 2D tracker grows while it cannot see the point).
  lost   a keypoint initialised on no camera is never tracked: its position stays at the spec's start c_0
         and `visible` is False.

All functions are for ONE env (vmap over envs), shapes in the docstrings.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct


class TrackerConfig(NamedTuple):
    sigma_visible: float = 0.004  # m, across the ray
    depth_ratio: float = 2.0  # stereo depth is noisier than the image-plane position
    occluded_growth: float = 0.002  # m of sigma per consecutive occluded step
    sigma_max: float = 0.03  # m
    min_confidence: float = 0.5


# `perfect`: the true positions of every keypoint initialised on a camera (the init and lost rules still
# apply), to separate what tracking noise costs a policy from what the policy itself does.
PRESETS = {"default": TrackerConfig(), "perfect": TrackerConfig(sigma_visible=0.0, occluded_growth=0.0, sigma_max=0.0)}


# The --tracker flag's help, shared by the entry points that take one (parse_config reads the value).
FLAG_HELP = ("simulated tracker: '' (default noise), 'perfect' (no noise), or field=value overrides of "
             "coil_jax.eval.tracker.TrackerConfig, comma-separated")


def check_config(config: TrackerConfig) -> TrackerConfig:
    """ValueError naming the field for values outside their ranges; returns config."""
    for name in ("sigma_visible", "depth_ratio", "occluded_growth", "sigma_max"):
        v = getattr(config, name)
        if not v >= 0:  # NaN fails too
            raise ValueError(f"tracker.{name}: expected >= 0, got {v}")
    if not config.sigma_max >= config.sigma_visible:
        raise ValueError(f"tracker.sigma_max: expected >= sigma_visible = {config.sigma_visible}, "
                         f"got {config.sigma_max}")
    if not 0.0 <= config.min_confidence <= 1.0:
        raise ValueError(f"tracker.min_confidence: expected in [0, 1], got {config.min_confidence}")
    return config


def parse_config(text: str) -> TrackerConfig:
    """TrackerConfig from a command-line string: '' or a preset name (`PRESETS`), optionally followed by
    comma-separated field=value overrides, e.g. 'perfect', 'sigma_visible=0.01,depth_ratio=1' or
    'perfect,sigma_max=0.02' (the fields of TrackerConfig, in m where lengths)."""
    items = [t.strip() for t in text.split(",") if t.strip()]
    base = PRESETS["default"]
    if items and "=" not in items[0]:
        if items[0] not in PRESETS:
            raise ValueError(f"tracker: unknown preset {items[0]!r}; expected one of {sorted(PRESETS)} "
                             "or field=value overrides")
        base = PRESETS[items.pop(0)]
    kw = {}
    for item in items:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in TrackerConfig._fields:
            raise ValueError(f"tracker: expected field=value with a field of {list(TrackerConfig._fields)} "
                             f"(a preset only first), got {item!r}")
        try:
            kw[name] = float(value)
        except ValueError:
            raise ValueError(f"tracker.{name}: expected a number, got {value.strip()!r}") from None
    return check_config(base._replace(**kw))


def describe(config: TrackerConfig) -> dict:
    """The config as a JSON-able dict, with the preset's name when it is one (results record it)."""
    name = next((k for k, v in PRESETS.items() if v == config), None)
    return {"preset": name, **config._asdict()}


@struct.dataclass
class TrackerState:
    """init_mask [K, C] bool; last [K, 3] last reported position; occluded [K] int32 consecutive occluded
    steps."""

    init_mask: jax.Array
    last: jax.Array
    occluded: jax.Array


def init(keypoints0: jax.Array, visibility0: jax.Array) -> TrackerState:
    """keypoints0 [K, 3] the spec's start c_0; visibility0 [K, C] per-camera visibility at t = 0."""
    return TrackerState(init_mask=jnp.asarray(visibility0, bool), last=jnp.asarray(keypoints0, jnp.float32),
                        occluded=jnp.zeros(keypoints0.shape[0], jnp.int32))


def step(state: TrackerState, key: jax.Array, truth: jax.Array, visibility: jax.Array, cam_pos: jax.Array,
         config: TrackerConfig = TrackerConfig()):
    """One tracking step.

    truth [K, 3] true keypoint positions (base frame); visibility [K, C] per-camera visibility now;
    cam_pos [C, 3] camera centres (base frame).
    Returns (state, points [K, 3], visible [K] bool (a confident camera was used), camera [K] int32
    (chosen camera, -1 for lost keypoints)).
    """
    k_conf, k_noise = jax.random.split(key)
    k, c = visibility.shape
    u = jax.random.uniform(k_conf, (k, c))
    seen = state.init_mask & visibility
    conf = jnp.where(seen, 0.75 + 0.25 * u, jnp.where(state.init_mask, 0.25 * u, -jnp.inf))
    cam = jnp.argmax(conf, axis=1)
    best = jnp.take_along_axis(conf, cam[:, None], 1)[:, 0]
    tracked = jnp.any(state.init_mask, axis=1)
    confident = tracked & (best >= config.min_confidence)
    occluded = jnp.where(confident, 0, state.occluded + 1).astype(jnp.int32)
    sigma = jnp.where(confident, config.sigma_visible,
                      jnp.minimum(config.sigma_visible + config.occluded_growth * occluded, config.sigma_max))
    ray = truth - cam_pos[cam]
    ray = ray / jnp.maximum(jnp.linalg.norm(ray, axis=-1, keepdims=True), 1e-6)
    n = jax.random.normal(k_noise, (k, 3))
    along = jnp.sum(n * ray, -1, keepdims=True)
    noise = sigma[:, None] * ((n - along * ray) + config.depth_ratio * along * ray)
    points = jnp.where(tracked[:, None], truth + noise, state.last)
    new = state.replace(last=points.astype(state.last.dtype), occluded=occluded)
    return new, points, confident, jnp.where(tracked, cam, -1).astype(jnp.int32)
