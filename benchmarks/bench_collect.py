"""Collection throughput: labelled episodes/s, control steps/s and the share of time outside physics, at
several batch sizes, beside the raw physics throughput of the same scenes (env.step only, holding the
home ctrl, one compiled scan of the same T control steps) measured in the same run.

    python -m benchmarks.bench_collect --batch-sizes=2,4                 # CPU
    python -m benchmarks.bench_collect --batch-sizes=256,1024,4096       # GPU (batch sharded over devices)

Per batch size: the first call of each program (collection rollout, env reset/step, physics-only scan)
compiles; that cost is reported separately ("compile s" = first call - a timed warm call of the same
shape). Timed runs use other shard indices (fresh scenes, same shapes: no recompilation) and are averaged
over --repeats. "outside" = 1 - physics-only time / collection rollout time for the same number of control
steps: controller (IK), primitives, ray casting, labels and device->host transfer of the outputs.
--loop-shards=n also times n shards through the collection loop itself (`dataset.write_shards` into a
temporary folder, scene sampling, copying and writing included), one shard ahead as `experiments.collect`
runs it ("loop ep/s") and, side by side, one shard at a time ("serial").
"""
import argparse
import json
import time

import coil_jax
import numpy as np

from benchmarks.common import apply_overrides, load_config_file, parse_variant


