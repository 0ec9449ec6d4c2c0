"""MuJoCo Warp against MJX's JAX code on the same scenes (needs warp-lang: pip install '.[warp]'), and the
collector's grasps against MuJoCo C.

    python -m benchmarks.check_warp [--envs=64] [--steps=5] [--tasks=pick_place] [--collect=16]
                                    [--impls=jax,warp] [--ctrl-interp=linear] [--out=check_warp.json]

Env: `--envs` full scenes reset and stepped `--steps` control steps with a moving arm target on both backends;
prints the largest joint (rad) and object-position (m) difference per step. Tasks: each task's oracle on its
3 seed-0 evaluation scenes on both backends; prints the successes and the keypoints' distance (m).
Collect: one `--collect`-env shard of the default collection on each of `--impls`, and every random 6-DoF
episode of the first impl's shard replayed in MuJoCo C (`coil_jax.data.replay`), as collected and without the
arm's torque limits; prints each episode's `held` check (the grasped body still in the gripper from lift to
release) per engine and the share of C's substeps with an arm joint at its torque limit. `--ctrl-interp` sets
the collection's sim.ctrl_interp ("linear": targets ramped across the substeps, the default; "hold").
"""
import argparse
import json
import time

import coil_jax  # noqa: E402  (platform flags before jax initialises)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from coil_jax.sim import Env, default_config  # noqa: E402


def check_env(num_envs: int, steps: int) -> list:
    envs = {}
    for impl in ("jax", "warp"):
        c = default_config()
        c.impl = impl
        envs[impl] = Env(c)
    scene = envs["jax"].sample_scenes(0, num_envs)
    st = {k: e.reset(jax.random.split(jax.random.key(0), num_envs), scene) for k, e in envs.items()}
    adr = np.asarray(envs["jax"].layout.slot_qpos_adr)
    rows = []
    for k in range(steps):
        ctrl = jnp.tile(jnp.asarray(envs["jax"].home_ctrl), (num_envs, 1)).at[:, [0, 1, 3]].add(0.01 * (k + 1))
        st = {i: envs[i].step(s, ctrl) for i, s in st.items()}
        q, w = np.asarray(st["jax"].data.qpos), np.asarray(st["warp"].data.qpos)
        rows.append({"step": k, "joint_err_rad": float(np.abs(q[:, :7] - w[:, :7]).max()),
                     "object_err_m": float(max(np.abs(q[:, a:a + 3] - w[:, a:a + 3]).max() for a in adr)),
                     "nan_jax": int(st["jax"].nan.sum()), "nan_warp": int(st["warp"].nan.sum())})
        print(rows[-1], flush=True)
    return rows


def check_oracle(task: str) -> dict:
    from coil_jax.eval.rollout import Evaluator, eval_config

    out = {}
    for impl in ("warp", "jax"):
        t0 = time.perf_counter()
        ev = Evaluator(task, eval_config(impl=impl))
        r = ev.run_oracle(ev.make_batch(seed=0, num_envs=3))
        out[impl] = {"success": np.asarray(r["success"]).tolist(), "s": time.perf_counter() - t0,
                     "keypoints": np.asarray(r["keypoints"])}
    d = np.linalg.norm(out["warp"].pop("keypoints") - out["jax"].pop("keypoints"), axis=-1)
    row = {"task": task, **{f"{k}_success": v["success"] for k, v in out.items()},
           **{f"{k}_s": v["s"] for k, v in out.items()},
           "keypoint_err_median_m": float(np.median(d)), "keypoint_err_max_m": float(d.max())}
    print(row, flush=True)
    return row


def check_collect(num_envs: int, impls: list, ctrl_interp: str = "linear") -> dict:
    from coil_jax.data import collect, replay
    from coil_jax.data import primitives as prim

    outs, col = {}, None
    for impl in impls:
        cfg = collect.default_config()
        cfg.num_envs = num_envs
        cfg.sim.impl = impl
        cfg.sim.ctrl_interp = ctrl_interp
        c = collect.Collector(cfg)
        col = col or c
        o = c.run_shard(0, prefetch_next=False)
        c.close()
        outs[impl] = o
        print({"impl": impl, "kept": int(o["success"].sum()), "of": num_envs,
               "failed": {k: int((~np.asarray(v, bool)).sum()) for k, v in o["why"].items()
                          if np.asarray(v).dtype == bool}}, flush=True)
    ref = outs[impls[0]]
    params = col.sample(0)
    rows = []
    for e in np.nonzero(ref["primitive"] == prim.RANDOM_6DOF)[0]:
        g = int(ref["grasp_slot"][e])
        r = replay.replay_in_mujoco(col, params, int(e), ref["actions"][e])
        c_hold = replay.hold_check(col.cfg, r["slot_pos"], r["tcp_pose"], g)
        # the same without the arm's torque limits (MJX's JAX implicitfast damps a clamped actuator, C does not)
        r_free = replay.replay_in_mujoco(col, params, int(e), ref["actions"][e], unclamped=range(7))
        c_free = replay.hold_check(col.cfg, r_free["slot_pos"], r_free["tcp_pose"], g)
        row = {"env": int(e), **{f"{k}_held": bool(o["why"]["held"][e]) for k, o in outs.items()},
               "mujoco_c_held": c_hold["held"], "mujoco_c_hold_dev_m": round(c_hold["hold_dev"], 4),
               # share of the episode's substeps with any arm joint at its torque limit (C, as collected)
               "mujoco_c_arm_saturated": round(float(r["saturated"][:, :, :7].any(-1).mean()), 4),
               "mujoco_c_unclamped_arm_held": c_free["held"],
               "mujoco_c_unclamped_arm_hold_dev_m": round(c_free["hold_dev"], 4),
               f"{impls[0]}_hold_dev_m": round(replay.hold_check(col.cfg, ref["slot_pos"][e], ref["tcp_pose"][e],
                                                                 g)["hold_dev"], 4)}
        rows.append(row)
        print(row, flush=True)
    summary = {f"{k}_held": sum(r[f"{k}_held"] for r in rows) for k in [*outs, "mujoco_c", "mujoco_c_unclamped_arm"]}
    print({"random_6dof_episodes": len(rows), **summary}, flush=True)
    return {"episodes": rows, "summary": summary}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--tasks", default="", help="comma list of evaluation tasks whose oracle to compare")
    p.add_argument("--collect", type=int, default=0, help="envs of the collection shard to compare (0: none)")
    p.add_argument("--impls", default="jax,warp", help="backends the collection runs on (the first is replayed in C)")
    p.add_argument("--ctrl-interp", default="linear", help="the collection's config.sim.ctrl_interp")
    p.add_argument("--out", default="check_warp.json")
    args = p.parse_args(argv)
    coil_jax.enable_compilation_cache()
    res = {"device": str(jax.devices()[0].device_kind), "env": check_env(args.envs, args.steps) if args.envs else [],
           "oracle": [check_oracle(t) for t in args.tasks.split(",") if t],
           "collect": check_collect(args.collect, args.impls.split(","), args.ctrl_interp) if args.collect else {}}
    with open(args.out, "w") as f:
        json.dump(res, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
