"""Physics throughput of the full randomised scene vs the reference scene (`make bench-sim`).

    python -m benchmarks.bench_sim [--batch-sizes=1,8,64] [--steps=20] [--out=bench_sim.json] [--cache]
        [--variant "condim3:scene_config.pad_condim=3" ...]

For each scene (reference = arm + one cube with Playground PandaPickCube settings; full = the slot scene
with per-env randomised models) and batch size E: one jitted program runs `--steps` control steps
(lax.scan, ctrl_dt / sim_dt physics substeps each, a sinusoidal arm target) for E envs. Reported:
compile time of that program (the persistent cache is off unless --cache, so it is a real compile),
physics steps per second (E * steps * substeps / wall time, after a warm-up call, block_until_ready),
and the full / reference ratio. Also the MJX cost drivers per scene: candidate geom pairs, pairs kept
by max_geom_pairs, contact slots (ncon) and constraint rows (nefc).
`--impl warp` runs both scenes on MuJoCo Warp's kernels instead of MJX's JAX code (needs warp-lang; the
ratio is then Warp's); ncon / nefc are then the per-env buffers, and each row adds the contacts and rows
really used at the end of the timed call.
Defaults: --batch-sizes=1,8,64 on the CPU, 1,64,512,4096,8192 on a GPU.
`--profile` adds, per scene at its largest batch, the device time per MJX stage (kinematics, collision,
constraint assembly, solver, ...; `benchmarks.profile.mjx_stage_scopes`) from a jax.profiler trace of the
timed executable (on a GPU also set XLA_FLAGS=--xla_gpu_enable_command_buffer= so kernels keep their names).
"""
import argparse
import contextlib
import json
import platform
import subprocess
import sys
import tempfile
import time

import coil_jax  # noqa: E402  (platform flags before jax initialises)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco.mjx._src import collision_driver  # noqa: E402

from benchmarks.common import apply_overrides, parse_variant  # noqa: E402
from coil_jax.sim import Env, default_config, reference_config  # noqa: E402

CPU_BATCHES = "1,8,64"
GPU_BATCHES = "1,64,512,4096,8192"


def cost_drivers(env: Env) -> dict:
    """Geom pairs / contacts / constraint rows MJX allocates for this scene."""
    m = env.mj_model
    groups = collision_driver._geom_groups(m)
    mgp = collision_driver._numeric(m, "max_geom_pairs")
    mcp = collision_driver._numeric(m, "max_contact_points")
    kept = sum(len(v) if (mgp < 0 or set(k.types) & {mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_HFIELD})
               else min(len(v), mgp) for k, v in groups.items())
    d = env._data0
    out = {"impl": env.impl, "geom_pairs": sum(len(v) for v in groups.values()), "geom_pairs_kept": kept,
           "max_geom_pairs": mgp, "max_contact_points": mcp, "nq": m.nq, "nv": m.nv, "ngeom": m.ngeom}
    if env.impl == "warp":  # buffers per env, filled only by contacts and rows that exist
        return {**out, "ncon": int(env.config.warp.nconmax), "nefc": int(env.config.warp.njmax)}
    return {**out, "ncon": int(d._impl.ncon), "nefc": int(d._impl.nefc)}


def warp_buffer_use(env: Env, state) -> dict:
    """impl="warp": the largest contact count (whole batch) and constraint rows (one env) of `state`
    against their buffers; a full buffer means contacts were dropped (raise config.warp.*)."""
    if env.impl != "warp":
        return {}
    E = int(state.nan.shape[0])
    nacon = int(np.asarray(state.data._impl.nacon).max())
    nefc = int(np.asarray(state.data._impl.nefc).max())
    return {"warp_nacon": nacon, "warp_naconmax": int(env.config.warp.nconmax) * E,
            "warp_nefc_max": nefc, "warp_njmax": int(env.config.warp.njmax)}


def c_active_contacts(env: Env, state, scene) -> int:
    """Contacts MuJoCo C finds in env 0's settled state (how many of MJX's slots are really in use)."""
    m = env.c_model(scene, 0)
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(state.data.qpos[0])
    mujoco.mj_forward(m, d)
    return int(d.ncon)