def bench_one(E: int, config_path: str, repeats: int, overrides: dict, variant: dict | None = None,
              profile: bool = False, loop_shards: int = 0) -> dict:
    """One row. overrides: --set's dotted keys -> values, e.g. {"sim.impl": "warp"}; variant: dotted keys -> values
    (benchmarks.common.parse_variant), e.g. {"points_every": 1000} to leave ray casting out. profile: add
    the rollout's device time per named scope (plan, point_cloud, labels, primitive, controller, physics:
    coil_jax/data/collect.py) under 'profile'."""
    import jax

    from coil_jax.data import collect

    cfg = load_config_file(config_path)
    cfg.num_envs = E
    apply_overrides(cfg, {**overrides, **(variant or {})})
    n_dev = len(jax.local_devices())
    if E % n_dev:
        raise ValueError(f"batch {E} is not divisible by the {n_dev} local devices")
    col = collect.Collector(cfg)
    t = time.perf_counter()
    first = col.run_shard(0)                                  # compiles reset/step + the rollout
    t_first = time.perf_counter() - t
    prims = np.asarray(first["primitive"])
    per = ", ".join(f"{name} {int(np.asarray(first['success'])[prims == i].sum())}/{int((prims == i).sum())}"
                    for i, name in enumerate(("random_6dof", "tool_use")))
    print(f"batch {E}: first shard {t_first:.1f} s (compile included), kept {int(first['success'].sum())}/{E} "
          f"({per})", flush=True)
    rollout, reset, kept, attempts = [], [], 0, 0
    scenes_wait, scenes_sample = [], []  # s this shard waited for its scenes; s sampling them took
    dispatch = []  # s the rollout's call took to return (the rest of 'rollout' is waiting for the outputs)
    per_prim = {name: [0, 0] for name in ("random_6dof", "tool_use")}  # kept, attempted
    failures = {}  # success check -> attempts that failed it
    valid = []     # per frame: share of the N cloud points that are valid (fewer rays can starve the cloud)
    for r in range(repeats):
        out = col.run_shard(1 + r)
        valid.append(np.asarray(out["points_mask"]).mean(-1).reshape(-1))
        rollout.append(out["_time"]["rollout"])
        reset.append(out["_time"]["reset"])
        scenes_wait.append(out["_time"]["scenes_wait"])
        scenes_sample.append(out["_time"]["scenes_sample"])
        dispatch.append(out["_time"]["dispatch"])
        kept += int(out["success"].sum())
        attempts += E
        for p_id, name in enumerate(per_prim):
            sel = np.asarray(out["primitive"]) == p_id
            per_prim[name][0] += int(np.asarray(out["success"])[sel].sum())
            per_prim[name][1] += int(sel.sum())
        for k, v in out["why"].items():  # boolean checks, True = passed
            if np.asarray(v).dtype == bool:
                failures[k] = failures.get(k, 0) + int(np.sum(~np.asarray(v)))
    t_roll, t_reset = sum(rollout) / repeats, sum(reset) / repeats
    prof = None
    if profile:
        from benchmarks import profile as profiling

        _, _, st, lab, key = col.rollout_inputs(1)
        # profile the executable whose HLO text maps the trace's instructions to scopes (a jit call could run
        # another compilation of the same program, with other instruction names)
        compiled = col._rollout.lower(st, lab, key).compile()
        prof = profiling.device_time_breakdown(lambda: compiled(st, lab, key), compiled.as_text(), calls=1, depth=1)
        print(profiling.format_report(prof, top_scopes=10, top_ops=8), flush=True)
        # instructions XLA creates without op metadata count as their own "scope": keep the JSON short
        prof = {**prof, "scopes": prof["scopes"][:30], "scope_kinds": prof["scope_kinds"][:30]}
    compile_collect = max(0.0, t_first - (t_roll + t_reset))
    # physics only: the same scenes, T env.step calls holding the ctrl, one compiled scan
    scene = col._shard_batch(col.env.scene_from_params(col.sample(1)))
    state = col.env.reset(jax.random.split(jax.random.key(0), E), scene)
    step = jax.vmap(col.env.step_one)
    phys = jax.jit(lambda s: jax.lax.scan(lambda s, _: (step(s, s.data.ctrl), None), s, None, length=col.T)[0])
    t = time.perf_counter()
    jax.block_until_ready(phys(state))
    t_phys_first = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(phys(state))
        times.append(time.perf_counter() - t)
    t_phys = sum(times) / repeats
    loop = None
    if loop_shards > 0:  # the collector's own loop, as `experiments.collect` runs it
        import tempfile

        from coil_jax.data import dataset as ds

        loop = {"shards": loop_shards}
        for name, prepare in (("serial", None), ("ahead", col.prepare_shard)):  # side by side, same shards
            made_s = []

            def make(i):
                t = time.perf_counter()
                r = col.make_shard(i)
                made_s.append(time.perf_counter() - t)
                return r

            with tempfile.TemporaryDirectory() as tmp:
                t = time.perf_counter()
                ds.write_shards(tmp, col.metadata(), loop_shards, make, prepare=prepare)
                t_loop = time.perf_counter() - t
                d = ds.Dataset(tmp)
                # Where a shard's time goes on the host: waiting for the device thread, copying the outputs,
                # selecting and converting the kept episodes, and the rest of the loop (mostly writing).
                per = {k: float(np.mean([sh["info"]["time_s"][k] for sh in d.shards]))
                       for k in ("wait", "copy", "select")}
                per["write_and_rest"] = (t_loop - sum(made_s)) / loop_shards
                loop[name] = {"s": t_loop, "episodes_per_s": d.num_episodes / t_loop, "per_shard_s": per}
    steps = E * col.T
    return {"batch": E, "device": jax.devices()[0].device_kind, "num_devices": n_dev, "T": int(col.T),
            "repeats": repeats, "compile_collect_s": compile_collect,
            "compile_physics_s": max(0.0, t_phys_first - t_phys), "reset_s": t_reset, "rollout_s": t_roll,
            "scenes_wait_s": sum(scenes_wait) / repeats, "scenes_sample_s": sum(scenes_sample) / repeats,
            "dispatch_s": sum(dispatch) / repeats,
            "scene_workers": int(cfg.get("scene_workers", 0)),
            "episodes_per_s": kept / repeats / t_roll, "attempts_per_s": E / t_roll,
            "end_to_end_episodes_per_s": kept / repeats / (t_roll + t_reset),
            "ctrl_steps_per_s": steps / t_roll, "physics_ctrl_steps_per_s": steps / t_phys,
            "outside_physics": 1.0 - t_phys / t_roll, "success_rate": kept / max(attempts, 1),
            "first_shard_success": int(first["success"].sum()),
            "valid_point_fraction": float(np.mean(np.concatenate(valid))),
            "frames_short_of_points": float(np.mean(np.concatenate(valid) < 1.0)),
            "kept_per_primitive": {k: {"kept": v[0], "attempted": v[1]} for k, v in per_prim.items()},
            "failed_checks": failures, **({"profile": prof} if prof is not None else {}),
            **({"loop": loop} if loop is not None else {})}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch-sizes", "--batch", dest="batch_sizes", default="2,4")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", default="")
    ap.add_argument("--config", default="experiments/configs/collect_default.py")
    ap.add_argument("--set", action="append", default=[], help="config override of every row, dotted key=value "
                    "(e.g. points_every=1, sim.impl=warp); repeatable, the variants' overrides come after it")
    ap.add_argument("--variant", action="append", default=[],
                    help="extra rows 'label:key=value;...' (collection config, dotted keys), repeatable; e.g. "
                         "'no_rays:points_every=1000' (one cloud per episode: the ray casting's share) or "
                         "'ik1:ik_iters=1' (the controller's)")
    ap.add_argument("--profile", action="store_true",
                    help="device time of the rollout per named scope (on the GPU, with "
                         "XLA_FLAGS=--xla_gpu_enable_command_buffer= so that kernels keep their HLO names)")
    ap.add_argument("--loop-shards", type=int, default=0,
                    help="also time this many shards through the collection loop, one shard ahead and one at a "
                         "time (writing included)")
    args = ap.parse_args()
    if not args.profile:
        # a persistent cache entry keeps the op metadata (named scopes) of the run that wrote it, so a
        # profiling run compiles afresh
        coil_jax.enable_compilation_cache()
    overrides = parse_variant("set:" + ";".join(args.set))[1] if args.set else {}
    rows = []
    for label, variant in [("default", {})] + [parse_variant(v) for v in args.variant]:
        for E in [int(b) for b in args.batch_sizes.split(",")]:
            rows.append({"variant": label, "overrides": variant,
                         **bench_one(E, args.config, args.repeats, overrides, variant, args.profile, args.loop_shards)})
            r = rows[-1]
            print(f"{label} batch {E}: compile collect {r['compile_collect_s']:.1f} s, physics "
                  f"{r['compile_physics_s']:.1f} s", flush=True)
            print(json.dumps(r), flush=True)
            if args.out:  # partial results survive a timeout
                with open(args.out, "w") as f:
                    json.dump(rows, f, indent=1)
    print(f"\ndevice: {rows[0]['device']} x{rows[0]['num_devices']}, T = {rows[0]['T']} control steps/episode")
    print(f"{'variant':>12} {'batch':>6} {'kept ep/s':>10} {'+reset':>8} {'att ep/s':>9} {'ctrl st/s':>10} "
          f"{'phys st/s':>10} {'outside':>8} {'success':>8} {'valid pts':>9} {'short':>6} {'compile s':>10} "
          f"{'scenes s':>9} {'wait s':>7} {'dispatch':>9} {'loop ep/s':>10} {'serial':>7}")
    for r in rows:
        print(f"{r['variant']:>12} {r['batch']:>6} {r['episodes_per_s']:>10.2f} {r['end_to_end_episodes_per_s']:>8.2f} "
              f"{r['attempts_per_s']:>9.2f} {r['ctrl_steps_per_s']:>10.0f} "
              f"{r['physics_ctrl_steps_per_s']:>10.0f} {100 * r['outside_physics']:>7.1f}% "
              f"{100 * r['success_rate']:>7.0f}% {100 * r['valid_point_fraction']:>8.1f}% "
              f"{100 * r['frames_short_of_points']:>5.1f}% {r['compile_collect_s'] + r['compile_physics_s']:>10.1f} "
              f"{r['scenes_sample_s']:>9.1f} {r['scenes_wait_s']:>7.1f} {r['rollout_s'] and r['dispatch_s'] / r['rollout_s']:>8.0%} "
              f"{r['loop']['ahead']['episodes_per_s'] if 'loop' in r else float('nan'):>10.2f} "
              f"{r['loop']['serial']['episodes_per_s'] if 'loop' in r else float('nan'):>7.2f}")
    print("ctrl st/s = env control steps per second (x ctrl_dt/sim_dt physics steps each); compile excluded; "
          "+reset = kept ep/s including the shard's scene sampling and reset (the next shard's scenes are "
          "sampled on a host thread while the device rolls out); valid pts = share of the N cloud points that are "
          "valid, short = share of frames with fewer than N valid points; scenes s = host time sampling a shard's "
          "scenes (config scene_workers processes), wait s = the part of it the shard waited for (not hidden "
          "behind the previous shard's rollout); dispatch = share of the rollout's time its call took to return "
          "(the device thread's, coil_jax.data.collect.Collector.start_shard); loop ep/s = kept ep/s of --loop-shards shards through the collection "
          "loop (one shard ahead, writing included), serial = the same one shard at a time")
    for r in rows:
        for name in ("ahead", "serial") if "loop" in r else ():
            per = r["loop"][name]["per_shard_s"]
            print(f"loop {name:>6} ({r['variant']}, {r['batch']} envs), host s per shard: "
                  + ", ".join(f"{k} {v:.2f}" for k, v in per.items())
                  + " (wait: for the device thread; copy: the outputs to the host; select: the kept episodes' "
                    "conversion; write_and_rest: the loop's time outside make_shard)")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
