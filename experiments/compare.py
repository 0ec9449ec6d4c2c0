"""COIL against the three baselines (coil_jax/eval/baselines.py) on the simulated tasks, in the format of the
paper's Table 1 (successes / episodes per task and granularity).

    python -m experiments.compare --checkpoint=runs/default/checkpoints \
        --train_config=experiments/configs/train_default.py --data_dir=data/default --workdir=runs/compare \
        [--episodes=10 --num_envs=10 --tasks=pick_place,sweeping,place_beside \
         --granularities=sparse_real,medium_real,dense_real]

The two learned baselines are trained with the same trainer and budget (`train_config`) on the same data,
with their keypoint tracks rewritten for their task interface (`baselines.make_2d_dataset`); an existing
checkpoint is reused and finished evaluations are loaded from <workdir>/results (resumable). As in the
paper, General Flow is only evaluated at the dense setting (it needs a dense flow to follow).
"""
from __future__ import annotations

import json
import os

from absl import app, flags
from ml_collections import config_flags

_CKPT = flags.DEFINE_string("checkpoint", None, "COIL checkpoint directory ('random' for a smoke test)",
                            required=True)
_TRAIN = config_flags.DEFINE_config_file("train_config", "experiments/configs/train_default.py",
                                         "training config of the learned baselines")
_DATA = flags.DEFINE_string("data_dir", None, "training data of the learned baselines (default train_config's)")
_WORKDIR = flags.DEFINE_string("workdir", "runs/compare", "output directory")
_EPISODES = flags.DEFINE_integer("episodes", 10, "episodes per task and granularity (the paper: 10)")
_NUM_ENVS = flags.DEFINE_integer("num_envs", 10, "episodes per compiled batch")
_TASKS = flags.DEFINE_string("tasks", "pick_place,sweeping,place_beside", "comma-separated tasks")
_GRANS = flags.DEFINE_string("granularities", "sparse_real,medium_real,dense_real", "comma-separated")
_METHODS = flags.DEFINE_string("methods", "ee_path_2d,heuristic_flow,object_flow_2d,coil", "comma-separated")
_SEED = flags.DEFINE_integer("seed", 0, "scene seed")

NAMES = {"ee_path_2d": "RT-Trajectory", "heuristic_flow": "General-Flow", "object_flow_2d": "Im2Flow2Act",
         "coil": "COIL (Ours)"}
DENSE_ONLY = {"heuristic_flow"}


def format_table(cells: dict, methods, tasks, grans) -> str:
    """cells[(method, task, granularity)] = summary dict or None (not applicable)."""
    w = 9
    head1 = f"{'Method':<16}|" + "|".join(f"{t:^{w * len(grans)}}" for t in tasks)
    head2 = f"{'Setting':<16}|" + "|".join("".join(f"{g.replace('_real', ''):^{w}}" for g in grans) for _ in tasks)
    lines = [head1, head2, "-" * len(head2)]
    for m in methods:
        row = f"{NAMES.get(m, m):<16}|"
        parts = []
        for t in tasks:
            s = ""
            for g in grans:
                c = cells.get((m, t, g))
                s += f"{'--' if c is None else str(c['successes']) + '/' + str(c['n']):^{w}}"
            parts.append(s)
        lines.append(row + "|".join(parts))
    return "\n".join(lines)


def run(checkpoint, train_config, data_dir, workdir, episodes, num_envs, tasks, grans, methods, seed, log=print):
    import coil_jax
    from coil_jax.eval import baselines, rollout
    from experiments import ablate
    from experiments.evaluate import load

    coil_jax.enable_compilation_cache()
    data_dir = data_dir or train_config.data_dir
    os.makedirs(workdir, exist_ok=True)
    policies = {}
    for m in methods:
        if m == "coil":
            policies[m] = load(checkpoint, seed)
        elif m == "heuristic_flow":
            policies[m] = baselines.HeuristicFlowPolicy()
        elif m in ("object_flow_2d", "ee_path_2d"):
            d2 = baselines.make_2d_dataset(data_dir, os.path.join(workdir, f"data_{m}"), m)
            tc = train_config.copy_and_resolve_references()
            tc.data_dir = d2
            tc.workdir = os.path.join(workdir, m)
            ckpt = ablate.ensure_trained(tc, tc.workdir, log)
            policies[m] = baselines.wrap_2d(coil_jax.load_policy(ckpt), m)
        else:
            raise ValueError(f"--methods: unknown method {m!r}; expected {sorted(NAMES)}")
    cells = {}
    results_dir = os.path.join(workdir, "results")
    os.makedirs(results_dir, exist_ok=True)
    for t in tasks:
        ev = rollout.Evaluator(t)
        for m in methods:
            for g in grans:
                if m in DENSE_ONLY and not g.startswith("dense"):
                    cells[(m, t, g)] = None
                    continue
                path = os.path.join(results_dir, f"{m}_{t}_{g}.json")
                if os.path.exists(path):
                    with open(path) as f:
                        cells[(m, t, g)] = json.load(f)
                    continue
                kw = {}
                if m == "ee_path_2d":
                    kw["cond_spec_fn"] = baselines.ee_path_specs
                if m == "heuristic_flow":
                    kw["extra_fn"] = lambda o, task=ev.task: baselines.grasp_extra(o, task)
                log(f"evaluate {m} {t} {g}")
                res = rollout.evaluate_policy(ev, policies[m], g, episodes, num_envs, seed,
                                              cache_dir=os.path.join(workdir, "oracle_cache"), policy_id=m, **kw)
                cells[(m, t, g)] = res["summary"]
                with open(path + ".tmp", "w") as f:
                    json.dump(res["summary"], f, indent=1)
                os.replace(path + ".tmp", path)
    table = format_table(cells, methods, tasks, grans)
    with open(os.path.join(workdir, "compare.json"), "w") as f:
        json.dump({"|".join(k): v for k, v in cells.items()}, f, indent=1)
    with open(os.path.join(workdir, "compare.txt"), "w") as f:
        f.write(table + "\n")
    log(table)
    return cells


def main(argv):
    del argv
    run(_CKPT.value, _TRAIN.value, _DATA.value, _WORKDIR.value, _EPISODES.value, _NUM_ENVS.value,
        _TASKS.value.split(","), _GRANS.value.split(","), _METHODS.value.split(","), _SEED.value)


if __name__ == "__main__":
    app.run(main)
