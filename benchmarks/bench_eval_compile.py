"""`make bench-eval-compile`: the closed-loop evaluation's policy rollout, lowered and compiled with the policy's
loops unrolled and rolled, side by side in one process.

    python -m benchmarks.bench_eval_compile                              # pick_place Sparse, 2 envs
    python -m benchmarks.bench_eval_compile --task=sweeping --num-envs=100 --out=bench_eval_compile.json

The question: what does `infer`'s loop setting cost the evaluation's compile (a cold GPU session spent 200-290 s
compiling one evaluation, docs/RESULTS.md section 4)? The rollout (`rollout.Evaluator._policy_call`: physics,
cameras, tracker and `infer` in one program) of an untrained policy of `--config`'s model (the GPU recipe's by
default; the program depends on the architecture, not the weights), once with `unroll_loops=True` (straight-line
farthest-point sampling and Euler steps) and once with the default (None: rolled in `infer`). Reported per row:
StableHLO ops and while loops of the lowered module, its text size, lowering and compile seconds. The persistent
compilation cache is off so that both compile.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time

import jax

from benchmarks.common import load_config_file
from coil_jax.eval import rollout
from coil_jax.eval import specs as specs_lib
from coil_jax.policy import inference
from coil_jax.policy.config import config_from_json, config_to_json

ROWS = {"unrolled": True, "default (rolled)": None}


def bench(model_cfg, task: str, granularity: str, num_envs: int) -> dict:
    ev = rollout.Evaluator(task, rollout.eval_config(None))
    with tempfile.TemporaryDirectory() as tmp:
        batch, oracle = next(rollout.oracle_batches(ev, num_envs, num_envs, 0, tmp))
    specs = specs_lib.make_specs(oracle["keypoints"], oracle["length"], oracle["kp_slot"], granularity, seed=0)
    rows = {}
    for label, setting in ROWS.items():
        c = config_from_json(config_to_json(model_cfg))
        c.unroll_loops = setting
        program, args, _ = ev._policy_call(batch, inference.random_policy(config=c), specs, policy_id=("bench", label))
        t0 = time.perf_counter()
        lowered = program.lower(*args)
        t_lower = time.perf_counter() - t0
        text = lowered.as_text(debug_info=False)
        t0 = time.perf_counter()
        lowered.compile()
        rows[label] = {"lower_s": t_lower, "compile_s": time.perf_counter() - t0,
                       "stablehlo_ops": text.count("stablehlo."), "while_loops": text.count("stablehlo.while"),
                       "module_chars": len(text)}
        print(label, {k: round(v, 1) if isinstance(v, float) else v for k, v in rows[label].items()}, flush=True)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="experiments/configs/train_gpu_short.py", help="training config of the model")
    p.add_argument("--task", default="pick_place")
    p.add_argument("--granularity", default="sparse")
    p.add_argument("--num-envs", type=int, default=2)
    p.add_argument("--out", default=None, help="write the results as JSON here")
    a = p.parse_args(argv)
    jax.config.update("jax_enable_compilation_cache", False)
    cfg = load_config_file(a.config)
    rows = bench(cfg.model, a.task, a.granularity, a.num_envs)
    device = f"{jax.devices()[0].device_kind} ({jax.default_backend()})"
    print(f"\ndevice: {device}; {a.task} {a.granularity}, {a.num_envs} envs, model of {a.config}")
    print("| policy loops | StableHLO ops | while loops | module (MB) | lower (s) | compile (s) |")
    print("|---|---|---|---|---|---|")
    for label, r in rows.items():
        print(f"| {label} | {r['stablehlo_ops']:,} | {r['while_loops']} | {r['module_chars'] / 1e6:.1f} | "
              f"{r['lower_s']:.1f} | {r['compile_s']:.1f} |")
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"device": device, "task": a.task, "granularity": a.granularity, "num_envs": a.num_envs,
                       "config": a.config, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
