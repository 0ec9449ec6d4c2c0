"""Deployment inference: `infer(params, obs, spec, rng) -> actions` and `load_policy(checkpoint_dir)`.

* `params` is a `PolicyParams` bundle (model variables + normalisation stats as arrays; the model config
  rides along as static JSON), so `infer` is a pure function of (params, obs, spec, rng).
* `obs` / `spec`: `Observation` / `SpecBatch` or dicts with the same keys, batched ([B, ...]) or not.
  Masks may be omitted (all valid). `obs.proprio` is RAW (infer normalises it with the bundle's stats);
  coordinates are metres in the robot base frame.
* Inputs are checked on the host (clear ValueErrors naming the field), then padded to buckets
  (H and K to the next entry of config.h_buckets / k_buckets, N to the next power of two), so a new size
  inside a bucket reuses the compiled program. Under an outer jit only the static shape checks run.
* Returns actions [B, Ta, 10] (or [Ta, 10]) in the action space of docs/ARCHITECTURE.md, un-normalised,
  r6 re-orthonormalised (Gram-Schmidt) and g clipped to [0, 1].
"""
import dataclasses
import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from coil_jax.policy import flow
from coil_jax.policy.actions import actions_from_model
from coil_jax.policy.config import check_spec_size, config_from_json, config_to_json, validate
from coil_jax.policy.model import COILPolicy
from coil_jax.policy.types import Observation, PolicyParams, SpecBatch, check_batch


# ----------------------------------------------------------------------------------------------- bundle
def _affine_stats(norm_stats, prefix):
    """(mean, std) such that x = mean + std * x_normalised, from mean/std or min/max keys."""
    if f"{prefix}_mean" in norm_stats:
        mean, std = norm_stats[f"{prefix}_mean"], norm_stats[f"{prefix}_std"]
    elif f"{prefix}_min" in norm_stats:
        lo, hi = np.asarray(norm_stats[f"{prefix}_min"]), np.asarray(norm_stats[f"{prefix}_max"])
        mean, std = (hi + lo) / 2, (hi - lo) / 2  # [min, max] <-> [-1, 1]
    else:
        raise ValueError(f"norm_stats: need '{prefix}_mean'/'{prefix}_std' (or _min/_max), got {sorted(norm_stats)}")
    mean, std = np.asarray(mean, np.float32), np.asarray(std, np.float32)
    if mean.shape != std.shape or mean.ndim != 1:
        raise ValueError(f"norm_stats: {prefix} stats must be two [D] vectors, got {mean.shape} and {std.shape}")
    if not np.all(std > 0):
        raise ValueError(f"norm_stats: {prefix}_std must be > 0 everywhere (floor it when computing stats)")
    return mean, std


def make_bundle(model_params, config: ml_collections.ConfigDict, norm_stats: dict) -> PolicyParams:
    """PolicyParams from model variables, the model config and normalisation stats (numpy dict)."""
    validate(config)
    a_mean, a_std = _affine_stats(norm_stats, "action")
    p_mean, p_std = _affine_stats(norm_stats, "proprio")
    if a_mean.shape != (config.action_dim,):
        raise ValueError(f"norm_stats: action stats must have shape [{config.action_dim}], got {a_mean.shape}")
    if p_mean.shape != (config.proprio_dim,):
        raise ValueError(f"norm_stats: proprio stats must have shape [{config.proprio_dim}], got {p_mean.shape}")
    # Device arrays once here: numpy leaves (e.g. from the checkpoint loader) would be copied on every call.
    model_params = jax.tree.map(jnp.asarray, model_params)
    return PolicyParams(model=model_params, action_mean=jnp.asarray(a_mean), action_std=jnp.asarray(a_std),
                        proprio_mean=jnp.asarray(p_mean), proprio_std=jnp.asarray(p_std),
                        config_json=config_to_json(config))


# ------------------------------------------------------------------------------ validation and padding
def _bucket(n, buckets, limit):
    """Smallest bucket >= n, capped at limit (n <= limit is checked before)."""
    return min([b for b in buckets if b >= n] + [limit], default=limit) if n <= limit else n


