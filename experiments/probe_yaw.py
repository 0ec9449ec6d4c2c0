"""Can the COIL encoder learn an elongated object's yaw? A supervised probe on synthetic scenes.

The GPU-trained policies grasp with a random yaw (docs/RESULTS.md, section 4). This probe asks whether the
encoder can represent an object's yaw at all, and how fast, with the action head out of the way. Each synthetic
scene has three parts:
* object A: a 15 x 3 x 3 cm box at a random place and yaw psi in [0, pi);
* object B: a 3 cm sphere;
* the table plane.

The point cloud holds 60 points on A, 40 on B and the rest on the table. The K = 8 keypoints are 4 on A and 4 on
B (`--kp-on-object`; 0 puts all 8 on B, which leaves the yaw to the point cloud). The H = 5-step spec lifts and
moves A's keypoints and keeps B's still. A linear readout of the encoder's pooled condition
(`COILPolicy.encode`) regresses (cos 2 psi, sin 2 psi), trained jointly with the encoder.

Reported per variant, on 512 held-out scenes: the median and mean yaw error (deg, modulo 180) and the share
within 30 deg. A random guess scores 45; the principal axis of the 4 keypoints on A scores ~5 (median).

`--target=flow` asks the same through the policy's own path instead of a readout: the whole COILPolicy trains
with its flow-matching loss on an action chunk that holds a top-down grasp across A (`grasp_chunk`: the TCP's
closing axis normal to A's, of the two signs the one with y >= 0, as the collector's planner picks the mirror
grasp nearer home), and the yaw is read from chunks sampled with its Euler steps. `--target=head` is that
path's control: the head alone (`COILPolicy.velocity`), its condition the true (cos 2 psi, sin 2 psi) instead of
the encoder's output. `--set KEY=VALUE` overrides a model config field in every variant (e.g. the tau prior);
`--keypoint-noise` gives the observed keypoints the training augmentation's noise (`--sigma-occluded`: its
sigma, m, on the keypoints no camera sees).

`--episode` (with `--target=flow`) makes each example a frame t of a synthetic approach, as the collected
random primitives are (`approach`): the hand starts at the home yaw and turns to the grasp yaw in TURN_FRAMES
frames (a minimum-jerk profile; t is uniform over an EPISODE_FRAMES-frame episode, the rest holding the grasp
yaw), the proprioception holds the hand's current orientation and the chunk the commanded ones from t on. The
yaw is then scored at t = 0 (home: only the object tells it), at the chunk's last step, against holding still.
`--early-fraction` draws that share of each batch at t < EARLY_FRAMES (coil_jax.train.sampler's early share).

    python -m experiments.probe_yaw --steps=1500 --variants=cloud,cloud_local --out=probe.json
"""
from __future__ import annotations

import argparse
import ast
import json
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from coil_jax.policy import flow
from coil_jax.policy.model import COILPolicy, init_params
from coil_jax.policy.types import Observation, SpecBatch
from experiments.configs import train_default

# name: (keypoints on A, model overrides)
VARIANTS = {
    "kp": (4, {}),
    "kp_offsets": (4, {"spec_offsets": True}),
    "kp_local": (4, {"point_local_offsets": True}),
    "kp_centered": (4, {"keypoint_center": "mean"}),
    "kp_moving": (4, {"keypoint_center": "moving"}),
    "kp8": (8, {}),  # every keypoint on A, as pick_place's spec puts them all on the carrot
    "kp8_centered": (8, {"keypoint_center": "mean"}),
    "cloud": (0, {}),
    "cloud_local": (0, {"point_local_offsets": True}),
}
LENGTH, WIDTH = 0.15, 0.03  # object A (m)


# `--keypoint-noise`: the training augmentation's noise on u at the collected data's visibility (a keypoint is
# seen by some camera in ~70% of frames: experiments.dataset_summary)
_AUG = train_default.get_config().augment
SIGMA_VISIBLE, SIGMA_OCCLUDED, VISIBLE_FRACTION = _AUG.sigma_visible, _AUG.sigma_occluded, 0.7


