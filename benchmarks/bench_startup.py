"""Training start-up: the programs compiled side by side at start-up (`precompile`) against one at a time.

    python -m benchmarks.bench_startup                                  # CPU: train_default, synthetic data
    python -m benchmarks.bench_startup --preset=gpu --data=<dataset> --out=bench_startup.json

Each row is `python -m experiments.train` in a fresh process with an empty compilation cache, for
`--steps` steps with one validation at the end, precompile on or off (the rows run one after the other, in
this call). A run with spec size buckets (4 in both presets) compiles a train step per bucket, the
initialisation and the validation program: without precompile one by one, each when first called (the
loop stalls at a bucket's first draw, wherever it falls), with it all before the first step in threads, XLA
compiling outside the GIL. The table gives the logged start-up phases (coil_jax.train.loop.train) and the
wall time of the whole run, the number that a time-limited GPU call pays.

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


def run_once(config: str, data: str, workdir: str, cache: str, steps: int, precompile: bool,
             extra: list[str]) -> dict:
    """One training run in a fresh process and compilation cache: {'wall_s', phase: s, 'validation_s'}."""
    cmd = [sys.executable, "-m", "experiments.train", f"--config={config}", f"--config.data_dir={data}",
           f"--config.workdir={workdir}", f"--config.num_steps={steps}", f"--config.val_every={steps}",
           f"--config.checkpoint_every={steps}", f"--config.log_every={steps}", "--config.progress_bar=False",
           f"--config.precompile={precompile}", *extra]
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
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args()
    preset = args.preset or ("gpu" if jax.default_backend() == "gpu" else "cpu")
    extra = [o if o.startswith("--") else f"--config.{o}" for o in args.override]
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            from coil_jax.data.synthetic import make_synthetic_dataset

            data = make_synthetic_dataset(os.path.join(tmp, "data"), num_episodes=40, episodes_per_shard=20,
                                          T=140, N=1024, M=64, C=2)
        rows = []
        for precompile in (True, False):
            label = "precompile" if precompile else "on first call"
            r = run_once(CONFIGS[preset], os.path.abspath(data), os.path.join(tmp, f"run_{precompile}"),
                         os.path.join(tmp, f"xla_{precompile}"), args.steps, precompile, extra)
            rows.append({"variant": label, **r})
            print(f"{label}: {r['wall_s']:.1f} s", flush=True)
    device = jax.devices()[0].device_kind
    print(f"\ndevice: {device} x{jax.device_count()}, preset {preset}, {args.steps} steps + one validation, "
          "empty compilation cache per row")
    cols = ["wall_s", *(f"{k}_s" for k in PHASES), "validation_s"]
    print(f"{'variant':>14} " + " ".join(f"{c[:-2]:>11}" for c in cols))
    for r in rows:
        print(f"{r['variant']:>14} " + " ".join(f"{r.get(c, float('nan')):>11.1f}" for c in cols))
    ratio = rows[1]["wall_s"] / rows[0]["wall_s"]
    print(f"wall time, on first call / precompile: {ratio:.2f}x (phases in s; a missing phase is nan)")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"device": device, "num_devices": jax.device_count(), "preset": preset,
                       "steps": args.steps, "rows": rows, "ratio": ratio}, f, indent=1)


if __name__ == "__main__":
    main()
