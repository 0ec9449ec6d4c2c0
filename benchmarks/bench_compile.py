"""Compiling the train step's programs in turn against side by side, and the speed of what each compiled.

    python -m benchmarks.bench_compile                   # preset by backend: gpu on a GPU, cpu otherwise
    python -m benchmarks.bench_compile --preset=gpu --programs=2 --out=bench_compile.json

The question `config.precompile_workers` answers (coil_jax.train.loop.precompile_workers): do the start-up
programs compile faster in threads, and do they run as fast? On a GPU XLA's autotuner times candidate kernels
on the device, so compiles side by side may contend there and pick slower kernels. One process, the
persistent compilation cache off, 2 x `--programs` copies of the preset's padded train step (one program
each: every spec padded to H_max x K_max) that differ only in a constant (the weight decay, by 1e-5 of it
per copy) so that none is served from jit's cache: the first half compiled one after another
(compile_concurrently, workers=1), the second half side by side (one thread each); then every program's
step time, median of `--steps` steps on the same batch.

`--threefry` adds a second table: the compile time of the model's initialisation, the train step and one
small 3-D random draw in each of JAX's two Threefry layouts, side by side in the same process
(`jax_threefry_partitionable`, which coil_jax._platform sets to False: on XLA:CPU the partitionable layout
compiles multi-dimensional draws slowly).
"""
from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from benchmarks.bench_train import _median_time, identity_norm, random_batch
from coil_jax.policy.model import COILPolicy, example_batch
from coil_jax.train import loop, optim, sharding
from experiments.configs import train_default, train_gpu

PRESETS = {"cpu": train_default, "gpu": train_gpu}


def copies(preset: str, n: int) -> list:
    """n padded train configs of the preset that compile to n distinct programs of the same cost."""
    out = []
    for i in range(n):
        c = PRESETS[preset].get_config()
        c.augment.h_buckets, c.augment.k_buckets = (), ()
        c.augment.workspace_lo, c.augment.workspace_hi = (0.0, -0.5, -0.2), (1.0, 0.5, 0.6)
        c.optim.weight_decay = float(c.optim.weight_decay) * (1 + 1e-5 * (i + 1))  # distinct in float32
        out.append(ml_collections.ConfigDict(c.to_dict()))
    return out