def scenes(rng: np.random.Generator, B: int, kp_on_object: int, N: int = 256, K: int = 8, H: int = 5,
           keypoint_noise: bool = False, sigma_occluded: float = SIGMA_OCCLUDED):
    """B synthetic scenes -> (Observation, SpecBatch, target [B, 2] = (cos 2 psi, sin 2 psi), psi [B]).

    keypoint_noise: the observed u gets Gaussian noise (SIGMA_VISIBLE on a VISIBLE_FRACTION of the keypoints,
    sigma_occluded on the rest); the spec keeps the true positions (c[0] = the true u), as in training."""
    if not 0 <= kp_on_object <= K:
        raise ValueError(f"kp_on_object: expected 0..{K}, got {kp_on_object}")
    psi = rng.uniform(0.0, np.pi, B)
    ca = np.stack([rng.uniform(0.4, 0.7, B), rng.uniform(-0.2, 0.2, B), np.full(B, WIDTH / 2)], -1)
    cb = np.stack([rng.uniform(0.4, 0.7, B), rng.uniform(-0.2, 0.2, B), np.full(B, 0.03)], -1)
    ax = np.stack([np.cos(psi), np.sin(psi), np.zeros(B)], -1)
    nx = np.stack([-np.sin(psi), np.cos(psi), np.zeros(B)], -1)

    def on_a(n):
        t, s, z = (rng.uniform(-h, h, (B, n, 1)) for h in (LENGTH / 2, WIDTH / 2, WIDTH / 2))
        return ca[:, None] + t * ax[:, None] + s * nx[:, None] + z * np.array([0.0, 0.0, 1.0])

    def on_b(n):
        v = rng.normal(size=(B, n, 3))
        return cb[:, None] + 0.03 * v / np.linalg.norm(v, axis=-1, keepdims=True)

    n_a, n_b = 60, 40
    n_t = N - n_a - n_b
    table = np.concatenate([rng.uniform(0.3, 0.8, (B, n_t, 1)), rng.uniform(-0.3, 0.3, (B, n_t, 1)),
                            np.zeros((B, n_t, 1))], -1)
    pts = np.concatenate([on_a(n_a), on_b(n_b), table], 1)
    u = np.concatenate([on_a(kp_on_object), on_b(K - kp_on_object)], 1)
    move = np.zeros((B, H, K, 3))
    d = np.concatenate([rng.uniform(-0.2, 0.2, (B, 1, 2)), np.full((B, 1, 1), 0.1)], -1)
    move[:, :, :kp_on_object] = (np.linspace(0.0, 1.0, H)[None, :, None] * d)[:, :, None]
    u_obs = u
    if keypoint_noise:
        sigma = np.where(rng.uniform(size=(B, K, 1)) < VISIBLE_FRACTION, SIGMA_VISIBLE, sigma_occluded)
        u_obs = u + sigma * rng.normal(size=u.shape)
    obs = Observation(points=jnp.asarray(pts, jnp.float32), points_mask=jnp.ones((B, N), bool),
                      keypoints=jnp.asarray(u_obs, jnp.float32), proprio=jnp.zeros((B, 17), jnp.float32))
    spec = SpecBatch(targets=jnp.asarray(u[:, None] + move, jnp.float32), step_mask=jnp.ones((B, H), bool),
                     keypoint_mask=jnp.ones((B, K), bool))
    target = jnp.asarray(np.stack([np.cos(2 * psi), np.sin(2 * psi)], -1), jnp.float32)
    return obs, spec, target, psi


def grasp_axis(psi: np.ndarray) -> np.ndarray:
    """[B] object yaw -> [B] angle (rad, in [0, pi]) of the grasp's closing axis: normal to the object's axis,
    of the two mirror grasps the one with y_y >= 0 (grasp_chunk)."""
    return (psi + np.pi / 2) % np.pi


