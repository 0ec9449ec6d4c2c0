"""COIL against the three baselines (coil_jax/eval/baselines.py) on the simulated tasks, in the format of the
paper's Table 1 (successes / episodes per method, task and granularity).

    python -m experiments.compare --checkpoint=runs/default/checkpoints \
        --train_config=experiments/configs/train_default.py --data_dir=data/default --workdir=runs/compare \
        [--episodes=10 --num_envs=10 --tasks=pick_place,sweeping,place_beside \
         --granularities=sparse_real,medium_real,dense_real --methods=ee_path_2d,heuristic_flow,object_flow_2d,coil]

Methods (rows, in the paper's order):
    ee_path_2d      RT-Trajectory: conditioned on the oracle's end-effector path (+ gripper) in one camera's image
    heuristic_flow  General-Flow: scripted grasp, then rigid (Kabsch) fits of the grasped object's keypoints to
                    the next spec step, executed with the IK controller; dense specs only ("--" elsewhere)
    object_flow_2d  Im2Flow2Act: conditioned on the spec projected into one camera's image (depth dropped)
    coil            COIL: the 3D spec. `--checkpoint=train` trains it here with `train_config` on `data_dir` (the
                    same trainer, data and budget as the learned baselines); `--checkpoint=random` is an
                    untrained tiny policy (smoke test).
The two learned baselines are trained with the same trainer and budget (`train_config`) on the same data, with
their keypoint tracks rewritten for their task interface (`baselines.make_2d_dataset`). Every learned policy of
one model config shares one compiled rollout program (`baselines.InterfacePolicy`).

Specs come from the scripted oracle's ground-truth tracks (coil_jax/eval/specs.py): by default the real-robot
table's settings sparse_real (3-5 keypoints, 2-5 steps), medium_real (8-12, 16), dense_real (32, 32); the
ablation ones (sparse, medium, dense) work too. A cell is successes / episodes whose oracle succeeded (an
episode whose oracle failed has no valid spec and is left out, so n can be < --episodes).

Resumable: a baseline whose checkpoint reached train_config.num_steps is reused (an unfinished one resumes),
and a (method, task, granularity) whose <workdir>/results/<method>_<task>_<granularity>.json exists is not
re-evaluated; oracle rollouts are cached in <workdir>/oracle_cache, so every method sees the same scenes and
specs. Writes <workdir>/compare.{txt,json} and prints the table with the paper's numbers below it.
`--tracker=perfect` (or field=value overrides of coil_jax.eval.tracker.TrackerConfig) evaluates with another
simulated tracker; each result records its tracker, and a stored one from another tracker is refused.
"""
from __future__ import annotations

import json
import os
import time

from absl import app, flags
from ml_collections import config_flags

from experiments import quiet_logs

NAMES = {"ee_path_2d": "RT-Trajectory", "heuristic_flow": "General-Flow", "object_flow_2d": "Im2Flow2Act",
         "coil": "COIL (Ours)"}
METHODS = tuple(NAMES)
TASK_NAMES = {"pick_place": "Pick-and-Place", "sweeping": "Sweeping", "place_beside": "Place-Beside",
              "place_front": "Place-Front", "folding": "Folding"}
DENSE_ONLY = {"heuristic_flow"}

# Paper Table 1 (real robot, 10 episodes per cell; Folding is not simulated here, Place-Beside is not in it).
_P = {"ee_path_2d": ("0/10 0/10 2/10", "0/10 0/10 1/10", "0/10 0/10 1/10"),
      "heuristic_flow": ("-- -- 1/10", "-- -- 0/10", "-- -- 6/10"),
      "object_flow_2d": ("2/10 3/10 8/10", "0/10 0/10 5/10", "1/10 0/10 4/10"),
      "coil": ("8/10 8/10 9/10", "6/10 6/10 7/10", "6/10 7/10 6/10")}
PAPER_TASKS = ("pick_place", "sweeping", "folding")
PAPER_GRANS = ("sparse_real", "medium_real", "dense_real")
PAPER = {(m, t, g): (None if c == "--" else {"successes": int(c.split("/")[0]), "n": int(c.split("/")[1])})
         for m, rows in _P.items() for t, row in zip(PAPER_TASKS, rows) for g, c in zip(PAPER_GRANS, row.split())}


def setting_name(g: str) -> str:
    """'sparse_real' -> 'Sparse' (the paper's column names); the ablation settings keep their own names."""
    return g[:-len("_real")].capitalize() if g.endswith("_real") else g


def _successes(c: dict) -> str:
    return f"{c['successes']}/{c['n']}"


def _progress(c: dict) -> str:
    p, h = c.get("progress"), c.get("progress_hold")
    return "?" if p is None else f"{100 * p:.0f}" + ("" if h is None else f"({100 * h:.0f})")


