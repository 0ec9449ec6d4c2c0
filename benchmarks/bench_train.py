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

`--config=experiments/configs/train_gpu_short.py` benches another training config (every row starts from it).
Variants, side by side in one run: `--variant 'label:key=value;...'` (training config, `model.` keys for the
model, e.g. 'cudnn:model.attention_impl=cudnn' or 'b256:per_device_batch_size=256;model.remat=True') and
`--infer-variant 'label:key=value;...'` (model config of the infer rows). `--profile` adds, per training
variant and for the Dense infer rows, a device-time breakdown per model scope (benchmarks/profile.py).
"""
from __future__ import annotations

import argparse
import json
import time

import coil_jax
import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import profile as profiling
from benchmarks.common import apply_overrides, load_config_file, parse_variant
from benchmarks.flops import model_flops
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


def bench_training(config, steps: int, num_points: int, num_keypoints: int, num_frames: int, peak: float,
                   profile: bool = False):
    """One row: the training step's time, FLOPs and MFU. With spec size buckets (augment.size_buckets),
    each bucket's program is timed and the row is their expectation (time, FLOPs, samples/s at the
    buckets' probabilities), as a long run would see it; per-bucket rows go under 'buckets'."""
    configs, probs = loop.bucket_configs(config)
    if len(configs) == 1:
        return _bench_program(config, steps, num_points, num_keypoints, num_frames, peak, profile)
    rows = []
    for bc, prob in zip(configs, probs):
        overrides = {k: bc.augment[k] for k in ("h_min", "h_max", "k_min", "k_max")}
        r = _bench_program(bc, steps, num_points, num_keypoints, num_frames, peak, profile=False)
        rows.append({**r, "bucket": overrides, "probability": prob})
        print(f"  bucket H<={overrides['h_max']} K<={overrides['k_max']} (p={prob:.3f}): "
              f"{1e3 * r['step_s']:.1f} ms, {r['flops_per_step_per_device'] / 1e9:.0f} GFLOP", flush=True)
    step_s = sum(r["probability"] * r["step_s"] for r in rows)
    flops = sum(r["probability"] * r["flops_per_step_per_device"] for r in rows)
    xla = sum(r["probability"] * r["xla_compiled_flops_per_step_per_device"] for r in rows)
    B = rows[0]["global_batch"]
    return {"global_batch": B, "devices": rows[0]["devices"], "compile_s": sum(r["compile_s"] for r in rows),
            "step_s": step_s, "samples_per_s": B / step_s, "flops_per_step_per_device": flops,
            "xla_compiled_flops_per_step_per_device": xla, "xla_lowered_flops": float("nan"),
            "mfu": flops / step_s / peak if peak > 0 else float("nan"), "loss": rows[-1]["loss"],
            "params": rows[0]["params"], "buckets": rows}


def _bench_program(config, steps: int, num_points: int, num_keypoints: int, num_frames: int, peak: float,
                   profile: bool = False):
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
    # Model FLOPs: matmuls + convolutions of the step's jaxpr (benchmarks/flops.py). XLA's cost analysis is
    # reported beside it: on the GPU it misses the cuBLAS/cuDNN custom calls (the H100 runs printed 0.5 and
    # 1.3 TFLOP for this step) and gives nothing for the lowered program; on the CPU it is a cross-check.
    flops = model_flops(step, state, batch, norm, lr)
    compiled_flops = _cost_flops(compiled)
    lowered_flops = _cost_flops(lowered)
    for _ in range(2):  # warm-up
        state, metrics = compiled(state, batch, norm, lr)
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    for _ in range(steps):
        state, metrics = compiled(state, batch, norm, lr)
    jax.block_until_ready(state)
    dt = (time.perf_counter() - t0) / steps
    n_dev = jax.device_count()
    row = {"global_batch": B, "devices": n_dev, "compile_s": compile_s, "step_s": dt,
           "samples_per_s": B / dt, "flops_per_step_per_device": flops,
           "xla_compiled_flops_per_step_per_device": compiled_flops, "xla_lowered_flops": lowered_flops,
           "mfu": flops / dt / peak if peak > 0 else float("nan"), "loss": float(metrics["loss"]),
           "params": sum(int(np.prod(x.shape)) for x in jax.tree.leaves(state["params"]))}
    if profile:
        box = [state]

        def call():  # threads the (donated) state through the profiled steps
            box[0], m = compiled(box[0], batch, norm, lr)
            return m["loss"]

        row["profile"] = profiling.device_time_breakdown(call, compiled.as_text(), calls=5, depth=4)
        _print_profile("training step", row["profile"])
    return row


def bench_infer(mcfg, repeats: int, num_points: int = 1024, num_steps: int = 16, label: str = "",
                profile: bool = False, specs=tuple(SPECS)):
    from coil_jax.policy.model import init_params

    params = init_params(mcfg, jax.random.PRNGKey(0))
    bundle = inference.make_bundle(params, mcfg, identity_norm(mcfg.action_dim, mcfg.proprio_dim))
    rng = np.random.default_rng(1)
    rows = {}
    for name in specs:
        K, H = SPECS[name]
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
        if profile and name == "Dense":
            hlo = inference.make_infer(mcfg, num_steps).lower(bundle, obs, spec, key).compile().as_text()
            rows[name]["profile"] = profiling.device_time_breakdown(call, hlo, calls=10, depth=4)
            _print_profile(f"infer {name} ({label})", rows[name]["profile"])
        print(f"infer {name} ({label}): latency {rows[name]['latency_ms']:.2f} ms, first call {first:.1f} s",
              flush=True)
    return rows