def top_down_r6(phi: np.ndarray) -> np.ndarray:
    """[...] closing-axis angle -> [..., 6] rot6d (x and y columns) of the top-down hand (z down) with y at phi."""
    y = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], -1)
    x = np.cross(y, np.array([0.0, 0.0, -1.0]))
    return np.concatenate([x, y], -1)


def grasp_chunk(psi: np.ndarray, horizon: int) -> np.ndarray:
    """[B] yaw -> [B, horizon, 10] action chunks [x, y, z, r6, g]: at the origin, open, every step the top-down
    grasp across an object of yaw psi (approach z down, closing axis y normal to the object's axis, y_y >= 0);
    r6 = the rotation's first two columns."""
    r6 = top_down_r6(grasp_axis(psi))
    a = np.concatenate([np.zeros((len(psi), 3)), r6, np.zeros((len(psi), 1))], -1)
    return np.repeat(a[:, None], horizon, 1).astype(np.float32)


EPISODE_FRAMES, TURN_FRAMES, EARLY_FRAMES = 138, 24, 8  # the collected episodes' length and turn (s39)


def approach(rng: np.random.Generator, psi: np.ndarray, horizon: int, early_fraction: float = 0.0, t=None):
    """A frame of the synthetic approach per scene -> (t [B], proprio [B, 17], chunk [B, horizon, 10], the
    closing-axis angle the chunk's last step commands [B]). The hand's closing axis turns from the home angle
    pi/2 to grasp_axis(psi) as s(t / TURN_FRAMES), s the minimum-jerk profile, then holds; t uniform over the
    episode's frames, except early_fraction of them uniform in [0, EARLY_FRAMES) (or the given t)."""
    B = psi.shape[0]
    if t is None:
        t = rng.integers(0, EPISODE_FRAMES, B)
        early = rng.uniform(size=B) < early_fraction
        t = np.where(early, rng.integers(0, EARLY_FRAMES, B), t)
    t = np.broadcast_to(np.asarray(t), (B,))
    goal = grasp_axis(psi)

    def phi(frame):
        x = np.clip(frame / TURN_FRAMES, 0.0, 1.0)
        return np.pi / 2 + (10 * x ** 3 - 15 * x ** 4 + 6 * x ** 5) * (goal[..., None] - np.pi / 2)

    frames = t[:, None] + np.arange(horizon)[None]
    ang = phi(frames)
    chunk = np.concatenate([np.zeros((B, horizon, 3)), top_down_r6(ang), np.zeros((B, horizon, 1))], -1)
    proprio = np.zeros((B, 17))
    proprio[:, 11:17] = top_down_r6(phi(t[:, None])[:, 0])
    return t, proprio.astype(np.float32), chunk.astype(np.float32), ang[:, -1]


