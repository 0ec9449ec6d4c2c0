"""Rectified flow (paper appendix "Flow-Matching Head"), tau = 0 is noise and tau = 1 is data:

    A^tau = (1 - tau) A^0 + tau A^1,   A^0 ~ N(0, I),   target velocity A^1 - A^0,   tau ~ Beta(1.5, 1.0).

Sampling integrates dA/dtau = v(A, tau) with Euler steps of 1/num_steps from tau = 0 to 1. The encoder
(transformer) and the head's conditioning on (tau, cond) run once per call; only the head's convolutions run
inside the loop.
"""
import jax
import jax.numpy as jnp

from coil_jax.policy.config import unroll_loops


def sample_tau(rng, shape, a: float = 1.5, b: float = 1.0):
    """tau ~ Beta(a, b) [shape] float32.

    With a or b equal to 1 (the paper's Beta(1.5, 1), pi0's Beta(1, 1.5)) by inverting the CDF, u^(1/a) or
    1 - (1 - u)^(1/b): jax.random.beta samples gammas by rejection, a while loop that on a GPU waits for the
    host at every trip and splits the train step's CUDA graph. Other (a, b) take jax.random.beta.
    """
    a, b = float(a), float(b)
    if a == 1.0 or b == 1.0:
        u = jax.random.uniform(rng, shape, jnp.float32)
        return u ** (1.0 / a) if b == 1.0 else 1.0 - (1.0 - u) ** (1.0 / b)
    return jax.random.beta(rng, a, b, shape, dtype=jnp.float32)


def flow_matching_loss(velocity_fn, actions, rng, action_mask=None, tau_beta=(1.5, 1.0)):
    """Generic rectified-flow loss. velocity_fn(x_tau [B, ...], tau [B]) -> [B, ...]; actions A^1 [B, ...].

    action_mask: broadcastable to actions' leading dims (e.g. [B, Ta] for chunk padding); masked entries
    contribute nothing. Returns (loss scalar, aux dict).
    """
    actions = actions.astype(jnp.float32)
    B = actions.shape[0]
    r_noise, r_tau = jax.random.split(rng)
    noise = jax.random.normal(r_noise, actions.shape, jnp.float32)
    tau = sample_tau(r_tau, (B,), *tau_beta)
    t = tau.reshape((B,) + (1,) * (actions.ndim - 1))
    x_tau = (1.0 - t) * noise + t * actions
    target = actions - noise
    err = (velocity_fn(x_tau, tau).astype(jnp.float32) - target) ** 2
    if action_mask is None:
        loss = jnp.mean(err)
    else:
        m = action_mask.astype(jnp.float32)
        m = m.reshape(m.shape + (1,) * (err.ndim - m.ndim))
        m = jnp.broadcast_to(m, err.shape)
        loss = jnp.sum(err * m) / jnp.maximum(jnp.sum(m), 1.0)
    return loss, {"tau_mean": jnp.mean(tau), "target_sq": jnp.mean(target ** 2)}


def euler_times(num_steps: int, dtype=jnp.float32):
    """The Euler steps' flow times tau_i = i / num_steps, i < num_steps: [num_steps] of dtype."""
    return jnp.arange(num_steps, dtype=dtype) * (1.0 / num_steps)


def euler_integrate(velocity_fn, x0, num_steps: int, unroll: bool = False, per_step=None):
    """x(1) from x(0) = x0 by Euler steps: x += dt v(x, tau), tau = i dt, dt = 1/num_steps.

    velocity_fn(x [B, ...], tau [B]) -> [B, ...]. Works in x0's dtype (float64 when x64 is enabled).
    unroll: one straight-line program instead of a loop (same result; lets XLA fuse across steps).
    per_step: a pytree of arrays with a leading [num_steps] axis, computed before the loop (e.g. what the
    velocity needs of tau_i, `euler_times`); then velocity_fn(x, tau, leaf[i] of each leaf) at step i.
    """
    dt = 1.0 / num_steps
    B = x0.shape[0]
    steps = (euler_times(num_steps, x0.dtype), () if per_step is None else (per_step,))

    def body(i, x):
        tau_i, extra = jax.tree.map(lambda a: jax.lax.dynamic_index_in_dim(a, i, keepdims=False), steps)
        return x + dt * velocity_fn(x, jnp.full((B,), tau_i, x.dtype), *extra).astype(x.dtype)

    return jax.lax.fori_loop(0, num_steps, body, x0, unroll=bool(unroll))


def loss(model, params, obs, spec, actions, rng, action_mask=None):
    """Flow-matching loss of a COILPolicy. actions: normalised A^1 [B, Ta, A]; action_mask: [B, Ta] or None.

    Returns (loss scalar, aux dict).
    """
    c = model.config
    cond = model.apply(params, obs, spec, True, method="encode")
    return flow_matching_loss(
        lambda x, tau: model.apply(params, cond, x, tau, method="velocity"),
        actions, rng, action_mask, (c.tau_beta_a, c.tau_beta_b))


def sample(model, params, obs, spec, rng, num_steps: int | None = None):
    """Normalised action chunks [B, Ta, A] by Euler integration from A^0 ~ N(0, I); encoder runs once."""
    c = model.config
    x0 = jax.random.normal(rng, (obs.points.shape[0], c.action_horizon, c.action_dim), jnp.float32)
    return sample_from_noise(model, params, obs, spec, x0, num_steps)


def sample_from_noise(model, params, obs, spec, x0, num_steps: int | None = None):
    """As `sample`, from given A^0 = x0 [B, Ta, A] (lets `infer` draw per-sample noise).

    The head's conditioning (flow-time MLP, FiLM) of all num_steps flow times runs before the loop as one
    batched pass of [num_steps * B] rows; the loop runs only the head's convolutions (at batch 1 on a GPU the
    head is bound by its number of kernels, and those layers would otherwise run at every step).
    """
    num_steps = model.config.num_sampling_steps if num_steps is None else num_steps
    cond = model.apply(params, obs, spec, False, method="encode")
    B = cond.shape[0]
    taus = jnp.repeat(euler_times(num_steps, x0.dtype), B)  # row s * B + b: step s, sample b
    films = model.apply(params, jnp.tile(cond, (num_steps, 1)), taus, method="head_conditioning")
    films = jax.tree.map(lambda a: a.reshape((num_steps, B) + a.shape[1:]), films)
    return euler_integrate(lambda x, tau, f: model.apply(params, f, x, method="velocity_from_conditioning"), x0,
                           num_steps, unroll_loops(model.config), per_step=films)
