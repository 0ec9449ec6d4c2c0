"""Collection throughput: labelled episodes/s, control steps/s and the share of time outside physics, at
several batch sizes, beside the raw physics throughput of the same scene (env.step only) in the same run.

    python -m benchmarks.bench_collect [--batch 8,32] [--out results.json]

Times exclude compilation (one warm-up call per batch size). "outside physics" = 1 - physics-only time /
full collection time for the same number of control steps (controller, ray casting, labels, host I/O).
"""
import argparse
import json
import time

import coil_jax


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", default="8,32")
    ap.add_argument("--out", default="")
    ap.add_argument("--config", default="experiments/configs/collect_default.py")
    args = ap.parse_args()
    coil_jax.enable_compilation_cache()
    import importlib.util

    import jax

    from coil_jax.data import collect

    spec = importlib.util.spec_from_file_location("cfg", args.config)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rows = []
    for E in [int(b) for b in args.batch.split(",")]:
        cfg = mod.get_config()
        cfg.num_envs = E
        col = collect.Collector(cfg)
        col.run_shard(0)                                     # compile
        t0 = time.perf_counter()
        out = col.run_shard(1)
        t_full = out["_time"]["rollout"]
        kept = int(out["success"].sum())
        # raw physics of the same scenes: T env.step calls holding the home ctrl, one compiled scan
        scene = col.env.scene_from_params(col.sample(1))
        state = col.env.reset(jax.random.split(jax.random.key(0), E), scene)
        step = jax.vmap(col.env.step_one)
        phys = jax.jit(lambda s: jax.lax.scan(lambda s, _: (step(s, s.data.ctrl), None), s, None,
                                              length=col.T)[0])
        jax.block_until_ready(phys(state))
        t1 = time.perf_counter()
        jax.block_until_ready(phys(state))
        t_phys = time.perf_counter() - t1
        steps = E * col.T
        rows.append({"batch": E, "device": jax.devices()[0].device_kind, "episodes_per_s": kept / t_full,
                     "attempts_per_s": E / t_full, "ctrl_steps_per_s": steps / t_full,
                     "physics_steps_per_s": steps / t_phys, "outside_physics": 1.0 - t_phys / t_full,
                     "success_rate": kept / E, "shard_wall_s": time.perf_counter() - t0})
    print(f"{'batch':>6} {'ep/s':>8} {'att/s':>8} {'ctrl st/s':>10} {'phys st/s':>10} {'outside':>8}")
    for r in rows:
        print(f"{r['batch']:>6} {r['episodes_per_s']:>8.2f} {r['attempts_per_s']:>8.2f} {r['ctrl_steps_per_s']:>10.0f} "
              f"{r['physics_steps_per_s']:>10.0f} {100 * r['outside_physics']:>7.1f}%")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