def format_table(cells: dict, methods, tasks, grans, cell=_successes) -> str:
    """cells[(method, task, granularity)] = summary dict ({'successes', 'n', ...}) or None (not applicable);
    cell(summary) -> the text shown (default 'successes/n').

    Paper Table 1's layout: a 'Method' column, one column group per task, one column per setting."""
    w = 8
    group = w * len(grans)
    head1 = f"{'Method':<16}|" + "|".join(f"{TASK_NAMES.get(t, t):^{group}}" for t in tasks)
    head2 = f"{'Setting':<16}|" + "|".join("".join(f"{setting_name(g):^{w}}" for g in grans) for _ in tasks)
    lines = [head1, head2, "-" * len(head2)]
    for m in methods:
        parts = []
        for t in tasks:
            s = ""
            for g in grans:
                c = cells.get((m, t, g))
                s += f"{'--' if c is None else cell(c):^{w}}"
            parts.append(s)
        lines.append(f"{NAMES.get(m, m):<16}|" + "|".join(parts))
    return "\n".join(line.rstrip() for line in lines)


def report(cells: dict, methods, tasks, grans) -> str:
    """This run's table, a legend and the paper's Table 1 (same layout) below it."""
    lines = [format_table(cells, methods, tasks, grans),
             "cells: successes / episodes whose oracle succeeded; --: not applicable (General-Flow needs a dense "
             "flow; a learned policy is not run on specs larger than it was trained on)", "",
             "progress, % (holding still): share of the moving keypoints' targets reached in order within 3 cm, "
             "all episodes (coil_jax.eval.metrics.progress)",
             format_table(cells, methods, tasks, grans, _progress), "", "paper Table 1 (real robot):",
             format_table(PAPER, [m for m in methods if m in _P], PAPER_TASKS, PAPER_GRANS)]
    return "\n".join(lines)


def _beyond_trained_range(policy, granularity: str) -> tuple[int, int] | None:
    """The policy's (H, K) limits if some spec of `granularity` exceeds them, else None (scripted: None)."""
    from coil_jax.eval import specs as specs_lib
    from coil_jax.policy.config import spec_limits

    cfg = getattr(policy, "model_config", None)
    if cfg is None:
        return None
    (h, k), (h_lim, k_lim) = specs_lib.max_sizes(granularity), spec_limits(cfg)
    return None if (h <= h_lim and k <= k_lim) else (h_lim, k_lim)


def learned_policy(method, checkpoint, train_config, data_dir, workdir, seed, log=print):
    """The LoadedPolicy of a learned method: trained (or resumed, or reused) here where it must be."""
    import coil_jax
    from coil_jax.eval import baselines
    from coil_jax.policy.inference import load_policy_or_random
    from experiments import ablate

    if method == "coil" and checkpoint not in ("train", ""):
        return load_policy_or_random(checkpoint, seed)
    tc = train_config.copy_and_resolve_references()
    tc.workdir = os.path.join(workdir, method)
    step = ablate.trained_step(tc.workdir)
    if method == "coil":
        tc.data_dir = data_dir
    elif step is not None and step >= int(tc.num_steps):
        tc.data_dir = os.path.join(workdir, f"data_{method}")  # trained: its dataset is not needed again
    else:
        tc.data_dir = baselines.make_2d_dataset(data_dir, os.path.join(workdir, f"data_{method}"), method)
    return coil_jax.load_policy(ablate.ensure_trained(tc, tc.workdir, log))


