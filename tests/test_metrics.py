"""Metrics against brute-force float64 references."""
import itertools
import math

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", False)

from coil_jax.eval import metrics  # noqa: E402


def _ref_ordered(c, x, step_mask=None, time_mask=None):
    """Loop reference of the greedy in-order matching, float64."""
    c, x = np.asarray(c, np.float64), np.asarray(x, np.float64)
    h, k, _ = c.shape
    t_len = x.shape[0]
    step_mask = np.ones(h, bool) if step_mask is None else np.asarray(step_mask)
    time_mask = np.ones(t_len, bool) if time_mask is None else np.asarray(time_mask)
    err = np.zeros((h, k))
    times = np.zeros((h, k), int)
    for kk in range(k):
        t_prev = 0
        for j in range(h):
            if not step_mask[j]:
                times[j, kk] = t_prev
                continue
            best, best_t = np.inf, -1
            for t in range(t_prev, t_len):
                if not time_mask[t]:
                    continue
                d = math.sqrt(sum((c[j, kk, a] - x[t, kk, a]) ** 2 for a in range(3)))
                if d < best:
                    best, best_t = d, t
            err[j, kk], times[j, kk] = best, best_t
            t_prev = best_t
    return err, times


def _exhaustive_greedy(c, x):
    """Exhaustive definition check: for each step, enumerate all t >= previous and take the first min."""
    h, k, _ = c.shape
    out = []
    for kk in range(k):
        t_prev, tot = 0, 0.0
        for j in range(h):
            cands = [(np.linalg.norm(c[j, kk] - x[t, kk]), t) for t in range(t_prev, len(x))]
            d, t_prev = min(cands)  # ties -> smallest t, as argmin
            tot += d
        out.append(tot / h)
    return float(np.mean(out))


def test_ordered_match_matches_loop_reference():
    rng = np.random.default_rng(0)
    for trial in range(20):
        h, k, t = rng.integers(2, 6), rng.integers(1, 4), rng.integers(3, 12)
        c = rng.normal(size=(h, k, 3))
        x = rng.normal(size=(t, k, 3))
        sm = rng.random(h) < 0.8
        tm = rng.random(t) < 0.9
        tm[0] = True
        err, times = metrics.ordered_match(c.astype(np.float32), x.astype(np.float32), sm, tm)
        ref_err, ref_t = _ref_ordered(c, x, sm, tm)
        np.testing.assert_allclose(np.asarray(err), np.where(sm[:, None], ref_err, 0.0), atol=1e-5)
        np.testing.assert_array_equal(np.asarray(times)[sm], ref_t[sm])
        te = float(metrics.tracking_error(c, x, sm, None, tm))
        ref = np.where(sm[:, None], ref_err, 0).sum(0).mean() / sm.sum() if sm.any() else 0.0
        assert te == pytest.approx(ref, abs=1e-5)


def test_tracking_error_matches_exhaustive_on_tiny_inputs():
    rng = np.random.default_rng(1)
    for _ in range(10):
        c = rng.normal(size=(3, 2, 3))
        x = rng.normal(size=(5, 2, 3))
        assert float(metrics.tracking_error(c, x)) == pytest.approx(_exhaustive_greedy(c, x), abs=1e-5)


def test_order_matters_and_exact_path_scores_zero():
    # A keypoint moving along x through 0, 1, 2: a spec 0 -> 1 -> 2 is followed exactly...
    x = np.zeros((3, 1, 3))
    x[:, 0, 0] = [0.0, 1.0, 2.0]
    fwd = np.zeros((3, 1, 3))
    fwd[:, 0, 0] = [0.0, 1.0, 2.0]
    assert float(metrics.tracking_error(fwd, x)) == pytest.approx(0.0, abs=1e-7)
    # ...but the reversed spec 2 -> 1 -> 0 matches step 0 at t=2 and can never go back: errors 0, 1, 2.
    rev = fwd[::-1].copy()
    assert float(metrics.tracking_error(rev, x)) == pytest.approx(1.0, abs=1e-6)
    # A stationary keypoint with repeated targets scores 0 (steps may share a time).
    still = np.zeros((4, 1, 3))
    assert float(metrics.tracking_error(still, np.zeros((6, 1, 3)))) == pytest.approx(0.0, abs=1e-7)


def test_keypoint_mask_and_batch():
    rng = np.random.default_rng(2)
    c = rng.normal(size=(2, 4, 3, 3)).astype(np.float32)
    x = rng.normal(size=(2, 7, 3, 3)).astype(np.float32)
    km = np.array([[True, True, False], [True, False, False]])
    sm = np.ones((2, 4), bool)
    tm = np.ones((2, 7), bool)
    te = np.asarray(metrics.tracking_error_batch(c, x, sm, km, tm))
    for e in range(2):
        err, _ = _ref_ordered(c[e], x[e])
        assert te[e] == pytest.approx(err.mean(0)[km[e]].mean(), abs=1e-5)


