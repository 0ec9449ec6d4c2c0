"""Closed-loop evaluation of a trained policy in MJX on held-out objects.

    python -m experiments.evaluate --checkpoint=runs/default/checkpoints --task=sweeping \
        --granularity=sparse --episodes=100 [--num_envs=10] [--videos=0,3] [--out=runs/eval]

Episodes run batched (`num_envs` per compiled program); specs come from the scripted oracle's tracked
keypoints at the chosen granularity (coil_jax/eval/specs.py). Prints the table, writes
<out>/<task>_<granularity>.json (summary + per-episode results) and, with --videos, GIFs of the chosen
episodes (<out>/<task>_<granularity>_ep<i>.gif): the MuJoCo scene replayed offscreen (--video_camera) with the
specified flow (spec c, blue) and the executed flow (ground-truth keypoints, orange) drawn in
(coil_jax.data.render; a matplotlib plot when no OpenGL context can be created).
Under the table, each result's success had its episodes ended earlier (every 40th control step; the same
rollouts: the policy never sees the episode's length, so a shorter episode is a prefix of a longer one).
`--checkpoint=random` evaluates an untrained tiny policy (pipeline smoke test). `--tracker=perfect` replaces
the simulated tracker's noise with the true keypoint positions (or `--tracker=sigma_visible=0.01,...` sets
fields of coil_jax.eval.tracker.TrackerConfig); the JSON records the tracker used.
`--prepare=all` does everything but the policy's rollouts, beside a training run that is still going: it rolls
out the oracle into <out>/oracle_cache, then compiles the closed-loop rollout for the run's architecture (from
the config.json and norm_stats.json its checkpoint directory holds from the start; weights are not needed) into
the persistent compilation cache, so the same command without the flag, once a checkpoint exists, neither rolls
out the oracle nor compiles (scripts/device_pipeline.sh runs it during training). `--prepare=oracle` only rolls
out the oracle; `--prepare=compile` is `all` (the compile rolls out the oracle where none is stored).
"""
from __future__ import annotations

import json
import os

from absl import app, flags

from coil_jax import _platform
from coil_jax.eval import tasks as tasks_lib
from coil_jax.eval import tracker as tracker_lib

_CKPT = flags.DEFINE_string("checkpoint", None, "checkpoint directory (or 'random')", required=True)
_TASK = flags.DEFINE_enum("task", "sweeping", list(tasks_lib.TASKS), "evaluation task")
_GRAN = flags.DEFINE_string("granularity", "sparse", "sparse|medium|dense|sparse_real|medium_real|dense_real|all")
_EPISODES = flags.DEFINE_integer("episodes", 100, "episodes per granularity")
_NUM_ENVS = flags.DEFINE_integer("num_envs", 10, "episodes per compiled batch")
_SEED = flags.DEFINE_integer("seed", 0, "scene seed")
_OUT = flags.DEFINE_string("out", "runs/eval", "output directory")
_VIDEOS = flags.DEFINE_string("videos", "", "comma-separated episode indices to save as GIFs")
_VIDEO_CAMERA = flags.DEFINE_string("video_camera", "overview", "camera of the videos: overview, cam_left, cam_right")
_TRACKER = flags.DEFINE_string("tracker", "", tracker_lib.FLAG_HELP)
_LENGTH = flags.DEFINE_integer("episode_length", 0, "control steps per episode (0: the task's own length, "
                               "coil_jax.eval.tasks.TASK_DEFS); the oracle's specs are unaffected past its plan")
PREPARE_STAGES = ("", "all", "oracle", "compile")
_PREPARE = flags.DEFINE_enum("prepare", "", PREPARE_STAGES, "prepare the evaluation and exit (no checkpoint needed "
                             "yet: the run's config.json and norm_stats.json): 'oracle' rolls out the oracle, "
                             "'all' (or 'compile') rolls it out where none is stored "
                             "and compiles the policy's rollout")
_IMPL = flags.DEFINE_enum("impl", "jax", ["jax", "warp"], "physics backend: MJX's JAX code or MuJoCo Warp "
                          "(pip install '.[warp]')")


def random_policy(seed: int = 0, preset: str = "tiny"):
    """An untrained COIL policy with identity normalisation (coil_jax.policy.inference.random_policy)."""
    from coil_jax.policy.inference import random_policy as make

    return make(seed, preset)


def _run_config(checkpoint: str):
    """What the oracle's rollouts need of a policy without its weights: its training config (`.config`, for the
    observation settings; a checkpoint directory's config.json, written at the run's start)."""
    import types

    from coil_jax.train.checkpoints import load_config

    return random_policy() if checkpoint == "random" else types.SimpleNamespace(config=load_config(checkpoint))


