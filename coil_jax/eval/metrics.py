"""Evaluation metrics: success rate with a Wilson 95% interval, and the spec tracking error.

Tracking error (one episode), the paper's "distance between the specified target positions of the keypoints
and the executed object motions", made precise:

    c [H, K, 3]  the spec's targets (step j, keypoint k), base frame, m;
    x [T, K, 3]  the executed (ground-truth) trajectory of each keypoint over the episode's T control steps.

  For each keypoint k, steps are matched to times *in order* (greedy, monotone in time):
      t_{-1}(k) = 0
      t_j(k)    = argmin_{t >= t_{j-1}(k)} || c_{j,k} - x_{t,k} ||      (first minimiser on ties)
      e_{j,k}   = || c_{j,k} - x_{t_j(k),k} ||
  and the episode's error is the mean over steps and keypoints:
      TE = (1 / K) sum_k (1 / H) sum_j e_{j,k}.
  Matching in order means an execution that visits the targets backwards, or skips a target and never
  returns to it, is charged for it; an execution that passes every target in order scores ~0 whatever its
  speed. The search starts at t_{j-1} (not t_{j-1} + 1), so several steps may match one time (a spec with
  repeated targets, e.g. a keypoint that stays still, scores 0 when it stays still).

The table reports the mean of TE over *successful* episodes (as in the paper's ablation table).

Progress (one episode; graded, for every episode, successful or not): the share of the spec's targets of
*moving* keypoints that the execution reached, in order, within PROGRESS_TOL:
      moving(k)  = || c_{H-1,k} - c_{0,k} || > MOVE_TOL          (keypoints the spec asks to move)
      P = #{(j, k) : j >= 1, moving(k), e_{j,k} < PROGRESS_TOL} / #{(j, k) : j >= 1, moving(k)}
with e from the in-order matching above (NaN when no keypoint moves). Its reference is the progress of
holding still (x_t = c_0 for every t: e_{j,k} = || c_{j,k} - c_{0,k} ||), the credit a policy gets for
targets that lie near the start: a policy has made progress where P is well above it.

Success rate: k successes of n episodes, 95% Wilson score interval
      centre = (p + z^2 / 2n) / (1 + z^2 / n),  half = z / (1 + z^2 / n) * sqrt(p (1 - p) / n + z^2 / 4n^2),
with p = k / n and z = 1.959964 (two-sided 95%).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

Z95 = 1.959963984540054
PROGRESS_TOL = 0.03  # m: a target counts as reached within this distance (progress)
MOVE_TOL = 0.02  # m: a keypoint whose last target is farther than this from its first one "moves"


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """(low, high) Wilson score interval of a binomial proportion; n = 0 gives (0, 1)."""
    successes, n = int(successes), int(n)
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"successes/n: expected 0 <= successes <= n, got successes={successes}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    lo, hi = max(0.0, centre - half), min(1.0, centre + half)
    # Analytically lo = 0 at k = 0 and hi = 1 at k = n; keep rounding from excluding p itself.
    return (0.0 if successes == 0 else lo), (1.0 if successes == n else hi)


def ordered_match(targets: jax.Array, executed: jax.Array, step_mask: jax.Array | None = None,
                  time_mask: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Greedy in-order matching of spec steps to executed times, per keypoint (module docstring).

    targets [H, K, 3], executed [T, K, 3]; step_mask [H] bool (padded steps are skipped: they neither match
    nor move t_{j-1}); time_mask [T] bool (valid executed frames, e.g. before the episode ended).
    Returns (errors [H, K] distances e_{j,k} (0 at masked steps), times [H, K] int32 matched t_j(k)).
    """
    h, k, _ = targets.shape
    t_len = executed.shape[0]
    step_mask = jnp.ones(h, bool) if step_mask is None else jnp.asarray(step_mask, bool)
    time_mask = jnp.ones(t_len, bool) if time_mask is None else jnp.asarray(time_mask, bool)
    dist = jnp.linalg.norm(targets[:, None] - executed[None], axis=-1)  # [H, T, K]
    times = jnp.arange(t_len)

    def body(t_prev, xs):
        d, valid = xs  # d [T, K]
        allowed = (times[:, None] >= t_prev[None]) & time_mask[:, None]
        d_allowed = jnp.where(allowed, d, jnp.inf)
        t_j = jnp.argmin(d_allowed, axis=0).astype(jnp.int32)
        e_j = jnp.min(d_allowed, axis=0)
        t_next = jnp.where(valid, t_j, t_prev)
        return t_next, (jnp.where(valid, e_j, 0.0), jnp.where(valid, t_j, t_prev))

    _, (err, t_match) = jax.lax.scan(body, jnp.zeros(k, jnp.int32), (dist, step_mask))
    return err, t_match


