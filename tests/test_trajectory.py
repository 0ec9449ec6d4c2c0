"""Bezier through waypoints (C1, numpy reference) and SLERP (float64 numpy reference)."""
import jax
import jax.numpy as jnp
import numpy as np

from coil_jax.data import trajectory as tr

jax.config.update("jax_enable_x64", False)


def np_curve(points, s):
    """Independent float64 reference: non-uniform Catmull-Rom Hermite form, zero end tangents."""
    p = np.asarray(points, np.float64)
    n = len(p)
    chord = np.linalg.norm(np.diff(p, axis=0), axis=1)
    k = np.concatenate([[0.0], np.cumsum(chord)]) / chord.sum()
    m = np.zeros_like(p)
    for i in range(1, n - 1):
        m[i] = (p[i + 1] - p[i - 1]) / (k[i + 1] - k[i - 1])
    i = min(np.searchsorted(k, s, side="right") - 1, n - 2)
    h = k[i + 1] - k[i]
    u = (s - k[i]) / h
    h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
    return h00 * p[i] + h10 * h * m[i] + h01 * p[i + 1] + h11 * h * m[i + 1], k


def test_bezier_passes_through_waypoints_and_matches_reference():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.5, 0.5, size=(3, 5, 3)).astype(np.float32)
    nv = np.array([5, 3, 2], np.int32)
    pts[1, 3:] = 99.0  # padding must be ignored
    knots, ctrl = tr.bezier_through(jnp.asarray(pts), jnp.asarray(nv))
    for b in range(3):
        ref_k = np_curve(pts[b, :nv[b]], 0.0)[1]
        np.testing.assert_allclose(np.asarray(knots[b, :nv[b]]), ref_k, atol=1e-6)
        for i in range(nv[b]):
            pos, _ = tr.bezier_eval(knots[b], ctrl[b], jnp.float32(ref_k[i]))
            np.testing.assert_allclose(np.asarray(pos), pts[b, i], atol=1e-5)
        for s in np.linspace(0, 1, 37):
            pos, _ = tr.bezier_eval(knots[b], ctrl[b], jnp.float32(s))
            np.testing.assert_allclose(np.asarray(pos), np_curve(pts[b, :nv[b]], s)[0], atol=1e-5)


def test_bezier_is_c1_and_starts_stops_at_rest():
    rng = np.random.default_rng(1)
    pts = jnp.asarray(rng.uniform(-0.5, 0.5, size=(4, 3)).astype(np.float32))
    knots, ctrl = tr.bezier_through(pts, jnp.int32(4))
    f = lambda s: tr.bezier_eval(knots, ctrl, s)
    for k in np.asarray(knots)[1:-1]:
        _, v_left = f(jnp.float32(k - 1e-4))
        _, v_right = f(jnp.float32(k + 1e-4))
        np.testing.assert_allclose(np.asarray(v_left), np.asarray(v_right), rtol=2e-2, atol=2e-2)
    # Analytic derivative agrees with finite differences inside a segment.
    s = jnp.float32(0.5 * (knots[1] + knots[2]))
    fd = (f(s + 1e-3)[0] - f(s - 1e-3)[0]) / 2e-3
    np.testing.assert_allclose(np.asarray(f(s)[1]), np.asarray(fd), rtol=1e-2, atol=1e-2)
    assert np.allclose(np.asarray(f(jnp.float32(0.0))[1]), 0, atol=1e-5)
    assert np.allclose(np.asarray(f(jnp.float32(1.0))[1]), 0, atol=1e-5)
    # A kinked curve would have a corner: the left/right velocity test above must be able to fail.
    _, v_a = f(jnp.float32(knots[1] - 1e-4))
    assert np.linalg.norm(np.asarray(v_a)) > 0.1


def np_slerp(q0, q1, t):
    """float64 reference via exp/log: q0 * (q0^-1 q1)^t on the short arc."""
    q0, q1 = np.asarray(q0, np.float64), np.asarray(q1, np.float64)
    q0, q1 = q0 / np.linalg.norm(q0), q1 / np.linalg.norm(q1)
    if np.dot(q0, q1) < 0:
        q1 = -q1

    def mul(a, b):
        w1, x1, y1, z1 = a
        w2, x2, y2, z2 = b
        return np.array([w1*w2 - x1*x2 - y1*y2 - z1*z2, w1*x2 + x1*w2 + y1*z2 - z1*y2,
                         w1*y2 - x1*z2 + y1*w2 + z1*x2, w1*z2 + x1*y2 - y1*x2 + z1*w2])

    d = mul(q0 * np.array([1, -1, -1, -1]), q1)
    ang = 2 * np.arctan2(np.linalg.norm(d[1:]), d[0])
    axis = d[1:] / max(np.linalg.norm(d[1:]), 1e-300)
    p = np.concatenate([[np.cos(t * ang / 2)], axis * np.sin(t * ang / 2)])
    return mul(q0, p)


def test_slerp_matches_float64_reference():
    rng = np.random.default_rng(2)
    q0 = rng.normal(size=(64, 4))
    q1 = rng.normal(size=(64, 4))
    q1[:8] = q0[:8] + 1e-6 * rng.normal(size=(8, 4))   # nearly identical
    q1[8:16] = -q0[8:16] + 0.3 * rng.normal(size=(8, 4))  # opposite hemisphere: must take the short arc
    t = rng.uniform(size=64)
    got = np.asarray(tr.slerp(jnp.asarray(q0, jnp.float32), jnp.asarray(q1, jnp.float32),
                              jnp.asarray(t, jnp.float32)))
    for i in range(64):
        ref = np_slerp(q0[i], q1[i], t[i])
        assert min(np.abs(got[i] - ref).max(), np.abs(got[i] + ref).max()) < 2e-5, i
    # Endpoints.
    e0 = np.asarray(tr.slerp(jnp.asarray(q0[20:21], jnp.float32), jnp.asarray(q1[20:21], jnp.float32),
                             jnp.zeros(1)))
    np.testing.assert_allclose(e0[0], q0[20] / np.linalg.norm(q0[20]), atol=1e-6)


def test_quaternion_helpers_round_trip():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(32, 4)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1])
    r = tr.quat_to_mat(jnp.asarray(q))
    np.testing.assert_allclose(np.asarray(jnp.einsum("bij,bkj->bik", r, r)), np.broadcast_to(np.eye(3), r.shape),
                               atol=1e-5)
    np.testing.assert_allclose(np.asarray(tr.mat_to_quat(r)), q, atol=1e-5)
    v = rng.normal(size=(32, 3)).astype(np.float32)
    qv = np.concatenate([np.zeros((32, 1)), v], 1).astype(np.float32)
    rot = tr.quat_mul(tr.quat_mul(jnp.asarray(q), jnp.asarray(qv)), tr.quat_conj(jnp.asarray(q)))[:, 1:]
    np.testing.assert_allclose(np.asarray(tr.rotate(jnp.asarray(q), jnp.asarray(v))), np.asarray(rot), atol=1e-5)
    aa = tr.axis_angle_to_quat(jnp.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(np.asarray(tr.rotate(aa, jnp.array([1.0, 0, 0]))), [0, 1, 0], atol=1e-6)