def threefry_rows(c, model, mesh, step_args) -> list[dict]:
    """Compile seconds of three programs per Threefry layout (persistent cache off: every compile is real).

    c: a padded train config of the preset; step_args: (state, batch, norm, lr) of main's run (a compile needs
    their shapes and shardings only, so they serve both layouts)."""
    ex = example_batch(c.model, B=2)
    acts = jnp.zeros((2, c.model.action_horizon, c.model.action_dim), jnp.float32)
    key = jax.random.PRNGKey(0)
    before = jax.config.jax_threefry_partitionable
    rows = []
    try:
        for partitionable in (True, False):
            jax.config.update("jax_threefry_partitionable", partitionable)
            # fresh jitted functions per layout, so no trace or compile is shared between the rows
            jobs = {"init": (jax.jit(model.init), (key, ex[0], ex[1], acts, jnp.zeros((2,), jnp.float32))),
                    "train step": (loop.make_train_step(c, model, optim.make_optimizer(c), mesh), step_args),
                    "normal (2, 8, 10)": (jax.jit(lambda k: jax.random.normal(k, (2, 8, 10))), (key,))}
            row = {"partitionable": partitionable}
            for name, (fn, args) in jobs.items():
                t0 = time.perf_counter()
                loop.compile_concurrently({name: (fn, args)}, 1)
                row[name] = time.perf_counter() - t0
            rows.append(row)
            print(f"partitionable={partitionable}: " + ", ".join(f"{k} {v:.1f} s" for k, v in row.items()
                                                                 if k != "partitionable"), flush=True)
    finally:
        jax.config.update("jax_threefry_partitionable", before)
    return rows


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=tuple(PRESETS), default=None, help="default: gpu if a GPU is present")
    p.add_argument("--programs", type=int, default=2, help="programs per row (>= 2)")
    p.add_argument("--steps", type=int, default=10, help="timed steps per program")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    p.add_argument("--threefry", action="store_true", help="also compare the two Threefry layouts' compiles")
    a = p.parse_args()
    if a.programs < 2:
        p.error(f"--programs: {a.programs}; expected >= 2 (one program has no side by side)")
    jax.config.update("jax_enable_compilation_cache", False)  # every compile is a real one
    preset = a.preset or ("gpu" if jax.default_backend() == "gpu" else "cpu")
    configs = copies(preset, 2 * a.programs)
    mesh = sharding.make_mesh()
    model = COILPolicy(configs[0].model)
    c0 = configs[0]
    state = loop.create_train_state(c0, c0.model, optim.make_optimizer(c0), mesh)
    B = sharding.global_batch_size(c0.per_device_batch_size)
    host = random_batch(np.random.default_rng(0), B, 1024, 64, 140, c0.model.action_horizon)  # the collector's
    batch = sharding.shard_batch(host, mesh)
    norm = sharding.replicate(jax.tree.map(jnp.asarray, identity_norm()), mesh)
    lr = sharding.replicate(jnp.float32(1e-4), mesh)
    # Donation would consume `state`: each program gets its own copy when timed; the compile needs shapes only.
    steps = [loop.make_train_step(c, model, optim.make_optimizer(c), mesh) for c in configs]
    rows = []
    for label, workers, part in (("in turn", 1, steps[:a.programs]),
                                 ("side by side", a.programs, steps[a.programs:])):
        t0 = time.perf_counter()
        compiled = loop.compile_concurrently({i: (fn, (state, batch, norm, lr)) for i, fn in enumerate(part)},
                                             workers)
        compile_s = time.perf_counter() - t0
        step_ms = []
        for i in range(len(part)):
            box = [jax.tree.map(jnp.copy, state)]

            def call(fn=compiled[i]):  # threads the (donated) state through the timed steps
                box[0], _ = fn(box[0], batch, norm, lr)
                return box[0]

            _median_time(call, 2)  # warm-up
            step_ms.append(1e3 * _median_time(call, a.steps))
        rows.append({"variant": label, "workers": workers, "programs": len(part), "compile_s": compile_s,
                     "step_ms": step_ms})
        print(f"{label}: {len(part)} programs compiled in {compile_s:.1f} s; steps "
              + ", ".join(f"{t:.1f}" for t in step_ms) + " ms", flush=True)
    device = jax.devices()[0].device_kind
    ratio = rows[0]["compile_s"] / rows[1]["compile_s"]
    step_ratio = np.mean(rows[1]["step_ms"]) / np.mean(rows[0]["step_ms"])
    print(f"\ndevice: {device} x{jax.device_count()}, preset {preset} (padded), global batch {B}, "
          "persistent cache off")
    print(f"{'variant':>13} {'programs':>8} {'compile s':>10} {'s/program':>10} {'step ms (mean)':>15}")
    for r in rows:
        print(f"{r['variant']:>13} {r['programs']:>8} {r['compile_s']:>10.1f} {r['compile_s'] / r['programs']:>10.1f} "
              f"{np.mean(r['step_ms']):>15.2f}")
    print(f"compile, in turn / side by side: {ratio:.2f}x; step time, side by side / in turn: {step_ratio:.3f}x")
    result = {"device": device, "num_devices": jax.device_count(), "preset": preset, "global_batch": B,
              "rows": rows, "compile_speedup_side_by_side": ratio, "step_time_ratio_side_by_side": step_ratio}
    if a.threefry:
        tf = threefry_rows(c0, model, mesh, (state, batch, norm, lr))
        names = [k for k in tf[0] if k != "partitionable"]
        print(f"\nThreefry layout, compile s ({device}, preset {preset}):")
        print(f"{'partitionable':>13} " + " ".join(f"{n:>18}" for n in names))
        for r in tf:
            print(f"{str(r['partitionable']):>13} " + " ".join(f"{r[n]:>18.1f}" for n in names))
        print("partitionable / original: " + ", ".join(f"{n} {tf[0][n] / tf[1][n]:.2f}x" for n in names))
        result["threefry"] = tf
    if a.out:
        with open(a.out, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