def tracking_error(targets: jax.Array, executed: jax.Array, step_mask: jax.Array | None = None,
                   keypoint_mask: jax.Array | None = None, time_mask: jax.Array | None = None) -> jax.Array:
    """TE of one episode (module docstring), [] in metres. Shapes as `ordered_match`; keypoint_mask [K]."""
    h, k, _ = targets.shape
    step_mask = jnp.ones(h, bool) if step_mask is None else jnp.asarray(step_mask, bool)
    keypoint_mask = jnp.ones(k, bool) if keypoint_mask is None else jnp.asarray(keypoint_mask, bool)
    err, _ = ordered_match(targets, executed, step_mask, time_mask)
    per_kp = err.sum(0) / jnp.maximum(step_mask.sum(), 1)  # [K]
    return jnp.sum(jnp.where(keypoint_mask, per_kp, 0.0)) / jnp.maximum(keypoint_mask.sum(), 1)


def progress(targets: jax.Array, executed: jax.Array, step_mask: jax.Array | None = None,
             keypoint_mask: jax.Array | None = None, time_mask: jax.Array | None = None,
             tol: float = PROGRESS_TOL, move_tol: float = MOVE_TOL) -> tuple[jax.Array, jax.Array]:
    """(P, P_hold) of one episode (module docstring), [] each, NaN when no valid keypoint moves.

    Shapes as `tracking_error`. P_hold is the progress of an execution that holds every keypoint at c_0."""
    h, k, _ = targets.shape
    step_mask = jnp.ones(h, bool) if step_mask is None else jnp.asarray(step_mask, bool)
    keypoint_mask = jnp.ones(k, bool) if keypoint_mask is None else jnp.asarray(keypoint_mask, bool)
    last = jnp.max(jnp.where(step_mask, jnp.arange(h), 0))
    moving = keypoint_mask & (jnp.linalg.norm(targets[last] - targets[0], axis=-1) > move_tol)  # [K]
    counted = (step_mask & (jnp.arange(h) >= 1))[:, None] & moving[None]  # [H, K]
    n = counted.sum()

    def share(err):
        return jnp.where(n > 0, jnp.sum(counted & (err < tol)) / jnp.maximum(n, 1), jnp.nan)

    err, _ = ordered_match(targets, executed, step_mask, time_mask)
    return share(err), share(jnp.linalg.norm(targets - targets[:1], axis=-1))


# Batched over episodes: targets [E, H, K, 3], executed [E, T, K, 3], masks [E, ...].
tracking_error_batch = jax.jit(jax.vmap(tracking_error))
progress_batch = jax.jit(jax.vmap(progress))


def _median_or_none(v: np.ndarray):
    return float(np.median(v)) if v.size else None


GRASP_YAW_ALIGNED_DEG = 30.0
GRASP_UNTURNED_DEG = 10.0


def grasp_yaw_split(grasp_tilt, lifted, threshold_deg: float = GRASP_YAW_ALIGNED_DEG, grasp_turn=None,
                    start_tilt=None) -> dict:
    """How a grasp's yaw bears on the lift: of the episodes whose gripper closed near the task object.

    grasp_tilt [E] deg (`tasks` part: at the first closing near the object, the angle between the closing
    axis and the object's cross-section; NaN where the gripper never closed near it), lifted [E] bool.
    Returns dict: threshold_deg; closed (episodes with a finite tilt); aligned / aligned_lifted (tilt <
    threshold: closings across the object, and how many of them lifted it); crossed / crossed_lifted (the
    rest); median_deg (of the finite tilts; None if none: a random yaw about a vertical axis gives 45).
    With grasp_turn / start_tilt [E] deg (the `tasks` parts, finite where grasp_tilt is): unturned (closings
    whose closing axis had turned less than GRASP_UNTURNED_DEG from the start's), turn_median_deg and
    start_tilt_median_deg (None if no closing): a hand that does not turn has grasp_tilt ~ start_tilt.
    """
    t = np.asarray(grasp_tilt, np.float64).reshape(-1)
    up = np.asarray(lifted, bool).reshape(-1)
    if up.shape != t.shape:
        raise ValueError(f"lifted: expected shape {t.shape} (one per episode, as grasp_tilt), got {up.shape}")
    if not 0.0 < threshold_deg < 90.0:
        raise ValueError(f"threshold_deg must be in (0, 90), got {threshold_deg}")
    closed = np.isfinite(t)
    aligned = closed & (t < threshold_deg)
    crossed = closed & ~aligned
    out = {"threshold_deg": float(threshold_deg), "closed": int(closed.sum()),
           "aligned": int(aligned.sum()), "aligned_lifted": int((aligned & up).sum()),
           "crossed": int(crossed.sum()), "crossed_lifted": int((crossed & up).sum()),
           "median_deg": _median_or_none(t[closed])}
    def at_closings(name, v):
        v = np.asarray(v, np.float64).reshape(-1)
        if v.shape != t.shape:
            raise ValueError(f"{name}: expected shape {t.shape} (one per episode, as grasp_tilt), got {v.shape}")
        return v[closed & np.isfinite(v)]

    if grasp_turn is not None:
        turn = at_closings("grasp_turn", grasp_turn)
        out.update(turn_median_deg=_median_or_none(turn), unturned=int((turn < GRASP_UNTURNED_DEG).sum()))
    if start_tilt is not None:
        out["start_tilt_median_deg"] = _median_or_none(at_closings("start_tilt", start_tilt))
    return out