def _pow2_bucket(n, lo):
    b = lo
    while b < n:
        b *= 2
    return b


def _get(x, name, default=None):
    if isinstance(x, dict):
        return x.get(name, default)
    return getattr(x, name, default)


def _is_concrete(*xs):
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def prepare_inputs(config, obs, spec):
    """Validate and pad. Returns (Observation, SpecBatch) batched and padded to buckets, and `batched`.

    Raises ValueError naming the field for wrong shapes, H < 2, K < 1, sizes over the configured maxima,
    NaN/inf, and coordinates outside config.workspace_low/high (base frame).
    """
    fields = {"points": _get(obs, "points"), "points_mask": _get(obs, "points_mask"),
              "keypoints": _get(obs, "keypoints"), "proprio": _get(obs, "proprio"),
              "targets": _get(spec, "targets"), "step_mask": _get(spec, "step_mask"),
              "keypoint_mask": _get(spec, "keypoint_mask")}
    for name in ("points", "keypoints", "proprio", "targets"):
        if fields[name] is None:
            raise ValueError(f"{name}: missing")
    concrete = _is_concrete(*[v for v in fields.values() if v is not None])
    xp = np if concrete else jnp
    f = {k: (xp.asarray(v) if v is not None else None) for k, v in fields.items()}

    batched = f["points"].ndim == 3
    if f["points"].ndim not in (2, 3) or f["points"].shape[-1] != 3:
        raise ValueError(f"points: expected shape [N, 3] or [B, N, 3], got {tuple(f['points'].shape)}")
    if not batched:
        f = {k: (v[None] if v is not None else None) for k, v in f.items()}
    B, N = f["points"].shape[:2]
    t = f["targets"]
    if t.ndim != 4 or t.shape[0] != B or t.shape[-1] != 3:
        want = "[B, H, K, 3]" if batched else "[H, K, 3]"
        raise ValueError(f"targets: expected shape {want}, got {tuple(fields['targets'].shape)}")
    H, K = t.shape[1:3]
    lead = (B,) if batched else ()
    shapes = {"points_mask": (B, N), "keypoints": (B, K, 3), "proprio": (B, config.proprio_dim),
              "step_mask": (B, H), "keypoint_mask": (B, K)}
    for name, shape in shapes.items():
        if f[name] is None:  # masks may be omitted: all valid
            f[name] = xp.ones(shape, bool)
        elif tuple(f[name].shape) != shape:
            raise ValueError(f"{name}: expected shape {list(lead + shape[1:])}, got {tuple(fields[name].shape)}")
    if H < 2:
        raise ValueError(f"targets: need H >= 2 spec steps, got H = {H}")
    if K < 1:
        raise ValueError(f"targets: need K >= 1 keypoints, got K = {K}")
    if H > config.h_max:
        raise ValueError(f"targets: H = {H} spec steps exceeds h_max = {config.h_max} (the padded shape's limit)")
    if K > config.k_max:
        raise ValueError(f"targets: K = {K} keypoints exceeds k_max = {config.k_max} (the padded shape's limit)")
    if N > config.n_max:
        raise ValueError(f"points: N = {N} points exceeds n_max = {config.n_max}")
    for name in ("points_mask", "step_mask", "keypoint_mask"):
        f[name] = f[name].astype(bool)
    for name in ("points", "keypoints", "proprio", "targets"):
        f[name] = f[name].astype(np.float32)

    if concrete:
        _check_values(config, f)
    # Masked entries may hold anything (NaN included); zero them so no NaN even enters masked arithmetic.
    f["points"] = xp.where(f["points_mask"][..., None], f["points"], 0.0)
    f["keypoints"] = xp.where(f["keypoint_mask"][..., None], f["keypoints"], 0.0)
    f["targets"] = xp.where((f["step_mask"][:, :, None] & f["keypoint_mask"][:, None, :])[..., None], f["targets"], 0.0)

    Hb = _bucket(H, config.h_buckets, config.h_max)
    Kb = _bucket(K, config.k_buckets, config.k_max)
    Nb = min(_pow2_bucket(N, config.n_min_bucket), max(config.n_max, N))

    def pad(x, axis_sizes):
        full = tuple(x.shape[i] if s is None else s for i, s in enumerate(axis_sizes))
        if xp is np:  # zeros and a copy: np.pad's generality cost ~half of this function's time per call
            out = np.zeros(full, x.dtype)
            out[tuple(slice(0, d) for d in x.shape)] = x
            return out
        return jnp.pad(x, [(0, f - d) for f, d in zip(full, x.shape)])

    o = Observation(points=pad(f["points"], (None, Nb, None)), points_mask=pad(f["points_mask"], (None, Nb)),
                    keypoints=pad(f["keypoints"], (None, Kb, None)), proprio=f["proprio"])
    s = SpecBatch(targets=pad(f["targets"], (None, Hb, Kb, None)), step_mask=pad(f["step_mask"], (None, Hb)),
                  keypoint_mask=pad(f["keypoint_mask"], (None, Kb)))
    return o, s, batched