def load(checkpoint: str, seed: int = 0, architecture_only: bool = False):
    """The policy to evaluate; with architecture_only, a checkpoint directory with no checkpoint yet (a
    training run's first minutes) gives its architecture with untrained weights (`--prepare`)."""
    from coil_jax.policy.inference import load_policy_or_random, untrained_policy

    try:
        return load_policy_or_random(checkpoint, seed)
    except FileNotFoundError:
        if not architecture_only:
            raise
        return untrained_policy(checkpoint, seed)


def format_table(rows: list[dict], title: str = "") -> str:
    head = (f"{'task':<13} {'granularity':<12} {'success':>9} {'95% CI':>15} {'track err (m)':>14} "
            f"{'progress':>9} {'(hold)':>7} {'reached':>8} {'gripped':>8} {'lifted':>7} {'aligned':>8} {'crossed':>8} "
            f"{'carried':>8} {'n':>4}")
    lines = ([title] if title else []) + [head, "-" * len(head)]
    pct = lambda v: "-" if v is None else f"{100 * v:.0f}%"
    for r in rows:
        te = "-" if r["tracking_error"] is None else f"{r['tracking_error']:.3f}"
        lo, hi = r["ci95"]
        parts = r.get("parts_mean") or {}  # results written before a diagnostic existed lack it: a dash
        # the hand's object: the tool in a task with one (sweeping: the brush), the task object otherwise
        tool = "tool_reached" in parts
        prefix = "tool" if tool else "object"
        reached, gripped, lifted = (parts.get(f"{prefix}_{k}") for k in ("reached", "gripped", "lifted"))
        yaw = r.get("tool_grasp_yaw") if tool else r.get("grasp_yaw")
        aligned, crossed = (("-", "-") if not yaw else
                            (f"{yaw['aligned_lifted']}/{yaw['aligned']}", f"{yaw['crossed_lifted']}/{yaw['crossed']}"))
        carry = r.get("carry")
        carried = "-" if not carry else f"{carry['carried_succeeded']}/{carry['carried']}"
        lines.append(f"{r['task']:<13} {r['granularity']:<12} {100 * r['success_rate']:>8.1f}% "
                     f"[{100 * lo:>5.1f}, {100 * hi:>5.1f}]% {te:>14} {pct(r.get('progress')):>9} "
                     f"{pct(r.get('progress_hold')):>7} {pct(reached):>8} {pct(gripped):>8} {pct(lifted):>7} "
                     f"{aligned:>8} {crossed:>8} {carried:>8} {r['n']:>4}")
    lines.append("track err: over successful episodes; progress: share of the moving keypoints' targets reached "
                 "in order within 3 cm, over all episodes (hold: the same for holding still); reached: episodes "
                 "whose TCP came within 2.5 cm of the surface of the hand's object (the tool in a task with one, "
                 "the task object otherwise; the same object for gripped, lifted, aligned and crossed); gripped: "
                 "episodes whose fingers, commanded closed there, stalled > 5 mm wider than commanded for >= 3 "
                 "frames; lifted: episodes whose object rose > 3 cm (reached, not gripped: never closed there or "
                 "closed on nothing; gripped, not lifted: lost or never raised; lifted, failed: a failed placement); "
                 "aligned / crossed: of the episodes whose gripper first closed near that object within / beyond "
                 "30 deg of its cross-section (grasp_tilt), lifted / all; carried: of the episodes whose lifted "
                 "object came within 5 cm (horizontally) of its goal while lifted, succeeded / all")
    return "\n".join(lines)


def format_by_step(rows: list[dict], every: int = 40) -> str:
    """One line per result: its success rate had the episodes ended at every `every`-th control step (and at
    the last), from the same rollouts (`summary.success_by_step`; results written before it: no line)."""
    lines = []
    for r in rows:
        by = r.get("success_by_step")
        if not by or not r["n"]:
            continue
        cells = [f"{t}: {100 * k / r['n']:.0f}%" for i, (t, k) in enumerate(zip(by["steps"], by["successes"]))
                 if t % every == 0 or i == len(by["steps"]) - 1]
        lines.append(f"{r['task']} {r['granularity']}: success had the episodes ended at step  " + "  ".join(cells))
    return "\n".join(lines)


def save_video(path: str, record: dict, env_index: int, fps: float | None = None, stride: int = 2, env=None,
               camera: str = "overview", ctrl_dt: float = 0.05, title: str = "") -> str:
    """GIF (or MP4) of one evaluated episode (coil_jax.data.render.render_eval_episode): the MuJoCo scene
    replayed from the records' qpos, with the specified flow (spec c, blue) and the executed flow (ground-truth
    keypoints, orange) drawn in, tracked keypoints as white rings. env: the Evaluator's sim.Env (template
    model and rows); without it, or without an OpenGL context, a matplotlib plot (with a warning)."""
    from coil_jax.data import render

    return render.render_eval_episode(path, record, env_index, getattr(env, "mj_model", None),
                                      getattr(env, "rows", None), camera=camera, stride=stride, fps=fps,
                                      ctrl_dt=ctrl_dt, title=title)


