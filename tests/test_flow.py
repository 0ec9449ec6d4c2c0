"""Rectified flow: convention, loss masking, the Euler integrator (float64), and a bimodal 1D target."""
import flax.linen as nn
import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from coil_jax.policy import COILPolicy, example_batch, flow, init_params, model_config
from coil_jax.policy.layers import time_embedding


def test_tau_is_beta_1p5_1():
    tau = np.asarray(jax.jit(flow.sample_tau, static_argnums=1)(jax.random.PRNGKey(0), (50_000,)))
    assert tau.min() >= 0 and tau.max() <= 1
    # Beta(1.5, 1): mean 0.6, P(tau < 0.5) = 0.5^1.5.
    assert abs(tau.mean() - 0.6) < 5e-3
    assert abs((tau < 0.5).mean() - 0.5 ** 1.5) < 1e-2


@pytest.mark.parametrize("a,b", [(1.5, 1.0), (1.0, 1.5), (1.0, 1.0), (2.0, 3.0)])
def test_tau_follows_the_beta_cdf_and_the_closed_forms_have_no_loop(a, b):
    """Every branch of sample_tau against the Beta(a, b) CDF (float64 quadrature of the density): the
    Kolmogorov-Smirnov distance of 20,000 draws stays below its 0.1% critical value (1.95 / sqrt(n)). With a or
    b = 1 the sampler lowers for a GPU without a while loop (jax.random.beta's rejection loop waits for the host
    at every trip there)."""
    from jax import export
    from math import lgamma

    n = 20_000
    tau = np.sort(np.asarray(flow.sample_tau(jax.random.PRNGKey(3), (n,), a, b), np.float64))
    grid = np.linspace(0.0, 1.0, 200_001)
    x = 0.5 * (grid[1:] + grid[:-1])
    dens = np.exp((a - 1) * np.log(x) + (b - 1) * np.log1p(-x) + lgamma(a + b) - lgamma(a) - lgamma(b))
    cdf = np.interp(tau, grid, np.concatenate([[0.0], np.cumsum(dens) * (grid[1] - grid[0])]))
    emp_hi, emp_lo = np.arange(1, n + 1) / n, np.arange(n) / n
    ks = max(np.max(emp_hi - cdf), np.max(cdf - emp_lo))
    assert ks < 1.95 / np.sqrt(n), (a, b, ks)
    lowered = export.export(jax.jit(lambda k: flow.sample_tau(k, (8,), a, b)), platforms=["cuda"])(
        jax.random.PRNGKey(0)).mlir_module()
    assert ("stablehlo.while" in lowered) == (a != 1.0 and b != 1.0)


def test_exact_velocity_has_zero_loss():
    # For a point-mass target A^1 = a, the true field is v(x, tau) = (a - x) / (1 - tau): the paper's convention
    # A^tau = (1 - tau) A^0 + tau A^1 with target A^1 - A^0. Any sign/direction mix-up gives a large loss.
    a = jnp.full((64, 4, 2), 0.7)
    exact = lambda x, tau: (a - x) / (1.0 - tau)[:, None, None]  # noqa: E731
    wrong = lambda x, tau: (x - a) / (1.0 - tau)[:, None, None]  # noqa: E731
    fm = jax.jit(lambda key: (flow.flow_matching_loss(exact, a, key)[0], flow.flow_matching_loss(wrong, a, key)[0]))
    loss, loss_wrong = fm(jax.random.PRNGKey(0))
    assert float(loss) < 1e-8
    assert float(loss_wrong) > 1.0


def test_action_mask_ignores_padded_chunk_steps():
    rng = jax.random.PRNGKey(1)
    actions = jax.random.normal(rng, (8, 6, 3))
    mask = jnp.arange(6)[None, :] < jnp.array([6, 3, 1, 4, 6, 2, 5, 6])[:, None]  # [B, Ta]
    v = lambda x, tau: 0.5 * x  # noqa: E731
    garbage = jnp.where(mask[..., None], actions, 1e3)
    fm = jax.jit(lambda a, m: flow.flow_matching_loss(v, a, rng, m)[0])
    np.testing.assert_allclose(fm(garbage, mask), fm(actions, mask), rtol=1e-6)
    assert float(fm(garbage, jnp.ones_like(mask))) > 1e3  # unmasked, the garbage counts