def _check_values(config, f):
    n_steps = f["step_mask"].sum(-1)
    if np.any(n_steps < 2):
        raise ValueError(f"step_mask: need >= 2 valid spec steps per sample (H >= 2), got {n_steps.tolist()}")
    n_kp = f["keypoint_mask"].sum(-1)
    if np.any(n_kp < 1):
        raise ValueError(f"keypoint_mask: need >= 1 valid keypoint per sample (K >= 1), got {n_kp.tolist()}")
    check_spec_size(config, int(n_steps.max()), int(n_kp.max()), "step_mask / keypoint_mask")
    if np.any(f["points_mask"].sum(-1) < 1):
        raise ValueError("points_mask: need >= 1 valid point per sample")
    valid = {"points": f["points_mask"], "keypoints": f["keypoint_mask"],
             "targets": f["step_mask"][:, :, None] & f["keypoint_mask"][:, None, :],
             "proprio": np.ones(f["proprio"].shape[:1], bool)}
    lo = np.asarray(config.workspace_low, np.float32)
    hi = np.asarray(config.workspace_high, np.float32)
    for name, m in valid.items():
        x = f[name][m]  # valid entries only: padding may hold anything
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{name}: contains NaN or inf")
        if name != "proprio" and x.size and (np.any(x < lo) or np.any(x > hi)):
            raise ValueError(f"{name}: coordinates outside the workspace [{lo.tolist()}, {hi.tolist()}] "
                             f"(base frame, m): min {x.min(0).tolist()}, max {x.max(0).tolist()}")


# -------------------------------------------------------------------------------------------- core
def _orthonormalize_r6(r6):
    """[..., 6] (col0, col1) -> Gram-Schmidt orthonormal columns."""
    a, b = r6[..., :3], r6[..., 3:]
    a = a / jnp.maximum(jnp.linalg.norm(a, axis=-1, keepdims=True), 1e-8)
    b = b - jnp.sum(a * b, axis=-1, keepdims=True) * a
    b = b / jnp.maximum(jnp.linalg.norm(b, axis=-1, keepdims=True), 1e-8)
    return jnp.concatenate([a, b], axis=-1)


def postprocess_actions(actions):
    """[..., 10] un-normalised -> valid actions: orthonormal r6, g in [0, 1]."""
    return jnp.concatenate([actions[..., :3], _orthonormalize_r6(actions[..., 3:9]),
                            jnp.clip(actions[..., 9:10], 0.0, 1.0)], axis=-1)


def _per_sample_keys(rng, B, batched):
    typed = jnp.issubdtype(rng.dtype, jax.dtypes.prng_key)
    single = rng.ndim == (0 if typed else 1)
    if single:
        return jax.random.split(rng, B) if batched else rng[None]
    if rng.shape[0] != B:
        raise ValueError(f"rng: expected one key or [B={B}] keys, got shape {rng.shape}")
    return rng