def _ref_progress(c, x, step_mask, keypoint_mask, tol=metrics.PROGRESS_TOL, move_tol=metrics.MOVE_TOL):
    """Loop reference of `metrics.progress`'s P (module docstring), float64; None when no keypoint moves."""
    err, _ = _ref_ordered(c, x, step_mask)
    last = max(j for j in range(len(step_mask)) if step_mask[j]) if step_mask.any() else 0
    hit = tot = 0
    for kk in range(c.shape[1]):
        if not keypoint_mask[kk] or np.linalg.norm(c[last, kk] - c[0, kk]) <= move_tol:
            continue
        for j in range(1, c.shape[0]):
            if step_mask[j]:
                tot += 1
                hit += err[j, kk] < tol
    return hit / tot if tot else None


def test_progress_matches_loop_reference_and_its_hold_still_reference():
    rng = np.random.default_rng(4)
    for trial in range(30):
        h, k, t = rng.integers(2, 7), rng.integers(1, 5), rng.integers(3, 15)
        # targets on a random walk (~3 cm steps) so that some are reached, some not, some keypoints still
        c = np.cumsum(rng.normal(scale=0.03, size=(h, k, 3)), axis=0)
        still = rng.random(k) < 0.3
        c[:, still] = c[:1, still]
        x = c[np.clip(np.sort(rng.integers(0, h, t)), 0, h - 1)] + rng.normal(scale=0.02, size=(t, k, 3))
        sm = rng.random(h) < 0.85
        sm[0] = True
        km = rng.random(k) < 0.8
        p, p_hold = (float(v) for v in metrics.progress(c.astype(np.float32), x.astype(np.float32), sm, km))
        ref = _ref_progress(c, x, sm, km)
        ref_hold = _ref_progress(c, np.repeat(c[:1], 3, 0), sm, km)
        if ref is None:
            assert math.isnan(p) and math.isnan(p_hold)
        else:
            assert p == pytest.approx(ref, abs=1e-6) and p_hold == pytest.approx(ref_hold, abs=1e-6)
    # an execution through every target scores 1, holding still 0 (targets 10 cm apart), a stalled one 1/3
    c = np.zeros((4, 1, 3))
    c[:, 0, 0] = [0.0, 0.1, 0.2, 0.3]
    assert [float(v) for v in metrics.progress(c, c)] == pytest.approx([1.0, 0.0])
    assert float(metrics.progress(c, c[:2])[0]) == pytest.approx(1 / 3)
    # batched, and the summary averages over all episodes with a moving keypoint (NaN ones skipped)
    pb, hb = metrics.progress_batch(np.stack([c, c]), np.stack([c, c]), np.ones((2, 4), bool), np.ones((2, 1), bool))
    assert np.asarray(pb).tolist() == [1.0, 1.0] and np.asarray(hb).tolist() == [0.0, 0.0]
    s = metrics.summarize([True, False, False], [0.01, 0.2, 0.3], [1.0, 0.5, np.nan], [0.0, 0.5, np.nan])
    assert s["progress"] == pytest.approx(0.75) and s["progress_hold"] == pytest.approx(0.25)
    assert metrics.summarize([False], [0.1], [np.nan], [np.nan])["progress"] is None
    with pytest.raises(ValueError, match="progress"):
        metrics.summarize([True, False], [0.0, 0.1], [1.0])


def _wilson_brute(k, n, z=metrics.Z95):
    """The Wilson interval is the set of p0 with |p - p0| <= z sqrt(p0 (1 - p0) / n): find it by scanning."""
    p = k / n
    grid = np.linspace(0, 1, 200001)
    inside = np.abs(p - grid) <= z * np.sqrt(grid * (1 - grid) / n) + 1e-15
    return grid[inside].min(), grid[inside].max()


@pytest.mark.parametrize("k,n", [(0, 10), (3, 10), (5, 10), (10, 10), (82, 100), (1, 1), (21, 100)])
def test_wilson_interval_against_score_test_inversion(k, n):
    lo, hi = metrics.wilson_interval(k, n)
    blo, bhi = _wilson_brute(k, n)
    assert lo == pytest.approx(blo, abs=2e-5)
    assert hi == pytest.approx(bhi, abs=2e-5)
    assert lo <= k / n <= hi


def test_wilson_errors_and_summary():
    with pytest.raises(ValueError, match="successes"):
        metrics.wilson_interval(5, 3)
    s = metrics.summarize([True, False, True, True], [0.01, 9.0, 0.03, 0.02])
    assert s["successes"] == 3 and s["n"] == 4
    assert s["tracking_error"] == pytest.approx(0.02)  # the failed episode's 9.0 is excluded
    assert metrics.summarize([False, False], [1.0, 2.0])["tracking_error"] is None