def test_euler_integrator_float64_against_recursion_and_analytic():
    # dx/dtau = lam x + tau: x(1) = e^lam x0 + (e^lam - 1 - lam) / lam^2.
    lam = -1.3
    x0 = np.array([[0.5], [-2.0], [3.0]])
    analytic = np.exp(lam) * x0 + (np.exp(lam) - 1 - lam) / lam ** 2
    errors = []
    with jax.enable_x64(True):
        for n in (16, 256):
            v = lambda x, tau: lam * x + tau[:, None]  # noqa: E731
            got = np.asarray(flow.euler_integrate(v, jnp.asarray(x0, jnp.float64), n))
            assert got.dtype == np.float64
            x, h = x0.copy(), 1.0 / n
            for i in range(n):  # explicit Euler recursion, float64
                x = x + h * (lam * x + i * h)
            np.testing.assert_allclose(got, x, rtol=0, atol=1e-13)
            errors.append(np.max(np.abs(got - analytic)))
    assert errors[0] < 0.1
    assert 12 < errors[0] / errors[1] < 20  # first order: 16x the steps, ~16x less error


class _VelocityMLP(nn.Module):
    @nn.compact
    def __call__(self, x, tau):
        h = jnp.concatenate([x, time_embedding(tau, 32)], axis=-1)
        for _ in range(3):
            h = nn.gelu(nn.Dense(128)(h))
        return nn.Dense(1)(h)


def test_sampler_recovers_bimodal_distribution():
    """Mixture of N(-1, 0.1^2) and N(+1, 0.1^2): both modes get 35-65% mass, mode means within 0.1."""
    net = _VelocityMLP()
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, 1)), jnp.zeros((1,)))
    opt = optax.adam(2e-3)

    def data(key, n):
        k1, k2 = jax.random.split(key)
        sign = jnp.where(jax.random.bernoulli(k1, 0.5, (n, 1)), 1.0, -1.0)
        return sign + 0.1 * jax.random.normal(k2, (n, 1))

    def step(carry, key):
        params, opt_state = carry
        k_data, k_loss = jax.random.split(key)
        a1 = data(k_data, 512)
        loss, grads = jax.value_and_grad(
            lambda p: flow.flow_matching_loss(lambda x, t: net.apply(p, x, t), a1, k_loss)[0])(params)
        updates, opt_state = opt.update(grads, opt_state)
        return (optax.apply_updates(params, updates), opt_state), loss

    @jax.jit
    def train(params):
        keys = jax.random.split(jax.random.PRNGKey(1), 1500)
        (params, _), losses = jax.lax.scan(step, (params, opt.init(params)), keys)
        return params, losses

    params, losses = train(params)
    assert float(losses[-100:].mean()) < float(losses[:100].mean())

    x0 = jax.random.normal(jax.random.PRNGKey(2), (2000, 1))
    samples = np.asarray(jax.jit(lambda p: flow.euler_integrate(lambda x, t: net.apply(p, x, t), x0, 16))(params))[:, 0]
    pos, neg = samples[samples > 0], samples[samples <= 0]
    assert 0.35 < len(pos) / len(samples) < 0.65
    assert abs(pos.mean() - 1.0) < 0.1 and abs(neg.mean() + 1.0) < 0.1
    assert np.mean(np.abs(np.abs(samples) - 1.0) < 0.3) > 0.9  # little mass between the modes


@pytest.fixture(scope="module")
def tiny():
    config = model_config("tiny")
    batch = example_batch(config, B=2, N=64, H=4, K=2)
    return config, COILPolicy(config), init_params(config, jax.random.PRNGKey(0), batch), batch