def make_rollout(env: Env, steps: int):
    """jit(state -> state): `steps` control steps of all envs, arm target = home + a slow sinusoid."""
    home = jnp.asarray(env.home_ctrl)
    amp = jnp.array([0.2, 0.15, 0.0, -0.15, 0.0, 0.1, 0.0, 0.0])
    step = jax.vmap(env.step_one)

    def rollout(state):
        def body(st, k):
            ctrl = home + amp * jnp.sin(2 * jnp.pi * k / steps)
            return step(st, jnp.broadcast_to(ctrl, st.data.ctrl.shape)), None

        state, _ = jax.lax.scan(body, state, jnp.arange(steps))
        return state

    return jax.jit(rollout)


def max_drift_mm(env: Env, before, after, scene) -> float:
    """Largest displacement (mm) of an active object/container over the timed run (the arm never reaches
    them, so anything above ~1 mm means the contact budget is too small to hold resting objects)."""
    if env.layout is None:
        adr, active = [env.mj_model.jnt_qposadr[env.mj_model.joint("cube_free").id]], None
    else:
        adr, active = env.layout.slot_qpos_adr, np.asarray(scene.active)
    q0, q1 = np.asarray(before.data.qpos), np.asarray(after.data.qpos)
    d = np.stack([np.linalg.norm(q1[:, a:a + 3] - q0[:, a:a + 3], axis=-1) for a in adr], axis=1)
    if active is not None:
        d = np.where(active, d, 0.0)
    return float(d.max() * 1e3)


def scene_config(name: str, overrides: dict | None = None, impl: str = "jax"):
    """Env config of a benchmarked scene with `overrides` (a variant's reach the full scene only, so the
    reference stays Playground's; --set's reach both) and `impl` (MJX's backend). scene_config holds only
    overrides (SceneConfig checks their names when the Env builds it)."""
    cfg = default_config() if name == "full" else reference_config()
    cfg.impl = impl
    return apply_overrides(cfg, overrides or {}, open_keys=("scene_config",))