def _write(path, result) -> None:
    if path:
        with open(path, "w") as f:
            json.dump(result, f, indent=2)


def _print_profile(title: str, rep: dict) -> None:
    print(f"\nprofile: {title}")
    print(profiling.format_report(rep))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", choices=("cpu", "gpu"), default=None, help="default: gpu if a GPU is present")
    p.add_argument("--config", default=None, help="training config file of every row (default: the preset's, "
                   "train_gpu.py or train_default.py), e.g. experiments/configs/train_gpu_short.py")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--batch", type=int, default=None, help="per-device batch (default: the preset config's)")
    p.add_argument("--infer-model", default=None, help="model preset for infer latency (default: 'default')")
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--variant", action="append", default=[],
                   help="extra training row 'label:key=value;...' (train config; model.* keys), repeatable")
    p.add_argument("--infer-variant", action="append", default=[],
                   help="infer row 'label:key=value;...' over the model config, repeatable "
                        "(default: 'rolled:unroll_loops=False' and 'unrolled:unroll_loops=True')")
    p.add_argument("--profile", action="store_true", help="device-time breakdown per model scope")
    p.add_argument("--specs", default=",".join(SPECS), help=f"infer specs, a subset of {','.join(SPECS)}")
    p.add_argument("--skip-train", action="store_true")
    p.add_argument("--no-default", action="store_true", help="training rows: only the --variant ones")
    p.add_argument("--skip-infer", action="store_true")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    a = p.parse_args()
    coil_jax.enable_compilation_cache()
    backend = jax.default_backend()
    preset = a.preset or ("gpu" if backend == "gpu" else "cpu")
    base = train_gpu.get_config if preset == "gpu" else train_default.get_config
    if a.config:
        base = lambda: load_config_file(a.config)  # noqa: E731
    steps = a.steps or (20 if preset == "gpu" else 3)
    repeats = a.repeats or (50 if preset == "gpu" else 5)
    device = jax.devices()[0].device_kind
    peak = matmul_rate(8192 if backend == "gpu" else 1024, repeats=10 if backend == "gpu" else 3)
    print(f"device {device}: measured bf16 matmul {peak / 1e12:.1f} TFLOP/s", flush=True)

    train_rows = {}
    rows = ([] if a.no_default else [("default", {})]) + [parse_variant(v) for v in a.variant]
    for label, overrides in ([] if a.skip_train else rows):
        config = base()
        if a.batch:
            config.per_device_batch_size = a.batch
        apply_overrides(config, overrides)
        try:
            row = bench_training(config, steps, num_points=1024, num_keypoints=64, num_frames=200, peak=peak,
                                 profile=a.profile)
        except Exception as e:  # noqa: BLE001 -- e.g. out of memory: record it, go on with the next row
            row = {"error": f"{type(e).__name__}: {str(e)[:300]}"}
        train_rows[label] = {**row, "overrides": overrides, "dtype": config.model.dtype}
        _write(a.out, {"device": device, "train": train_rows})  # partial results survive a timeout
        print(f"train {label}:", json.dumps({k: v for k, v in row.items() if k != "profile"}), flush=True)

    infer_rows = {}
    ivariants = [parse_variant(v) for v in a.infer_variant] or [
        ("rolled", {"unroll_loops": False}), ("unrolled", {"unroll_loops": True})]
    for label, overrides in ([] if a.skip_infer else ivariants):
        mcfg = apply_overrides(model_config(a.infer_model or "default"), overrides)
        try:
            rows = bench_infer(mcfg, repeats, label=label, profile=a.profile, specs=a.specs.split(","))
        except Exception as e:  # noqa: BLE001
            rows = {"error": {"K": 0, "H": 0, "error": f"{type(e).__name__}: {str(e)[:300]}"}}
        for name, row in rows.items():
            infer_rows[f"{name} {label}"] = {**row, "variant": label, "overrides": overrides}
        _write(a.out, {"device": device, "train": train_rows, "infer": infer_rows})
    result = {"device": device, "backend": backend, "preset": preset, "measured_bf16_matmul_flops": peak,
              "train": train_rows, "infer": infer_rows}

    print(f"\ndevice: {device} ({backend}), {jax.device_count()} device(s); measured bf16 matmul "
          f"{peak / 1e12:.1f} TFLOP/s")
    print("| training variant | params | global batch | step (ms) | samples/s | model GFLOP/step/device | MFU | "
          "XLA-compiled GFLOP | compile (s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for label, t in train_rows.items():
        if "error" in t:
            print(f"| {label} | {t['error'][:80]} |")
            continue
        print(f"| {label} ({t['dtype']}) | {t['params'] / 1e6:.1f} M | {t['global_batch']} | {1e3 * t['step_s']:.1f} | "
              f"{t['samples_per_s']:.0f} | {t['flops_per_step_per_device'] / 1e9:.1f} | {100 * t['mfu']:.1f}% | "
              f"{t['xla_compiled_flops_per_step_per_device'] / 1e9:.1f} | {t['compile_s']:.1f} |")
    print("\n| infer spec (K x H), variant | latency (ms, batch 1, 16 flow steps) | first call (s) |")
    print("|---|---|---|")
    for name, r in infer_rows.items():
        if "error" in r:
            print(f"| {name} | {r['error'][:80]} | |")
            continue
        print(f"| {name} ({r['K']} x {r['H']}) | {r['latency_ms']:.2f} | {r['first_call_s']:.1f} |")
    _write(a.out, result)


if __name__ == "__main__":
    main()
