"""`make bench-train`: training throughput, model FLOPs utilisation and `infer` latency.

    python -m benchmarks.bench_train                      # CPU: tiny model for training, default for infer
    python -m benchmarks.bench_train --preset=gpu --out=bench_train.json   # on the GPU machine

Training: the jitted data-parallel step of `coil_jax.train.loop` on a random batch in the sampler's format
(augmentation included, as in a real run). Model FLOPs are read from the lowered step (XLA's cost analysis
of the program before backend optimisation: forward, backward and optimizer, no rematerialisation) and
divided by the measured step time and by the card's *measured* bf16 matrix rate (a large matmul timed in
the same run), giving model FLOPs utilisation. The compiled program's own count is reported beside it (on
the GPU it came out 5.4x lower, likely without the matmuls run as cuBLAS custom calls).

Inference: `coil_jax.infer` at batch 1 for the Sparse (5 keypoints x 5 steps), Medium (8 x 12) and Dense
(32 x 32) specs with 16 Euler steps, median wall time of repeated calls (host checks and padding included,
as a deployment loop sees it), with the model's loops rolled and unrolled (`unroll_loops`), side by side.
"""
from __future__ import annotations

import argparse
import json
import time

import coil_jax
import jax
import jax.numpy as jnp
import numpy as np

from coil_jax.policy import inference
from coil_jax.policy.config import model_config
from coil_jax.policy.model import COILPolicy
from coil_jax.train import loop, optim, sharding
from experiments.configs import train_default, train_gpu

SPECS = {"Sparse": (5, 5), "Medium": (8, 12), "Dense": (32, 32)}  # name -> (K, H)


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def matmul_rate(n: int, dtype=jnp.bfloat16, repeats: int = 10) -> float:
    """Measured FLOP/s of an n x n x n matmul on the default device (random data, not zeros)."""
    ka, kb = jax.random.split(jax.random.PRNGKey(0))
    a = jax.random.normal(ka, (n, n), dtype)
    b = jax.random.normal(kb, (n, n), dtype)
    f = jax.jit(lambda a, b: a @ b)
    jax.block_until_ready(f(a, b))
    return 2 * n**3 / _median_time(lambda: f(a, b), repeats)


def _cost_flops(stage) -> float:
    """FLOPs of a jax Lowered/Compiled stage from XLA's cost analysis (nan if unavailable)."""
    cost = stage.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost.get("flops", float("nan"))) if cost else float("nan")


def random_batch(rng, B, N, M, T, Ta, A=10, P=17):
    """A host batch in the sampler's format (coil_jax/train/sampler.py) with plausible values."""
    tracks = (rng.uniform(-0.3, 0.3, (B, 1, M, 3)) + np.cumsum(rng.normal(0, 0.005, (B, T, M, 3)), 1)
              + np.array([0.5, 0.0, 0.1]))
    t = rng.integers(0, T, B)
    return {
        "points": (rng.uniform(-0.4, 0.4, (B, N, 3)) + np.array([0.5, 0.0, 0.1])).astype(np.float32),
        "points_mask": rng.random((B, N)) > 0.1,
        "keypoints": tracks[np.arange(B), t].astype(np.float32),
        "visible": rng.random((B, M)) > 0.2,
        "keypoint_valid": np.ones((B, M), bool),
        "tracks": tracks.astype(np.float32),
        "length": np.full((B,), T, np.int32),
        "proprio": rng.normal(0, 1, (B, P)).astype(np.float32),
        "actions": rng.normal(0, 1, (B, Ta, A)).astype(np.float32),
        "action_mask": np.ones((B, Ta), bool),
    }


def identity_norm(A=10, P=17):
    return {"action_mean": np.zeros(A, np.float32), "action_std": np.ones(A, np.float32),
            "proprio_mean": np.zeros(P, np.float32), "proprio_std": np.ones(P, np.float32)}


def bench_training(config, steps: int, num_points: int, num_keypoints: int, num_frames: int, peak: float):
    mesh = sharding.make_mesh()
    model = COILPolicy(config.model)
    tx = optim.make_optimizer(config)
    config.augment.workspace_lo, config.augment.workspace_hi = (0.0, -0.5, -0.2), (1.0, 0.5, 0.6)
    state = loop.create_train_state(config, config.model, tx, mesh)
    B = sharding.global_batch_size(config.per_device_batch_size)
    rng = np.random.default_rng(0)
    host = random_batch(rng, B, num_points, num_keypoints, num_frames, config.model.action_horizon)
    batch = sharding.shard_batch(host, mesh)
    norm = sharding.replicate(jax.tree.map(jnp.asarray, identity_norm()), mesh)
    lr = sharding.replicate(jnp.float32(1e-4), mesh)
    step = loop.make_train_step(config, model, tx, mesh)
    t0 = time.perf_counter()
    lowered = step.lower(state, batch, norm, lr)
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    # Model FLOPs come from the program as written (before XLA's backend passes): on an H100 the compiled
    # program's count was 5.4x below it for the default model (likely the matmuls run as cuBLAS custom calls
    # are not counted; on the CPU the two agree), so it would understate MFU. Both are reported.
    flops = _cost_flops(lowered)
    compiled_flops = _cost_flops(compiled)
    for _ in range(2):  # warm-up
        state, metrics = compiled(state, batch, norm, lr)
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    for _ in range(steps):
        state, metrics = compiled(state, batch, norm, lr)
    jax.block_until_ready(state)
    dt = (time.perf_counter() - t0) / steps
    # cost_analysis counts the per-device program: scale to all devices for the global rate
    n_dev = jax.device_count()
    return {"global_batch": B, "devices": n_dev, "compile_s": compile_s, "step_s": dt,
            "samples_per_s": B / dt, "flops_per_step_per_device": flops,
            "xla_compiled_flops_per_step_per_device": compiled_flops,
            "mfu": flops / dt / peak if peak > 0 else float("nan"), "loss": float(metrics["loss"])}


