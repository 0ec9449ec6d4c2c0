"""Training start-up: the programs compiled at start-up (`precompile`), in turn or side by side, against each
compiled when first called.

    python -m benchmarks.bench_startup                                  # CPU: train_default, synthetic data
    python -m benchmarks.bench_startup --preset=gpu --data=<dataset> --out=bench_startup.json

Each row is `python -m experiments.train` in a fresh process with an empty compilation cache, for
`--steps` steps with one validation at the end (the rows run one after the other, in this call). A run with
spec size buckets (4 in both presets) compiles a train step per bucket, the initialisation and the
validation program: without precompile one by one, each when first called (the loop stalls at a bucket's
first draw, wherever it falls); with it all before the first step, in turn (`precompile_workers=1`, the
GPU's default) or in threads (`precompile_workers=16`, at least one per program, as the CPU's default gives:
XLA compiles outside the GIL, but on a GPU its autotuner times kernels on the device, where compiles side by
side contend). The table gives
the logged start-up phases (coil_jax.train.loop.train) and the wall time of the whole run, the number that
a time-limited GPU call pays.

Without --data, a synthetic dataset of the collector's schema is written to a temporary folder (the
collector's shapes: 1024 points, 64 keypoints, 2 cameras, 140 frames).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time

import jax

CONFIGS = {"cpu": "experiments/configs/train_default.py", "gpu": "experiments/configs/train_gpu.py"}
PHASES = ("load", "sampler", "compile", "state", "first_step")
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# label: (config.precompile, config.precompile_workers)
VARIANTS = {"in_turn": (True, 1), "side_by_side": (True, 16), "first_call": (False, 0)}


def run_once(config: str, data: str, workdir: str, cache: str, steps: int, precompile: bool, workers: int,
             extra: list[str]) -> dict:
    """One training run in a fresh process and compilation cache: {'wall_s', phase: s, 'validation_s'}."""
    cmd = [sys.executable, "-m", "experiments.train", f"--config={config}", f"--config.data_dir={data}",
           f"--config.workdir={workdir}", f"--config.num_steps={steps}", f"--config.val_every={steps}",
           f"--config.checkpoint_every={steps}", f"--config.log_every={steps}", "--config.progress_bar=False",
           f"--config.precompile={precompile}", f"--config.precompile_workers={workers}", *extra]
    env = {**os.environ, "COIL_JAX_CACHE": cache, "PYTHONUNBUFFERED": "1"}
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    log = proc.stdout + proc.stderr
    out = {"wall_s": wall}
    for name, secs in re.findall(r"start-up: (\w+) took ([\d.]+) s", log):
        out[name + "_s"] = float(secs)
    val = re.findall(r"validation \(([\d.]+) s\)", log)
    out["validation_s"] = float(val[-1]) if val else float("nan")
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=tuple(CONFIGS), default=None, help="default: gpu if a GPU is present")
    p.add_argument("--data", default=None, help="dataset folder (default: a synthetic one)")
    p.add_argument("--steps", type=int, default=100, help="steps per run (enough to draw every size bucket)")
    p.add_argument("--override", action="append", default=[], help="extra --config.key=value for both rows")
    p.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated rows of {tuple(VARIANTS)}")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args()
    preset = args.preset or ("gpu" if jax.default_backend() == "gpu" else "cpu")
    extra = [o if o.startswith("--") else f"--config.{o}" for o in args.override]
    variants = [v for v in args.variants.split(",") if v]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown or not variants:
        p.error(f"--variants: {unknown or 'none given'}; expected a comma-separated subset of {tuple(VARIANTS)}")
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            from coil_jax.data.synthetic import make_synthetic_dataset

            data = make_synthetic_dataset(os.path.join(tmp, "data"), num_episodes=40, episodes_per_shard=20,
                                          T=140, N=1024, M=64, C=2)
        rows = []
        for label in variants:
            precompile, workers = VARIANTS[label]
            r = run_once(CONFIGS[preset], os.path.abspath(data), os.path.join(tmp, f"run_{label}"),
                         os.path.join(tmp, f"xla_{label}"), args.steps, precompile, workers, extra)
            rows.append({"variant": label, **r})
            print(f"{label}: {r['wall_s']:.1f} s", flush=True)
    device = jax.devices()[0].device_kind
    print(f"\ndevice: {device} x{jax.device_count()}, preset {preset}, {args.steps} steps + one validation, "
          "empty compilation cache per row")
    cols = ["wall_s", *(f"{k}_s" for k in PHASES), "validation_s"]
    print(f"{'variant':>14} " + " ".join(f"{c[:-2]:>11}" for c in cols))
    for r in rows:
        print(f"{r['variant']:>14} " + " ".join(f"{r.get(c, float('nan')):>11.1f}" for c in cols))
    ratios = {r["variant"]: r["wall_s"] / rows[0]["wall_s"] for r in rows[1:]}
    if ratios:
        print("wall time against " + rows[0]["variant"] + ": " + ", ".join(f"{k} {v:.2f}x" for k, v in ratios.items()))
    print("phases in s; a missing phase is nan")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"device": device, "num_devices": jax.device_count(), "preset": preset,
                       "steps": args.steps, "rows": rows, "wall_ratio_to_first_row": ratios}, f, indent=1)


if __name__ == "__main__":
    main()