def axis_error_deg(r6: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """[B, 6] rot6d, [B] closing-axis angle -> [B] the angle (deg, in [0, 90]) between the y column and phi,
    as axes (modulo 180)."""
    return _axis_diff_deg(np.arctan2(r6[:, 4], r6[:, 3]), phi)


def chunk_yaw(actions: np.ndarray) -> np.ndarray:
    """[B, T, 10] chunks -> [B, 2] (cos 2 psi, sin 2 psi) of the object yaw their mean closing axis (r6's second
    column) is normal to."""
    y = actions[:, :, 6:9].mean(1)
    est = np.arctan2(y[:, 1], y[:, 0]) - np.pi / 2
    return np.stack([np.cos(2 * est), np.sin(2 * est)], -1)


def yaw_error_deg(pred: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """pred [B, 2] ~ (cos 2 psi, sin 2 psi), psi [B] -> [B] the yaw error in [0, 90] deg (an axis: modulo 180)."""
    return _axis_diff_deg(0.5 * np.arctan2(pred[:, 1], pred[:, 0]), psi)


def _axis_diff_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles a, b (rad) of two horizontal axes -> their difference modulo 180, in [0, 90] deg."""
    return np.degrees(np.abs((a - b + np.pi / 2) % np.pi - np.pi / 2))


TARGETS = ("readout", "flow", "head")


def run(label: str, model_config, kp_on_object: int, steps: int, batch: int = 32, lr: float = 1e-3,
        seed: int = 0, target: str = "readout", keypoint_noise: bool = False,
        sigma_occluded: float = SIGMA_OCCLUDED, episode: bool = False, early_fraction: float = 0.0) -> dict:
    if target not in TARGETS:
        raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
    if episode and target != "flow":
        raise ValueError(f"episode: only with target 'flow', got {target!r}")
    model, readout = COILPolicy(model_config), nn.Dense(2)
    horizon = int(model_config.action_horizon)
    rng = np.random.default_rng(seed)
    noise = {"keypoint_noise": keypoint_noise, "sigma_occluded": sigma_occluded}
    obs, spec, _, _ = scenes(rng, batch, kp_on_object, **noise)
    k = jax.random.key(seed)
    if target == "readout":
        enc = model.init(k, obs, spec, method=COILPolicy.encode)
        params = {"enc": enc, "out": readout.init(k, model.apply(enc, obs, spec, method=COILPolicy.encode))}
    elif target == "head":
        a0 = jnp.zeros((batch, horizon, int(model_config.action_dim)), jnp.float32)
        params = model.init(k, jnp.zeros((batch, 2)), a0, jnp.zeros((batch,)), method=COILPolicy.velocity)
    else:
        params = init_params(model_config, k, (obs, spec))
    opt = optax.adamw(lr)
    opt_state = opt.init(params)

    def predict(p, obs, spec):
        return readout.apply(p["out"], model.apply(p["enc"], obs, spec, method=COILPolicy.encode))

    def loss_fn(p, obs, spec, y, chunk, key):
        if target == "flow":
            return flow.loss(model, p, obs, spec, chunk, key)[0]
        if target == "head":
            return flow.flow_matching_loss(lambda x, t: model.apply(p, y, x, t, method="velocity"), chunk, key,
                                           None, (model_config.tau_beta_a, model_config.tau_beta_b))[0]
        return jnp.mean(jnp.sum((predict(p, obs, spec) - y) ** 2, -1))

    @jax.jit
    def step(p, s, obs, spec, y, chunk, key):
        loss, g = jax.value_and_grad(loss_fn)(p, obs, spec, y, chunk, key)
        up, s = opt.update(g, s, p)
        return optax.apply_updates(p, up), s, loss

    t0, losses = time.time(), []
    for i in range(steps):
        obs, spec, y, psi = scenes(rng, batch, kp_on_object, **noise)
        if episode:
            _, proprio, chunk, _ = approach(rng, psi, horizon, early_fraction)
            obs = obs.replace(proprio=jnp.asarray(proprio))
        else:
            chunk = grasp_chunk(psi, horizon) if target != "readout" else np.zeros(())
        chunk = jnp.asarray(chunk)
        params, opt_state, loss = step(params, opt_state, obs, spec, y, chunk, jax.random.fold_in(k, i))
        if (i + 1) % 100 == 0:
            losses.append(round(float(loss), 4))
    obs, spec, y, psi = scenes(np.random.default_rng(10_000 + seed), 512, kp_on_object, **noise)
    if target == "head":
        x0 = jax.random.normal(jax.random.key(10_000 + seed), (512, horizon, int(model_config.action_dim)))
        sample = jax.jit(lambda p, y: flow.euler_integrate(
            lambda x, t: model.apply(p, y, x, t, method="velocity"), x0, int(model_config.num_sampling_steps)))
        pred = chunk_yaw(np.asarray(sample(params, y)))
    elif target == "flow":
        sample = jax.jit(lambda p, o, sp: flow.sample(model, p, o, sp, jax.random.key(10_000 + seed)))
        if episode:  # at home (t = 0): the chunk's last step against the commanded one
            _, proprio, _, phi_end = approach(rng, psi, horizon, t=0)
            sampled = np.asarray(sample(params, obs.replace(proprio=jnp.asarray(proprio)), spec))
            err = axis_error_deg(sampled[:, -1, 3:9], phi_end)
            hold = axis_error_deg(proprio[:, 11:17], phi_end)
        else:
            pred = chunk_yaw(np.asarray(sample(params, obs, spec)))
    else:
        pred = np.asarray(jax.jit(predict)(params, obs, spec))
    if not episode:
        err = yaw_error_deg(pred, psi)
    return {"variant": label, "target": target, "kp_on_object": kp_on_object, "keypoint_noise": keypoint_noise,
            "sigma_occluded": sigma_occluded if keypoint_noise else None, "steps": steps, "batch": batch,
            "seed": seed, "episode": episode, "early_fraction": early_fraction if episode else None,
            **({"hold_err_median_deg": float(np.median(hold))} if episode else {}),
            "loss_every_100": losses, "yaw_err_median_deg": float(np.median(err)),
            "yaw_err_mean_deg": float(err.mean()), "within_30": float((err < 30).mean()),
            "s": round(time.time() - t0, 1)}


def parse_set(kv: str, model_config) -> tuple[str, object]:
    """"KEY=VALUE" -> (KEY, VALUE as a Python literal of the field's type; a bare word is a string)."""
    key, sep, raw = kv.partition("=")
    if not sep or key not in model_config:
        raise SystemExit(f"--set: expected KEY=VALUE with KEY a model config field, got {kv!r}")
    old = model_config[key]
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw
    if type(old) is float and type(value) is int:
        value = float(value)
    if old is not None and type(value) is not type(old):
        raise SystemExit(f"--set {key}: expected a {type(old).__name__} (now {old!r}), got {raw!r}")
    return key, value


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--variants", default="kp,cloud,cloud_local", help=f"comma-separated, of {','.join(VARIANTS)}")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=32, help="examples per step")
    p.add_argument("--target", default="readout", choices=TARGETS,
                   help="readout: a linear readout of the condition; flow: the policy's flow-matching head; "
                        "head: the head alone, conditioned on the true yaw (the flow path's control)")
    p.add_argument("--keypoint-noise", action="store_true",
                   help="the training augmentation's noise on the observed keypoints u (the spec stays exact)")
    p.add_argument("--sigma-occluded", type=float, default=SIGMA_OCCLUDED,
                   help="with --keypoint-noise: the noise (m) on the keypoints no camera sees")
    p.add_argument("--episode", action="store_true",
                   help="with --target=flow: frames of a synthetic approach, scored at home (module docstring)")
    p.add_argument("--early-fraction", type=float, default=0.0,
                   help=f"with --episode: share of each batch at t < {EARLY_FRAMES}")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a model config override for every variant, e.g. tau_beta_a=1.0 (repeatable)")
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    a = p.parse_args(argv)
    names = [v for v in a.variants.split(",") if v]
    bad = [v for v in names if v not in VARIANTS]
    if bad:
        raise SystemExit(f"--variants: unknown {bad}; expected a subset of {sorted(VARIANTS)}")
    base = train_default.get_config().model
    sets = dict(parse_set(kv, base) for kv in a.set)
    rows = []
    print(f"{'variant':<12} {'median':>7} {'mean':>6} {'<30deg':>7} {'s':>6}  (yaw error, deg; random: 45)")
    for name in names:
        kp, overrides = VARIANTS[name]
        m = base.copy_and_resolve_references()  # the CPU preset's model, a fresh copy per variant
        m.update(overrides)
        m.update(sets)
        r = run(name, m, kp, a.steps, batch=a.batch, seed=a.seed, target=a.target, keypoint_noise=a.keypoint_noise,
                sigma_occluded=a.sigma_occluded, episode=a.episode, early_fraction=a.early_fraction)
        r["set"] = sets
        rows.append(r)
        print(f"{name:<12} {r['yaw_err_median_deg']:>7.1f} {r['yaw_err_mean_deg']:>6.1f} "
              f"{100 * r['within_30']:>6.0f}% {r['s']:>6.0f}", flush=True)
        if a.out:
            with open(a.out, "w") as f:
                json.dump(rows, f, indent=1)
    return rows


if __name__ == "__main__":
    main()