def bench_infer(mcfg, repeats: int, num_points: int = 1024, num_steps: int = 16):
    from coil_jax.policy.model import init_params

    params = init_params(mcfg, jax.random.PRNGKey(0))
    bundle = inference.make_bundle(params, mcfg, identity_norm(mcfg.action_dim, mcfg.proprio_dim))
    rng = np.random.default_rng(1)
    rows = {}
    for name, (K, H) in SPECS.items():
        obs = {"points": (rng.uniform(-0.3, 0.3, (num_points, 3)) + [0.5, 0, 0.1]).astype(np.float32),
               "keypoints": (rng.uniform(-0.1, 0.1, (K, 3)) + [0.5, 0, 0.1]).astype(np.float32),
               "proprio": rng.normal(0, 1, (mcfg.proprio_dim,)).astype(np.float32)}
        spec = {"targets": (rng.uniform(-0.1, 0.1, (H, K, 3)) + [0.5, 0, 0.1]).astype(np.float32)}
        key = jax.random.PRNGKey(0)
        call = lambda: inference.infer(bundle, obs, spec, key, num_steps=num_steps)  # noqa: E731
        t0 = time.perf_counter()
        jax.block_until_ready(call())
        first = time.perf_counter() - t0
        rows[name] = {"K": K, "H": H, "first_call_s": first, "latency_ms": 1e3 * _median_time(call, repeats)}
        print(f"infer {name} (unroll_loops={mcfg.get('unroll_loops', False)}): {rows[name]}", flush=True)
    return rows


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", choices=("cpu", "gpu"), default=None, help="default: gpu if a GPU is present")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--batch", type=int, default=None, help="per-device batch (default: the preset config's)")
    p.add_argument("--infer-model", default=None, help="model preset for infer latency (default: 'default')")
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--out", default=None, help="write the results as JSON here")
    a = p.parse_args()
    coil_jax.enable_compilation_cache()
    backend = jax.default_backend()
    preset = a.preset or ("gpu" if backend == "gpu" else "cpu")
    config = train_gpu.get_config() if preset == "gpu" else train_default.get_config()
    if a.batch:
        config.per_device_batch_size = a.batch
    steps = a.steps or (20 if preset == "gpu" else 3)
    repeats = a.repeats or (50 if preset == "gpu" else 5)
    device = jax.devices()[0].device_kind
    peak = matmul_rate(8192 if backend == "gpu" else 1024, repeats=10 if backend == "gpu" else 3)
    print(f"device {device}: measured bf16 matmul {peak / 1e12:.1f} TFLOP/s", flush=True)
    train_row = bench_training(config, steps, num_points=1024, num_keypoints=64, num_frames=200, peak=peak)
    print("train:", json.dumps(train_row), flush=True)
    infer_rows = {}
    for unroll in (False, True):  # side by side: rolled loops vs straight-line (config.unroll_loops)
        mcfg = model_config(a.infer_model or "default")
        mcfg.unroll_loops = unroll
        for name, row in bench_infer(mcfg, repeats).items():
            infer_rows[name + (" unrolled" if unroll else "")] = {**row, "unroll_loops": unroll}
    result = {"device": device, "backend": backend, "preset": preset, "measured_bf16_matmul_flops": peak,
              "model_dtype": config.model.dtype, "train": train_row, "infer": infer_rows}

    print(f"\ndevice: {device} ({backend}), {jax.device_count()} device(s); measured bf16 matmul "
          f"{peak / 1e12:.1f} TFLOP/s")
    print("| model | global batch | step (ms) | samples/s | model GFLOP/step/device | MFU | "
          "XLA-compiled GFLOP | compile (s) |")
    print("|---|---|---|---|---|---|---|---|")
    t = train_row
    print(f"| {preset} ({config.model.dtype}) | {t['global_batch']} | {1e3 * t['step_s']:.1f} | "
          f"{t['samples_per_s']:.0f} | {t['flops_per_step_per_device'] / 1e9:.1f} | {100 * t['mfu']:.1f}% | "
          f"{t['xla_compiled_flops_per_step_per_device'] / 1e9:.1f} | {t['compile_s']:.1f} |")
    print("\n| infer spec (K x H) | latency (ms, batch 1, 16 flow steps) | first call (s) |")
    print("|---|---|---|")
    for name, r in infer_rows.items():
        print(f"| {name} ({r['K']} x {r['H']}) | {r['latency_ms']:.2f} | {r['first_call_s']:.1f} |")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