def test_policy_loss_matches_generic_loss_and_has_gradients(tiny):
    config, model, params, (obs, spec, actions) = tiny
    rng = jax.random.PRNGKey(4)
    mask = jnp.array([[True] * 8, [True] * 5 + [False] * 3])

    @jax.jit
    def run(params):
        loss_fn = lambda p: flow.loss(model, p, obs, spec, actions, rng, mask)  # noqa: E731
        (l, _), g = jax.value_and_grad(loss_fn, has_aux=True)(params)
        cond = model.apply(params, obs, spec, method="encode")
        ref, _ = flow.flow_matching_loss(lambda x, t: model.apply(params, cond, x, t, method="velocity"),
                                         actions, rng, mask, (1.5, 1.0))
        return l, ref, g

    l, ref, g = run(params)
    np.testing.assert_allclose(l, ref, rtol=1e-6)
    norms = {k: float(optax.tree.norm(v)) for k, v in g["params"].items()}
    assert all(np.isfinite(list(norms.values())))
    # Every part of the model gets gradient: encoders, transformer and head.
    for name in ("c_encoder", "u_encoder", "x_encoder", "st_layers_0", "current_embed", "head"):
        assert norms[name] > 0, name


def _primitives(jaxpr):
    """Names of all primitives in a jaxpr, nested jaxprs included."""
    names = []
    for eqn in jaxpr.eqns:
        names.append(eqn.primitive.name)
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            names += _primitives(sub)
    return names


def test_sampler_runs_encoder_and_head_conditioning_once_and_convolutions_per_step(tiny, monkeypatch):
    config, model, params, (obs, spec, _) = tiny
    calls = {"encode": 0, "head_conditioning": 0, "velocity_from_conditioning": 0, "velocity": 0}
    for name in calls:
        orig = getattr(COILPolicy, name)

        def counted(self, *a, _orig=orig, _name=name, **k):
            calls[_name] += 1
            return _orig(self, *a, **k)

        monkeypatch.setattr(COILPolicy, name, counted)
    jaxpr = jax.make_jaxpr(lambda p, o, s, r: flow.sample(model, p, o, s, r, num_steps=16))(
        params, obs, spec, jax.random.PRNGKey(0)).jaxpr
    # One trace each: encode and the head's conditioning of all 16 steps outside, its convolutions in the loop body.
    assert calls == {"encode": 1, "head_conditioning": 1, "velocity_from_conditioning": 1, "velocity": 0}
    # The Euler loop is the top-level loop whose body holds the UNet's convolutions (matmuls: unet.Conv1d);
    # the encoder (kNN top_k, the FPS loop, attention softmax) must not be inside it.
    inner = lambda e: [n for sub in jax.extend.core.jaxprs_in_params(e.params) for n in _primitives(sub)]  # noqa: E731
    euler = [e for e in jaxpr.eqns if e.primitive.name in ("scan", "while") and "dot_general" in inner(e)]
    assert len(euler) == 1
    body = inner(euler[0])
    assert "top_k" not in body and "while" not in body and "scan" not in body and "reduce_max" not in body
    # One matmul per convolution (3D kernels) and none of the Dense layers (time MLP, FiLM: 2D kernels).
    head = jax.tree.leaves(params["params"]["head"])
    assert body.count("dot_general") == sum(w.ndim == 3 for w in head)
    outside = [n for e in jaxpr.eqns if e is not euler[0] for n in [e.primitive.name] + inner(e)]
    assert outside.count("top_k") == 1  # the encoder ran once, before the loop


@pytest.mark.parametrize("unroll", [False, True])
def test_sampler_matches_an_euler_loop_over_the_velocity(tiny, unroll):
    """sample_from_noise (films of all steps in one pass, then the loop) equals x += dt velocity(cond, x, i dt)
    stepped here, rolled or unrolled."""
    config, _, params, (obs, spec, _) = tiny
    c = config.copy_and_resolve_references()
    c.unroll_loops = unroll
    model = COILPolicy(c)
    n, B = 4, obs.points.shape[0]
    x0 = jax.random.normal(jax.random.PRNGKey(6), (B, c.action_horizon, c.action_dim))
    got = jax.jit(lambda p, o, s, x: flow.sample_from_noise(model, p, o, s, x, n))(params, obs, spec, x0)
    cond = model.apply(params, obs, spec, method="encode")
    velocity = jax.jit(lambda x, tau: model.apply(params, cond, x, tau, method="velocity"))
    x = np.asarray(x0)
    for i in range(n):
        x = x + (1.0 / n) * np.asarray(velocity(jnp.asarray(x), jnp.full((B,), i / n, jnp.float32)))
    np.testing.assert_allclose(np.asarray(got), x, rtol=1e-5, atol=1e-5)