def test_grasp_yaw_split_counts_closings_by_yaw_and_lift():
    rng = np.random.default_rng(0)
    tilt = rng.uniform(0.0, 90.0, 200)
    tilt[rng.random(200) < 0.3] = np.nan                        # never closed near the object
    lifted = rng.random(200) < 0.5
    out = metrics.grasp_yaw_split(tilt, lifted)
    counts = {"closed": 0, "aligned": 0, "aligned_lifted": 0, "crossed": 0, "crossed_lifted": 0}
    for t, up in zip(tilt.tolist(), lifted.tolist()):
        if math.isnan(t):
            continue
        counts["closed"] += 1
        side = "aligned" if t < 30.0 else "crossed"
        counts[side] += 1
        counts[side + "_lifted"] += int(up)
    assert {k: out[k] for k in counts} == counts and out["threshold_deg"] == 30.0
    finite = sorted(t for t in tilt.tolist() if not math.isnan(t))
    n = len(finite)
    assert out["median_deg"] == pytest.approx(0.5 * (finite[(n - 1) // 2] + finite[n // 2]))
    assert metrics.grasp_yaw_split([np.nan, np.nan], [True, False])["median_deg"] is None
    # the turn and the start's tilt: medians over the closings, and how many turned < 10 deg
    turn = np.where(np.isnan(tilt), np.nan, rng.uniform(0.0, 40.0, 200))
    start = np.where(np.isnan(tilt), np.nan, rng.uniform(0.0, 90.0, 200))
    more = metrics.grasp_yaw_split(tilt, lifted, grasp_turn=turn, start_tilt=start)
    assert {k: more[k] for k in out} == out
    assert more["unturned"] == sum(1 for v in turn.tolist() if not math.isnan(v) and v < 10.0)
    assert more["turn_median_deg"] == pytest.approx(float(np.median(turn[~np.isnan(turn)])))
    assert more["start_tilt_median_deg"] == pytest.approx(float(np.median(start[~np.isnan(start)])))
    with pytest.raises(ValueError, match="grasp_turn: expected shape"):
        metrics.grasp_yaw_split(tilt, lifted, grasp_turn=turn[:5])
    with pytest.raises(ValueError, match="lifted: expected shape"):
        metrics.grasp_yaw_split(tilt, lifted[:3])
    with pytest.raises(ValueError, match="threshold_deg"):
        metrics.grasp_yaw_split(tilt, lifted, threshold_deg=90.0)


def test_carry_split_counts_lifted_objects_by_how_near_their_goal_they_came():
    rng = np.random.default_rng(1)
    n = 300
    lifted = rng.random(n) < 0.6
    success = lifted & (rng.random(n) < 0.3)
    carry = np.where(lifted, rng.uniform(0.0, 0.3, n), np.nan)   # NaN: never lifted
    drop = np.where(lifted, carry + rng.uniform(0.0, 0.2, n), np.nan)
    held = lifted & (rng.random(n) < 0.5)
    out = metrics.carry_split(lifted, success, carry, drop, held_at_end=held)
    assert out["held_at_end"] == sum(u and not o and h for u, o, h in zip(lifted, success, held)) > 0
    assert "held_at_end" not in metrics.carry_split(lifted, success, carry, drop)
    # counted episode by episode in plain Python
    want = {"lifted": 0, "lifted_succeeded": 0, "carried": 0, "carried_succeeded": 0, "dropped_near": 0}
    failed_carry, failed_drop = [], []
    for up, ok, c, d in zip(lifted.tolist(), success.tolist(), carry.tolist(), drop.tolist()):
        if not up:
            continue
        want["lifted"] += 1
        want["lifted_succeeded"] += ok
        if c < 0.05:
            want["carried"] += 1
            want["carried_succeeded"] += ok
            want["dropped_near"] += d < 0.05
        if not ok:
            failed_carry.append(c)
            failed_drop.append(d)
    assert {k: out[k] for k in want} == want and out["near_m"] == 0.05
    assert 0 < want["dropped_near"] < want["carried"]  # the draw exercises both sides
    assert out["carry_median_m"] == pytest.approx(float(np.median(failed_carry)))
    assert out["drop_median_m"] == pytest.approx(float(np.median(failed_drop)))
    none = metrics.carry_split([False, False], [False, False], [np.nan, np.nan], [np.nan, np.nan])
    assert none["lifted"] == 0 and none["carry_median_m"] is None and none["drop_median_m"] is None
    with pytest.raises(ValueError, match="drop_goal_dist: expected shape"):
        metrics.carry_split(lifted, success, carry, drop[:5])
    with pytest.raises(ValueError, match="held_at_end: expected shape"):
        metrics.carry_split(lifted, success, carry, drop, held_at_end=held[:3])
    with pytest.raises(ValueError, match="near_m"):
        metrics.carry_split(lifted, success, carry, drop, near_m=0.0)