class InferFn:
    """infer(params: PolicyParams, obs, spec, rng) for one static model config; counts its jit traces."""

    def __init__(self, config: ml_collections.ConfigDict, num_steps: int | None = None):
        validate(config)
        self.config = config
        self.num_steps = config.num_sampling_steps if num_steps is None else int(num_steps)
        # The head's convolutions as matmuls whatever the training used (same parameters; faster at batch 1).
        fast = config_from_json(config_to_json(config))
        fast.unet_conv_impl = "matmul"
        if config.get("unroll_loops", False) is None:
            # Auto resolves to rolled loops here, on every backend (same results): on an H200 in session 54 the
            # rolled program ran Dense in 10.20-10.52 ms against 11.04-11.14 unrolled (Medium 10.74 / 12.34,
            # Sparse 9.58-9.94 / 9.74-10.69) and compiled 3-4x faster (17 s / 61 s), which the closed-loop
            # evaluation's rollout, built from this function, also compiles. Training keeps its own setting.
            fast.unroll_loops = False
        self.model = COILPolicy(fast)
        self.num_traces = 0  # incremented at trace time: a new value means a (re)compilation
        # The whole call after the host checks, in one dispatch: the per-sample keys and the unbatched
        # result's slice each cost an eager dispatch otherwise (~0.55 ms of 1.5 ms of host time per call on
        # the 2-core CPU, s54).
        self._call = jax.jit(self._call_impl, static_argnames="batched")

    def _core_impl(self, params: PolicyParams, obs: Observation, spec: SpecBatch, keys):
        self.num_traces += 1
        check_batch(obs, spec)
        raw_proprio = obs.proprio
        obs = obs.replace(proprio=(obs.proprio - params.proprio_mean) / params.proprio_std)
        c = self.config
        x0 = jax.vmap(lambda k: jax.random.normal(k, (c.action_horizon, c.action_dim), jnp.float32))(keys)
        a = flow.sample_from_noise(self.model, params.model, obs, spec, x0, self.num_steps)
        a = actions_from_model(a * params.action_std + params.action_mean, raw_proprio,
                               c.get("action_positions", "absolute"))
        return postprocess_actions(a)

    def _call_impl(self, params: PolicyParams, obs: Observation, spec: SpecBatch, rng, batched: bool):
        actions = self._core_impl(params, obs, spec, _per_sample_keys(rng, obs.points.shape[0], batched))
        return actions if batched else actions[0]

    def __call__(self, params: PolicyParams, obs, spec, rng):
        o, s, batched = prepare_inputs(self.config, obs, spec)
        return self._call(params, o, s, jnp.asarray(rng), batched=batched)

    def lower(self, params: PolicyParams, obs, spec, rng):
        """The jitted program for these inputs, lowered (for its HLO, cost analysis or a profile)."""
        o, s, batched = prepare_inputs(self.config, obs, spec)
        return self._call.lower(params, o, s, jnp.asarray(rng), batched=batched)


@functools.lru_cache(maxsize=16)
def _infer_fn_for(config_json: str, num_steps: int | None) -> InferFn:
    return InferFn(config_from_json(config_json), num_steps)


def make_infer(config: ml_collections.ConfigDict, num_steps: int | None = None) -> InferFn:
    """An `infer(params, obs, spec, rng)` with the static model config bound (shared per config)."""
    return _infer_fn_for(config_to_json(config), num_steps)


def infer(params, obs, spec, rng, *, config=None, norm_stats=None, num_steps=None):
    """Actions [B, Ta, 10] (or [Ta, 10] for unbatched inputs) for an observation and a correspondence spec.

    params: a PolicyParams bundle (then config/norm_stats are taken from it), or raw model variables with
    `config` (model ConfigDict) and `norm_stats` (dict of arrays) given. rng: one key (split per sample)
    or [B] keys (sample b uses key b, so a batched call matches unbatched calls with the same keys).
    num_steps: Euler steps (default config.num_sampling_steps = 16).
    """
    if not isinstance(params, PolicyParams):
        if config is None or norm_stats is None:
            raise ValueError("params: raw model variables need config= and norm_stats= (or pass a PolicyParams)")
        params = make_bundle(params, config, norm_stats)
    elif norm_stats is not None:
        raise ValueError("norm_stats: already in the PolicyParams bundle; pass one or the other")
    if not params.config_json and config is None:
        raise ValueError("params: PolicyParams without config_json; pass config=")
    cfg_json = config_to_json(config) if config is not None else params.config_json
    return _infer_fn_for(cfg_json, num_steps)(params, obs, spec, rng)