def run(checkpoint, train_config, data_dir, workdir, episodes, num_envs, tasks, grans, methods, seed, log=print,
        evaluators: dict | None = None, tracker: str = ""):
    """Trains / loads every method, evaluates each on every (task, granularity) and returns the cells dict
    (see format_table). evaluators: task -> rollout.Evaluator to use (and fill), e.g. to reuse compiled
    programs across calls (built with this run's settings, `Evaluator.check_reusable`: the data's cameras
    and point count, the tracker; without it each task's is freed when done).
    tracker: the simulated tracker's settings (`tracker.parse_config`: '' the default, 'perfect', or
    field=value overrides); stored results under another tracker are refused, not mixed in."""
    import coil_jax
    from coil_jax.eval import baselines, rollout
    from coil_jax.eval import specs as specs_lib
    from coil_jax.eval import tracker as tracker_lib

    coil_jax.enable_compilation_cache()
    for m in methods:
        if m not in NAMES:
            raise ValueError(f"--methods: unknown method {m!r}; expected some of {list(METHODS)}")
    for g in grans:
        if g not in specs_lib.GRANULARITIES:
            raise ValueError(f"--granularities: unknown {g!r}; expected some of {sorted(specs_lib.GRANULARITIES)}")
    data_dir = data_dir or train_config.data_dir
    os.makedirs(workdir, exist_ok=True)
    policies = {}

    def policy(m):
        """The method's policy, trained (or loaded) when a cell first needs it: a method whose every cell is
        stored needs no checkpoint (a GPU session's results travel on; its checkpoints go back with the machine)."""
        if m not in policies:
            if m == "heuristic_flow":
                policies[m] = baselines.HeuristicFlowPolicy()
            else:
                loaded = learned_policy(m, checkpoint, train_config, data_dir, workdir, seed, log)
                policies[m] = baselines.wrap_interface(loaded, m)
        return policies[m]

    # the learned methods train on data_dir: its cameras
    eval_cfg = rollout.dataset_eval_config(data_dir, tracker=tracker_lib.parse_config(tracker))
    cells = {}
    results_dir = os.path.join(workdir, "results")
    os.makedirs(results_dir, exist_ok=True)
    for t in tasks:
        ev = None
        for m in methods:
            for g in grans:
                if m in DENSE_ONLY and not g.startswith("dense"):
                    cells[(m, t, g)] = None
                    continue
                path = os.path.join(results_dir, f"{m}_{t}_{g}.json")
                if os.path.exists(path):
                    cells[(m, t, g)] = rollout.load_summary(path, eval_cfg)
                    continue
                limits = _beyond_trained_range(policy(m), g)
                if limits:
                    log(f"  {m} {t} {g}: skipped, beyond the specs {m} was trained on (H <= {limits[0]}, "
                        f"K <= {limits[1]})")
                    cells[(m, t, g)] = None
                    continue
                if ev is None:
                    # Without a caller's dict a task's evaluator goes when the task is done: its compiled
                    # programs are XLA:CPU memory maps that would pile up over the tasks (rollout.Evaluator).
                    ev = evaluators.get(t) if evaluators is not None else None
                    if ev is None:
                        ev = rollout.Evaluator(t, eval_cfg)
                        if evaluators is not None:
                            evaluators[t] = ev
                    ev.check_reusable(t, eval_cfg, f"evaluators[{t!r}]")
                kw = {}
                if m == "ee_path_2d":
                    kw["cond_spec_fn"] = baselines.ee_path_specs
                if m == "heuristic_flow":
                    kw["extra_fn"] = lambda o, s, task=ev.task: baselines.heuristic_extra(o, s, task)
                log(f"evaluate {m} {t} {g}")
                t0 = time.perf_counter()
                res = rollout.evaluate_policy(ev, policy(m), g, episodes, num_envs, seed,
                                              cache_dir=os.path.join(workdir, "oracle_cache"), policy_id=m, **kw)
                dt = time.perf_counter() - t0
                s = res["summary"]
                cells[(m, t, g)] = s
                log(f"  {m} {t} {g}: {s['successes']}/{s['n']}, progress {_progress(s)}% ({dt:.0f} s)")
                with open(path + ".tmp", "w") as f:
                    json.dump({"summary": s, "method": m, "checkpoint": checkpoint if m == "coil" else None,
                               "time_s": dt, **rollout.per_episode(res)}, f, indent=1)
                os.replace(path + ".tmp", path)
    text = report(cells, methods, tasks, grans)
    with open(os.path.join(workdir, "compare.json"), "w") as f:
        json.dump({"|".join(k): v for k, v in cells.items()}, f, indent=1)
    with open(os.path.join(workdir, "compare.txt"), "w") as f:
        f.write(text + "\n")
    log(text)
    return cells


def define_flags() -> dict:
    """The command-line flags (defined only when run as a program, so that importing this module next to
    another entry point, e.g. experiments.evaluate with its own --checkpoint, defines nothing)."""
    from coil_jax.eval import tracker as tracker_lib

    ckpt = flags.DEFINE_string("checkpoint", None, "COIL checkpoint directory; 'train' trains COIL here with "
                                "--train_config on --data_dir; 'random' an untrained policy (smoke test)",
                                required=True)
    train = config_flags.DEFINE_config_file("train_config", "experiments/configs/train_default.py",
                                             "training config of the learned baselines (and of --checkpoint=train)")
    data = flags.DEFINE_string("data_dir", None, "training data of the learned baselines (default train_config's)")
    workdir = flags.DEFINE_string("workdir", "runs/compare", "output directory")
    episodes = flags.DEFINE_integer("episodes", 10, "episodes per task and granularity (the paper: 10)")
    num_envs = flags.DEFINE_integer("num_envs", 10, "episodes per compiled batch")
    tasks = flags.DEFINE_string("tasks", "pick_place,sweeping,place_beside", "comma-separated tasks")
    grans = flags.DEFINE_string("granularities", "sparse_real,medium_real,dense_real", "comma-separated")
    methods = flags.DEFINE_string("methods", "ee_path_2d,heuristic_flow,object_flow_2d,coil", "comma-separated")
    seed = flags.DEFINE_integer("seed", 0, "scene seed")
    tracker = flags.DEFINE_string("tracker", "", tracker_lib.FLAG_HELP)
    return dict(checkpoint=ckpt, train_config=train, data_dir=data, workdir=workdir, episodes=episodes,
                num_envs=num_envs, tasks=tasks, grans=grans, methods=methods, seed=seed, tracker=tracker)


def main(argv, holders: dict):
    del argv
    quiet_logs()
    v = {k: h.value for k, h in holders.items()}
    for k in ("tasks", "grans", "methods"):
        v[k] = v[k].split(",")
    run(**v)


if __name__ == "__main__":
    _holders = define_flags()
    app.run(lambda argv: main(argv, _holders))