CARRY_NEAR_M = 0.05


def carry_split(lifted, success, carry_goal_dist, drop_goal_dist, near_m: float = CARRY_NEAR_M,
                held_at_end=None) -> dict:
    """Where the lifted task objects went: of the episodes whose object was lifted.

    lifted, success [E] bool; carry_goal_dist, drop_goal_dist [E] m (`tasks` parts: the object's smallest
    horizontal distance from its goal while lifted, and that distance at its last lifted frame; NaN where it
    was never lifted). Returns dict: near_m; lifted, lifted_succeeded; carried (lifted and brought within
    near_m of the goal) and carried_succeeded; dropped_near (of the carried, those whose last lifted frame was
    still within near_m: set down at the goal); carry_median_m and drop_median_m over the lifted episodes that
    failed (None if none): a lifted object that failed with a small carry distance reached its goal and was
    lost there; one with a large carry distance never got there. With held_at_end [E] bool (`tasks` part: the
    fingers still closed on the object at the last frame), also held_at_end: the lifted episodes that failed
    with the object still in the hand (out of time, not dropped).
    """
    up = np.asarray(lifted, bool).reshape(-1)
    shape = up.shape
    arrays = {}
    named = [("success", success), ("carry_goal_dist", carry_goal_dist), ("drop_goal_dist", drop_goal_dist)]
    for name, v in named + ([("held_at_end", held_at_end)] if held_at_end is not None else []):
        arrays[name] = np.asarray(v, bool if name in ("success", "held_at_end") else np.float64).reshape(-1)
        if arrays[name].shape != shape:
            raise ValueError(f"{name}: expected shape {shape} (one per episode, as lifted), got {arrays[name].shape}")
    if not near_m > 0.0:
        raise ValueError(f"near_m must be > 0 (m), got {near_m}")
    ok, carry, drop = arrays["success"], arrays["carry_goal_dist"], arrays["drop_goal_dist"]
    carried = up & (carry < near_m)  # NaN compares False: never lifted is never carried
    failed = up & ~ok
    out = {"near_m": float(near_m), "lifted": int(up.sum()), "lifted_succeeded": int((up & ok).sum()),
           "carried": int(carried.sum()), "carried_succeeded": int((carried & ok).sum()),
           "dropped_near": int((carried & (drop < near_m)).sum()),
           "carry_median_m": _median_or_none(carry[failed & np.isfinite(carry)]),
           "drop_median_m": _median_or_none(drop[failed & np.isfinite(drop)])}
    if "held_at_end" in arrays:
        out["held_at_end"] = int((failed & arrays["held_at_end"]).sum())
    return out


def summarize(success, tracking_errors=None, progress=None, progress_hold=None) -> dict:
    """Table entry from per-episode results.

    success [E] bool; tracking_errors [E] float (m) or None; progress, progress_hold [E] float (`progress`,
    NaN where no keypoint moves) or None. Returns dict with n, successes, success_rate, ci95 (low, high),
    tracking_error (mean over successful episodes; None if none succeeded), tracking_error_std and, with
    progress, progress / progress_hold (means over *all* episodes with a moving keypoint; None if none).
    """
    s = np.asarray(success, bool).reshape(-1)
    n, k = int(s.size), int(s.sum())
    lo, hi = wilson_interval(k, n)
    out = {"n": n, "successes": k, "success_rate": (k / n) if n else 0.0, "ci95": [lo, hi],
           "tracking_error": None, "tracking_error_std": None}
    if tracking_errors is not None:
        te = np.asarray(tracking_errors, np.float64).reshape(-1)
        if te.shape != s.shape:
            raise ValueError(f"tracking_errors: expected shape {s.shape} (one per episode), got {te.shape}")
        if k:
            out["tracking_error"] = float(te[s].mean())
            out["tracking_error_std"] = float(te[s].std())
    for name, v in (("progress", progress), ("progress_hold", progress_hold)):
        if v is not None:
            v = np.asarray(v, np.float64).reshape(-1)
            if v.shape != s.shape:
                raise ValueError(f"{name}: expected shape {s.shape} (one per episode), got {v.shape}")
            out[name] = float(np.nanmean(v)) if np.isfinite(v).any() else None
    return out