def run(checkpoint, task, granularities, episodes, num_envs, seed, out, videos=(), video_camera="overview",
        tracker="", episode_length=0, impl="jax", prepare=""):
    """Evaluate; returns the summaries (with `prepare`, the preparation's seconds instead: module docstring)."""
    import time

    import coil_jax
    from coil_jax.eval import rollout

    if prepare not in PREPARE_STAGES:
        raise ValueError(f"--prepare: expected one of {PREPARE_STAGES}, got {prepare!r}")
    coil_jax.enable_compilation_cache()
    _platform.count_cache_events()
    trk = tracker_lib.parse_config(tracker)  # before loading: a typo fails at once
    if int(episode_length) < 0:
        raise ValueError(f"--episode_length: expected an integer >= 1 (control steps) or 0 for the task's own "
                         f"length, got {episode_length}")
    t0 = time.perf_counter()
    # the oracle's preparation needs no weights, the compile an untrained policy of the run's architecture
    policy = _run_config(checkpoint) if prepare == "oracle" else load(checkpoint, seed, bool(prepare))
    t_load = time.perf_counter() - t0
    # the cameras it was trained with
    cfg = rollout.policy_eval_config(policy, tracker=trk, episode_length=int(episode_length) or None, impl=impl)
    print(f"observation: {cfg.camera_width} x {cfg.camera_height} cameras, {cfg.num_points} points, "
          f"ctrl_dt {cfg.ctrl_dt} s ({'from the checkpoint' if policy.config.get('observation') else 'defaults'}); "
          f"tracker {tracker_lib.describe(trk)}")
    t0 = time.perf_counter()
    ev = rollout.Evaluator(task, cfg)
    print(f"episodes of {ev.length} control steps ({ev.length * cfg.ctrl_dt:g} s); policy loaded in {t_load:.1f} s, "
          f"evaluator built in {time.perf_counter() - t0:.1f} s")
    os.makedirs(out, exist_ok=True)
    cache_dir = os.path.join(out, "oracle_cache")
    if prepare == "oracle":
        t = rollout.prepare_oracle(ev, episodes, num_envs, seed, cache_dir)
        print(f"prepared {task}: the oracle's rollouts in {t:.1f} s ({cache_dir})")
        return {"oracle": t}
    if prepare in ("all", "compile"):
        # prepare_evaluation rolls out (and stores) the oracle where none is stored, then compiles, in this
        # process: the rollout's first trace starts from empty tracing caches (rollout._FirstTraceFresh), so its
        # cache key is the one the evaluation's process computes.
        times = []
        for g in granularities:
            times.append(rollout.prepare_evaluation(ev, policy, g, episodes, num_envs, seed, cache_dir=cache_dir,
                                                    policy_id="eval"))
            print(f"prepared {task} {g}: oracle {times[-1]['oracle']:.1f} s, policy rollout compiled in "
                  f"{times[-1]['compile']:.1f} s; {_platform.cache_report()}")
        return times
    rows = []
    for g in granularities:
        res = rollout.evaluate_policy(ev, policy, g, episodes, num_envs, seed, cache_dir=cache_dir,
                                      policy_id="eval", keep_records=bool(videos))
        s = res["summary"]
        print(f"{task} {g}: oracle {s['time_s']['oracle']:.1f} s, policy rollouts {s['time_s']['policy']:.1f} s "
              f"(compiling included); {_platform.cache_report()}")
        rows.append(s)
        with open(os.path.join(out, f"{task}_{g}.json"), "w") as f:
            json.dump({"summary": s, "checkpoint": checkpoint, **rollout.per_episode(res)}, f, indent=1)
        for v in videos:
            b, e = divmod(int(v), num_envs)
            if b < len(res.get("records", [])):
                path = save_video(os.path.join(out, f"{task}_{g}_ep{v}.gif"), res["records"][b], e, env=ev.env,
                                  camera=video_camera, ctrl_dt=ev.config.ctrl_dt, title=f"{task} {g} ep {v}")
                print("video:", path)
    table = format_table(rows, f"checkpoint {checkpoint}")
    print(table)
    print(format_by_step(rows))
    return rows


def main(argv):
    del argv
    gran = _GRAN.value
    from coil_jax.eval.specs import ABLATION_GRANULARITIES, GRANULARITIES

    grans = list(ABLATION_GRANULARITIES) if gran == "all" else gran.split(",")
    for g in grans:
        if g not in GRANULARITIES:
            raise ValueError(f"--granularity: expected one of {sorted(GRANULARITIES)} or 'all', got {g!r}")
    videos = [v for v in _VIDEOS.value.split(",") if v.strip()]
    run(_CKPT.value, _TASK.value, grans, _EPISODES.value, _NUM_ENVS.value, _SEED.value, _OUT.value, videos,
        _VIDEO_CAMERA.value, _TRACKER.value, _LENGTH.value, _IMPL.value, _PREPARE.value)


if __name__ == "__main__":
    app.run(main)