def bench_scene(name: str, batch_sizes, steps: int, max_distinct: int, cfg, profile: bool = False) -> list:
    env = Env(cfg)
    drivers = cost_drivers(env)
    print(f"[{name}] {drivers}", flush=True)
    rows = []
    t0 = time.perf_counter()
    pool = env.sample_scenes(0, min(max(batch_sizes), max_distinct))  # host sampling is slow: once
    sample_s = time.perf_counter() - t0
    n_pool = pool.qpos.shape[0]
    for E in batch_sizes:
        n_distinct = min(E, n_pool)
        reps = -(-E // n_distinct)  # tile distinct scenes (the physics cost does not depend on it)
        scene = jax.tree_util.tree_map(lambda x: jnp.concatenate([x[:n_distinct]] * reps)[:E], pool)
        rollout = make_rollout(env, steps)
        state = env.init(jax.random.split(jax.random.key(0), E), scene)
        t0 = time.perf_counter()
        compiled = rollout.lower(state).compile()
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        state = jax.block_until_ready(compiled(state))  # warm-up; also settles the scene
        first_call_s = time.perf_counter() - t0  # Warp compiles its kernels (once, cached on disk) here
        settled = state
        run_s = float("inf")
        for _ in range(2):  # best of two timed calls
            t0 = time.perf_counter()
            out = jax.block_until_ready(compiled(state))
            run_s = min(run_s, time.perf_counter() - t0)
        phys = E * steps * env.n_substeps
        row = {"scene": name, "batch": E, "distinct_scenes": n_distinct, "compile_s": compile_s,
               "first_call_s": first_call_s,
               "run_s": run_s, "physics_steps": phys, "steps_per_s": phys / run_s,
               "nan_envs": int(np.asarray(out.nan).sum()), "sample_s": sample_s,
               "max_drift_mm": max_drift_mm(env, settled, out, scene), **drivers, **warp_buffer_use(env, out)}
        if E == batch_sizes[0]:
            row["c_active_contacts_env0"] = c_active_contacts(env, state, scene)
        if profile and E == max(batch_sizes):
            from benchmarks import profile as profiling
            held = {"s": out}

            def call():
                held["s"] = compiled(held["s"])
                return held["s"]

            prof = profiling.device_time_breakdown(call, compiled.as_text(), calls=2, depth=3)
            # device ns per env and physics step: what the full / reference ratio is made of
            row["profile"] = {k: prof[k] for k in ("wall_ms", "device_busy_ms", "kernels_per_call", "warning")}
            row["profile"]["ns_per_env_step"] = {s["scope"]: 1e6 * s["ms"] / phys for s in prof["scope_kinds"][:20]}
            row["profile"]["ns_per_env_step_total"] = 1e6 * prof["device_busy_ms"] / phys
            print(profiling.format_report(prof, top_scopes=14, top_ops=0), flush=True)
        rows.append(row)
        print(f"[{name}] E={E:5d} compile {compile_s:7.1f} s  {row['steps_per_s']:10.0f} physics steps/s"
              f"  (nan envs {row['nan_envs']}, max object drift {row['max_drift_mm']:.2f} mm"
              + (f"; Warp contacts {row['warp_nacon']} / {row['warp_naconmax']}, rows per env "
                 f"{row['warp_nefc_max']} / {row['warp_njmax']}" if "warp_nacon" in row else "") + ")", flush=True)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch-sizes", default=None, help=f"comma list (default CPU {CPU_BATCHES}, GPU {GPU_BATCHES})")
    p.add_argument("--steps", type=int, default=20, help="control steps per timed call")
    p.add_argument("--scenes", default="reference,full")
    p.add_argument("--max-distinct", type=int, default=256, help="distinct scenes sampled per batch (tiled)")
    p.add_argument("--out", default="bench_sim.json")
    p.add_argument("--cache", action="store_true", help="use the persistent compilation cache")
    p.add_argument("--impl", default="jax", choices=("jax", "warp"),
                   help="MJX backend of every scene: its JAX code or MuJoCo Warp's kernels (warp-lang)")
    p.add_argument("--set", default="", help="'key=value;...' over every scene's env config, e.g. "
                   "'warp.nconmax=32;warp.njmax=200' (the variants' overrides come after it)")
    p.add_argument("--variant", action="append", default=[],
                   help="extra full-scene run 'label:key=value;...' over the env config, e.g. "
                   "'condim3:scene_config.pad_condim=3' or 'mcp24:solver.max_contact_points=24' (repeatable)")
    p.add_argument("--profile", action="store_true", help="device time per MJX stage at each scene's largest "
                   "batch (no persistent cache: its entries keep the op metadata of the run that wrote them)")
    p.add_argument("--variant-batch-sizes", default=None, help="batch sizes of the --variant runs (default: all; "
                   "each must also be in --batch-sizes, for the ratio)")
    args = p.parse_args(argv)
    args.set_overrides = parse_variant(f"set:{args.set}")[1] if args.set else {}
    if args.cache and not args.profile:
        coil_jax.enable_compilation_cache()
    from benchmarks.profile import mjx_stage_scopes
    with (mjx_stage_scopes() if args.profile else contextlib.nullcontext()):
        rows, sweep, batches = _run(args)
    _report(args, rows, sweep, batches)


def _run_alone(args, scene: str, batches, assigns: str, out: str) -> list:
    """One scene in a child process (its rows). Warp replays CUDA graphs it captures on XLA's stream, and
    XLA unloading an earlier scene's freed programs mid-capture invalidates the capture (seen on an H200,
    session 47: the full scene failed after the reference in one process), so with Warp each scene runs
    alone."""
    cmd = [sys.executable, "-m", "benchmarks.bench_sim", "--impl", args.impl, "--scenes", scene,
           "--batch-sizes", ",".join(map(str, batches)), "--steps", str(args.steps),
           "--max-distinct", str(args.max_distinct), "--out", out] + (["--set", assigns] if assigns else [])
    cmd += ["--cache"] * args.cache + ["--profile"] * args.profile
    subprocess.run(cmd, check=True)
    with open(out) as f:
        return json.load(f)["rows"]


def _run(args):
    backend = jax.default_backend()
    batches = [int(b) for b in (args.batch_sizes or (CPU_BATCHES if backend == "cpu" else GPU_BATCHES)).split(",")]
    common = args.set_overrides
    vbatches = [int(b) for b in args.variant_batch_sizes.split(",")] if args.variant_batch_sizes else batches
    if args.impl == "warp" and len(args.scenes.split(",")) + len(args.variant) > 1:
        rows, sweep = [], []
        with tempfile.TemporaryDirectory() as tmp:
            for name in args.scenes.split(","):
                rows += _run_alone(args, name, batches, args.set, f"{tmp}/{name}.json")
            for i, text in enumerate(args.variant):
                label, overrides = parse_variant(text)
                assigns = ";".join(x for x in (args.set, text.partition(":")[2]) if x)
                for r in _run_alone(args, "full", vbatches, assigns, f"{tmp}/variant{i}.json"):
                    sweep.append({**r, "scene": f"full[{label}]", "overrides": overrides})
        return rows, sweep, batches
    rows = []
    for name in args.scenes.split(","):
        rows += bench_scene(name, batches, args.steps, args.max_distinct, scene_config(name, common, args.impl),
                            args.profile)
    sweep = []
    for text in args.variant:
        label, overrides = parse_variant(text)
        for r in bench_scene(f"full[{label}]", vbatches, args.steps, args.max_distinct,
                             scene_config("full", {**common, **overrides}, args.impl), args.profile):
            r["overrides"] = overrides
            sweep.append(r)
    return rows, sweep, batches


def _report(args, rows, sweep, batches):
    backend = jax.default_backend()
    by = {(r["scene"], r["batch"]): r for r in rows}
    print(f"\ndevice: {jax.devices()[0].device_kind} ({backend}), jax {jax.__version__}, "
          f"mujoco {mujoco.__version__}, MJX impl {args.impl}, steps {args.steps} x "
          f"{Env(reference_config()).n_substeps} substeps")
    print(f"{'E':>6} | {'ref steps/s':>12} {'ref compile':>11} | {'full steps/s':>12} {'full compile':>12} | "
          f"{'full/ref':>8}")
    for E in batches:
        ref, full = by.get(("reference", E)), by.get(("full", E))
        ratio = full["steps_per_s"] / ref["steps_per_s"] if ref and full else float("nan")
        fmt = lambda r: (f"{r['steps_per_s']:12.0f} {r['compile_s']:10.1f}s" if r else f"{'-':>12} {'-':>11}")
        print(f"{E:>6} | {fmt(ref)} | {fmt(full)}  | {ratio:8.2f}")
        for r in (ref, full):
            if r:
                r["ratio_full_over_ref"] = ratio
    for name in args.scenes.split(","):
        r = by[(name, batches[0])]
        print(f"{name:>9}: geom pairs {r['geom_pairs']} (kept {r['geom_pairs_kept']}, max_geom_pairs "
              f"{r['max_geom_pairs']}), ncon {r['ncon']} (max_contact_points {r['max_contact_points']}), "
              f"nefc {r['nefc']}, C active contacts {r.get('c_active_contacts_env0')}")
    ref_by_e = {r["batch"]: r for r in rows if r["scene"] == "reference"}
    for r in sweep:
        ref = ref_by_e.get(r["batch"])
        r["ratio_full_over_ref"] = r["steps_per_s"] / ref["steps_per_s"] if ref else float("nan")
        print(f"{r['scene']:>24} E={r['batch']:5d}: {r['steps_per_s']:10.0f} steps/s, ratio "
              f"{r['ratio_full_over_ref']:.2f}, ncon {r['ncon']}, nefc {r['nefc']}, pairs kept "
              f"{r['geom_pairs_kept']}, nan envs {r['nan_envs']}, max drift {r['max_drift_mm']:.2f} mm")
    profiled = [r for r in rows + sweep if "profile" in r]
    if profiled:
        stages = list(dict.fromkeys(s for r in profiled for s in list(r["profile"]["ns_per_env_step"])[:10]))
        print("\ndevice ns per env and physics step, per MJX stage:")
        print(f"{'stage':<40} " + " ".join(f"{r['scene'] + '@' + str(r['batch']):>18}" for r in profiled))
        for s in stages + ["(total)"]:
            vals = [r["profile"]["ns_per_env_step_total"] if s == "(total)"
                    else r["profile"]["ns_per_env_step"].get(s, 0.0) for r in profiled]
            print(f"{s[:40]:<40} " + " ".join(f"{v:18.1f}" for v in vals))
    rows += sweep
    meta = {"device": str(jax.devices()[0].device_kind), "backend": backend, "jax": jax.__version__,
            "mujoco": mujoco.__version__, "host": platform.node(), "steps": args.steps,
            "persistent_cache": args.cache and not args.profile, "impl": args.impl,
            "set": args.set_overrides}
    with open(args.out, "w") as f:
        json.dump({"meta": meta, "rows": rows}, f, indent=1, default=str)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