# ------------------------------------------------------------------------------------------ loading
@dataclasses.dataclass(frozen=True)
class LoadedPolicy:
    """What a deployment loop needs. `policy(obs, spec, rng)` == `policy.infer(policy.params, obs, spec, rng)`."""
    params: PolicyParams
    config: ml_collections.ConfigDict  # the full config from the checkpoint (model config at .model if present)
    model_config: ml_collections.ConfigDict
    norm_stats: dict
    infer: InferFn

    def __call__(self, obs, spec, rng):
        return self.infer(self.params, obs, spec, rng)


def load_policy(checkpoint_dir, *, num_steps: int | None = None,
                loader: Callable[[Any], tuple] | None = None) -> LoadedPolicy:
    """Load a trained policy. loader(checkpoint_dir) -> (model_params, config, norm_stats); by default
    coil_jax.train.checkpoints.load_inference_bundle (the trainer's checkpoint format)."""
    if loader is None:
        from coil_jax.train.checkpoints import load_inference_bundle as loader
    model_params, config, norm_stats = loader(checkpoint_dir)
    model_cfg = config.model if "model" in config else config
    if "params" not in model_params:  # accept the bare params tree as well as {"params": ...}
        model_params = {"params": model_params}
    params = make_bundle(model_params, model_cfg, {k: np.asarray(v) for k, v in norm_stats.items()})
    return LoadedPolicy(params=params, config=config, model_config=model_cfg, norm_stats=dict(norm_stats),
                        infer=make_infer(model_cfg, num_steps))


def untrained_policy(checkpoint_dir, seed: int = 0) -> LoadedPolicy:
    """A training run's architecture and normalisation (the config.json and norm_stats.json its checkpoint
    directory holds from the run's start) with freshly initialised weights: what a compiled program of the
    policy depends on, before any checkpoint exists (`experiments.evaluate --prepare=all` beside the training:
    weights travel as arguments, so the trained policy's evaluation reuses what this one compiled)."""
    from coil_jax.policy.model import init_params
    from coil_jax.train.checkpoints import load_config, load_norm_stats

    config = load_config(checkpoint_dir)
    model_cfg = config.model if "model" in config else config
    return load_policy(checkpoint_dir, loader=lambda _: (
        init_params(model_cfg, jax.random.key(seed)), config, load_norm_stats(checkpoint_dir)))


def random_policy(seed: int = 0, preset: str = "tiny", config: ml_collections.ConfigDict | None = None
                  ) -> LoadedPolicy:
    """An untrained policy of the `preset` model config (or of `config`, a model config) with identity
    normalisation (pipeline smoke tests: `--checkpoint=random` of experiments.evaluate / experiments.compare;
    benchmarks of an architecture's programs)."""
    from coil_jax.policy.config import model_config
    from coil_jax.policy.model import init_params

    cfg = model_config(preset) if config is None else config
    variables = init_params(cfg, jax.random.key(seed))
    stats = {"action_mean": np.zeros(cfg.action_dim), "action_std": np.ones(cfg.action_dim),
             "proprio_mean": np.zeros(cfg.proprio_dim), "proprio_std": np.ones(cfg.proprio_dim)}
    return LoadedPolicy(params=make_bundle(variables, cfg, stats), config=cfg, model_config=cfg,
                        norm_stats=stats, infer=make_infer(cfg))


def load_policy_or_random(checkpoint_dir: str, seed: int = 0) -> LoadedPolicy:
    """`load_policy(checkpoint_dir)`, or `random_policy(seed)` for checkpoint_dir == "random"."""
    return random_policy(seed) if checkpoint_dir == "random" else load_policy(checkpoint_dir)
