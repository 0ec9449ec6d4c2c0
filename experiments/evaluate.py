"""Closed-loop evaluation of a trained policy in MJX on held-out objects.

    python -m experiments.evaluate --checkpoint=runs/default/checkpoints --task=sweeping \
        --granularity=sparse --episodes=100 [--num_envs=10] [--videos=0,3] [--out=runs/eval]

Episodes run batched (`num_envs` per compiled program); specs come from the scripted oracle's tracked
keypoints at the chosen granularity (coil_jax/eval/specs.py). Prints the table, writes
<out>/<task>_<granularity>.json (summary + per-episode results) and, with --videos, GIFs of the chosen
episodes with the specified flow (targets, dashed) and the executed flow (ground-truth keypoints) drawn in.
`--checkpoint=random` evaluates an untrained tiny policy (pipeline smoke test).
"""
from __future__ import annotations

import json
import os

from absl import app, flags

_CKPT = flags.DEFINE_string("checkpoint", None, "checkpoint directory (or 'random')", required=True)
_TASK = flags.DEFINE_enum("task", "sweeping", ["sweeping", "pick_place", "place_beside"], "evaluation task")
_GRAN = flags.DEFINE_string("granularity", "sparse", "sparse|medium|dense|sparse_real|medium_real|dense_real|all")
_EPISODES = flags.DEFINE_integer("episodes", 100, "episodes per granularity")
_NUM_ENVS = flags.DEFINE_integer("num_envs", 10, "episodes per compiled batch")
_SEED = flags.DEFINE_integer("seed", 0, "scene seed")
_OUT = flags.DEFINE_string("out", "runs/eval", "output directory")
_VIDEOS = flags.DEFINE_string("videos", "", "comma-separated episode indices to save as GIFs")


def random_policy(seed: int = 0, preset: str = "tiny"):
    """An untrained COIL policy with identity normalisation, as a LoadedPolicy (pipeline smoke tests)."""
    import jax
    import numpy as np

    from coil_jax.policy import init_params, model_config
    from coil_jax.policy.inference import LoadedPolicy, make_bundle, make_infer

    cfg = model_config(preset)
    variables = init_params(cfg, jax.random.key(seed))
    stats = {"action_mean": np.zeros(10), "action_std": np.ones(10), "proprio_mean": np.zeros(cfg.proprio_dim),
             "proprio_std": np.ones(cfg.proprio_dim)}
    return LoadedPolicy(params=make_bundle(variables, cfg, stats), config=cfg, model_config=cfg,
                        norm_stats=stats, infer=make_infer(cfg))


def load(checkpoint: str, seed: int = 0):
    if checkpoint == "random":
        return random_policy(seed)
    import coil_jax

    return coil_jax.load_policy(checkpoint)


def format_table(rows: list[dict], title: str = "") -> str:
    head = f"{'task':<13} {'granularity':<12} {'success':>9} {'95% CI':>15} {'track err (m)':>14} {'n':>4}"
    lines = ([title] if title else []) + [head, "-" * len(head)]
    for r in rows:
        te = "-" if r["tracking_error"] is None else f"{r['tracking_error']:.3f}"
        lo, hi = r["ci95"]
        lines.append(f"{r['task']:<13} {r['granularity']:<12} {100 * r['success_rate']:>8.1f}% "
                     f"[{100 * lo:>5.1f}, {100 * hi:>5.1f}]% {te:>14} {r['n']:>4}")
    return "\n".join(lines)


def save_video(path: str, record: dict, env_index: int, fps: int = 10, stride: int = 2) -> str:
    """GIF of one episode: specified flow (targets, dashed, per keypoint) and executed keypoints / TCP path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.animation import FuncAnimation, PillowWriter

    e = env_index
    km = np.asarray(record["spec_keypoint_mask"][e])
    sm = np.asarray(record["spec_step_mask"][e])
    targets = np.asarray(record["spec_targets"][e])[sm][:, km]  # [H, K, 3]
    kp = np.asarray(record["keypoints"][e])[:, km]  # [T, K, 3]
    tracked = np.asarray(record["tracked"][e])[:, km]
    tcp = np.asarray(record["tcp"][e])
    fig = plt.figure(figsize=(5, 4))
    ax = fig.add_subplot(projection="3d")
    allp = np.concatenate([targets.reshape(-1, 3), kp.reshape(-1, 3), tcp])
    lo, hi = allp.min(0) - 0.02, allp.max(0) + 0.02
    colors = plt.cm.viridis(np.linspace(0, 1, targets.shape[1]))

    def draw(t):
        ax.cla()
        ax.set_xlim(lo[0], hi[0]), ax.set_ylim(lo[1], hi[1]), ax.set_zlim(lo[2], hi[2])
        ax.set_xlabel("x"), ax.set_ylabel("y"), ax.set_zlabel("z")
        for k in range(targets.shape[1]):
            ax.plot(*targets[:, k].T, "--", color=colors[k], lw=1)
            ax.scatter(*targets[-1, k], color=colors[k], marker="x", s=12)
            ax.plot(*kp[:t + 1, k].T, "-", color=colors[k], lw=1.5)
        ax.scatter(*tracked[t].T, color="red", s=6, label="tracked")
        ax.plot(*tcp[:t + 1].T, "k:", lw=1, label="TCP")
        ax.set_title(f"t = {t}  specified (dashed) vs executed (solid)", fontsize=8)

    anim = FuncAnimation(fig, draw, frames=range(0, kp.shape[0], stride))
    anim.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path


def run(checkpoint, task, granularities, episodes, num_envs, seed, out, videos=()):
    import numpy as np

    import coil_jax
    from coil_jax.eval import rollout

    coil_jax.enable_compilation_cache()
    policy = load(checkpoint, seed)
    ev = rollout.Evaluator(task)
    os.makedirs(out, exist_ok=True)
    rows = []
    for g in granularities:
        res = rollout.evaluate_policy(ev, policy, g, episodes, num_envs, seed,
                                      cache_dir=os.path.join(out, "oracle_cache"), policy_id="eval",
                                      keep_records=bool(videos))
        s = res["summary"]
        rows.append(s)
        with open(os.path.join(out, f"{task}_{g}.json"), "w") as f:
            json.dump({"summary": s, "checkpoint": checkpoint, "success": res["success"].tolist(),
                       "tracking_error": np.asarray(res["tracking_error"]).tolist(),
                       "oracle_success": res["oracle_success"].tolist()}, f, indent=1)
        for v in videos:
            b, e = divmod(int(v), num_envs)
            if b < len(res.get("records", [])):
                path = save_video(os.path.join(out, f"{task}_{g}_ep{v}.gif"), res["records"][b], e)
                print("video:", path)
    table = format_table(rows, f"checkpoint {checkpoint}")
    print(table)
    return rows


def main(argv):
    del argv
    gran = _GRAN.value
    from coil_jax.eval.specs import ABLATION_GRANULARITIES, GRANULARITIES

    grans = list(ABLATION_GRANULARITIES) if gran == "all" else gran.split(",")
    for g in grans:
        if g not in GRANULARITIES:
            raise ValueError(f"--granularity: expected one of {sorted(GRANULARITIES)} or 'all', got {g!r}")
    videos = [v for v in _VIDEOS.value.split(",") if v.strip()]
    run(_CKPT.value, _TASK.value, grans, _EPISODES.value, _NUM_ENVS.value, _SEED.value, _OUT.value, videos)


if __name__ == "__main__":
    app.run(main)
