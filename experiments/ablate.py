"""Ablation study (paper Table 2): the full method and four variants, trained on the same data and budget,
each evaluated on `episodes` episodes per granularity (Sparse, Medium, Dense) of the simulated sweeping task.

    python -m experiments.ablate --config=experiments/configs/ablate_small.py      # CPU, minutes
    python -m experiments.ablate --config=experiments/configs/ablate_full.py       # GPU machine
    python -m experiments.ablate --config=experiments/configs/ablate_demos.py      # CPU, ~1 h a variant, on
                                                                                   # one task's oracle demos

Resumable: a variant whose checkpoint already reached train.num_steps is not retrained (an unfinished one
resumes from its last checkpoint), a (variant, granularity) whose results JSON exists is not re-evaluated,
and a variant whose every granularity is stored needs no checkpoint: <workdir>/results alone carries a study
over machines that keep nothing (scripts/device_pipeline.sh's ablate stage). Writes
<workdir>/ablation.{csv,json,png} and prints the table beside the paper's numbers, with the Wilson 95% interval
of each variant's success over all its counted episodes.

Variants (what changes relative to the full method's config):
    no_spatio_temporal     model.spatio_temporal = False   (separate temporal / spatial encoders)
    no_normalized_pe       model.positional_encoding = "absolute"
    no_flow_randomization  augment.flow_randomization = False
    no_keypoint_noise      augment.keypoint_noise = False
"""
from __future__ import annotations

import csv
import json
import os

from absl import app
from ml_collections import config_flags

from coil_jax import _platform
from experiments import quiet_logs

_CONFIG = config_flags.DEFINE_config_file("config", "experiments/configs/ablate_small.py", "ablation config")

# Paper Table 2: success rate (%) and tracking error, averaged over Sparse / Medium / Dense.
PAPER = {
    "no_spatio_temporal": (60.0, 0.071),
    "no_normalized_pe": (74.0, 0.045),
    "no_flow_randomization": (21.0, 0.251),
    "no_keypoint_noise": (54.0, 0.092),
    "full": (82.0, 0.029),
}
LABELS = {
    "no_spatio_temporal": "w/o Spatio-Temporal Attention",
    "no_normalized_pe": "w/o Normalized PE",
    "no_flow_randomization": "w/o Flow Randomization",
    "no_keypoint_noise": "w/o Tracked Keypoint Noise Augmentation",
    "full": "COIL (Full Method)",
}


def variant_config(train_config, variant: str):
    """The training config of one variant (a copy; the base is unchanged)."""
    c = train_config.copy_and_resolve_references()
    if variant == "full":
        pass
    elif variant == "no_spatio_temporal":
        c.model.spatio_temporal = False
    elif variant == "no_normalized_pe":
        c.model.positional_encoding = "absolute"
    elif variant == "no_flow_randomization":
        c.augment.flow_randomization = False
        # Every spec then has the full H_max x K_max: no size buckets (augment.size_buckets).
        c.augment.h_buckets, c.augment.k_buckets = (), ()
    elif variant == "no_keypoint_noise":
        c.augment.keypoint_noise = False
    else:
        raise ValueError(f"variant: expected one of {sorted(PAPER)}, got {variant!r}")
    return c


def trained_step(workdir: str) -> int | None:
    """Latest checkpoint step under <workdir>/checkpoints, or None."""
    ckpt = os.path.join(workdir, "checkpoints")
    if not os.path.isdir(ckpt):
        return None
    steps = [int(d) for d in os.listdir(ckpt) if d.isdigit()]
    return max(steps) if steps else None


def ensure_trained(train_config, workdir: str, log=print) -> str:
    """Train (or resume, or reuse) a policy; returns its checkpoint directory."""
    step = trained_step(workdir)
    if step is not None and step >= int(train_config.num_steps):
        log(f"reuse {workdir} (step {step})")
    else:
        from coil_jax.train.loop import train

        log(f"train {workdir} ({'resume from ' + str(step) if step is not None else 'from scratch'})")
        out = train(train_config, workdir)
        if out.get("stopped_at") is not None:
            # A SIGTERM (a stage's timeout) checkpointed the run mid-schedule: evaluating it would store results
            # of a policy the other variants' budget does not match. Rerunning the command resumes it.
            raise SystemExit(f"{workdir}: training stopped at step {out['stopped_at']} of {train_config.num_steps} "
                             "(checkpointed); rerun the same command to resume it")
    return os.path.join(workdir, "checkpoints")


def ensure_data(config) -> str:
    if config.data_dir:
        return config.data_dir
    from coil_jax.data.synthetic import make_synthetic_dataset

    root = os.path.join(config.workdir, "data")
    if not os.path.exists(os.path.join(root, "metadata.json")):
        make_synthetic_dataset(root, num_episodes=int(config.synthetic_episodes), T=24, N=64, M=8)
    return root


def result_path(results_dir: str, name: str, granularity: str) -> str:
    """Where one (variant, granularity) result is stored."""
    return os.path.join(results_dir, f"{name}_{granularity}.json")


def ensure_evaluated(name: str, checkpoint: str, ev, granularity: str, config, results_dir: str, log=print,
                     policy=None) -> dict:
    """Evaluate (or load the stored result of) one policy at one granularity. Returns the summary dict."""
    from coil_jax.eval import rollout

    path = result_path(results_dir, name, granularity)
    if os.path.exists(path):
        return rollout.load_summary(path, ev.config)
    if policy is None:
        import coil_jax

        policy = coil_jax.load_policy(checkpoint)
    log(f"evaluate {name} {granularity}")
    res = rollout.evaluate_policy(ev, policy, granularity, int(config.episodes), int(config.num_envs),
                                  int(config.seed), cache_dir=os.path.join(config.workdir, "oracle_cache"))
    t = res["summary"]["time_s"]
    # prepared ahead (scripts/device_pipeline.sh's ablate stage), an evaluation finds its programs compiled
    log(f"evaluated {name} {granularity}: success {100 * res['summary']['success_rate']:.0f}%, oracle "
        f"{t['oracle']:.1f} s, policy rollouts {t['policy']:.1f} s; {_platform.cache_report()}")
    os.makedirs(results_dir, exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump({"summary": res["summary"], "checkpoint": checkpoint, **rollout.per_episode(res)}, f, indent=1)
    os.replace(path + ".tmp", path)
    return res["summary"]


def average(summaries: list[dict]) -> tuple[float, float | None]:
    """(mean success rate in %, mean tracking error over the granularities that had a success)."""
    sr = 100.0 * sum(s["success_rate"] for s in summaries) / len(summaries)
    tes = [s["tracking_error"] for s in summaries if s["tracking_error"] is not None]
    return sr, (sum(tes) / len(tes) if tes else None)


def pooled_interval(summaries: list[dict]) -> tuple[int, int, tuple[float, float]]:
    """(successes, episodes, Wilson 95% interval in %) over every counted episode of the granularities.

    The interval of the pooled proportion: the table's mean of per-granularity rates equals it when every
    granularity counted the same episodes, and the ablation's granularities share one set of scenes."""
    from coil_jax.eval.metrics import wilson_interval

    k = sum(int(s["successes"]) for s in summaries)
    n = sum(int(s["n"]) for s in summaries)
    lo, hi = wilson_interval(k, n)
    return k, n, (100.0 * lo, 100.0 * hi)


def format_table(rows: list[dict]) -> str:
    head = (f"{'Model Variant':<42} {'Success (%)':>11} {'95% CI':>11} {'Track. Err.':>11} | "
            f"{'paper SR':>8} {'paper TE':>8}")
    lines = [head, "-" * len(head)]
    for r in rows:
        te = "-" if r["tracking_error"] is None else f"{r['tracking_error']:.3f}"
        lo, hi = r["ci95"]
        lines.append(f"{LABELS.get(r['variant'], r['variant']):<42} {r['success_rate']:>10.1f}% "
                     f"{f'{lo:.0f}-{hi:.0f}%':>11} {te:>11} | "
                     f"{r['paper_success_rate']:>7.0f}% {r['paper_tracking_error']:>8.3f}")
    return "\n".join(lines)


def write_outputs(rows: list[dict], workdir: str) -> None:
    with open(os.path.join(workdir, "ablation.json"), "w") as f:
        json.dump(rows, f, indent=1)
    with open(os.path.join(workdir, "ablation.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["variant", "success_rate", "ci95_low", "ci95_high", "successes", "episodes", "tracking_error",
                    "paper_success_rate", "paper_tracking_error"]
                   + [f"success_rate_{g}" for g in rows[0]["per_granularity"]])
        for r in rows:
            w.writerow([r["variant"], r["success_rate"], *r["ci95"], r["successes"], r["episodes"],
                        r["tracking_error"], r["paper_success_rate"], r["paper_tracking_error"]]
                       + [100 * s["success_rate"] for s in r["per_granularity"].values()])
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    x = np.arange(len(rows))
    names = [r["variant"].replace("_", "\n") for r in rows]
    for ax, key, pkey, title in ((axes[0], "success_rate", "paper_success_rate", "success rate (%)"),
                                 (axes[1], "tracking_error", "paper_tracking_error", "tracking error (m)")):
        ours = [r[key] if r[key] is not None else 0.0 for r in rows]
        # success: the pooled 95% interval as error bars (the paper reports none)
        err = (np.array([[r[key] - r["ci95"][0], r["ci95"][1] - r[key]] for r in rows]).T.clip(0)
               if key == "success_rate" else None)
        ax.bar(x - 0.2, ours, 0.4, yerr=err, capsize=3, label="coil-jax")
        ax.bar(x + 0.2, [r[pkey] for r in rows], 0.4, label="paper")
        ax.set_xticks(x, names, fontsize=7)
        ax.set_title(title)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(workdir, "ablation.png"), dpi=120)
    plt.close(fig)


def run(config, log=print, evaluator=None) -> list[dict]:
    """Trains (or reuses) every variant, evaluates each at every granularity and returns the table's rows.
    evaluator: a rollout.Evaluator of config.task built with this run's settings (the data's cameras and
    point count, config.episode_length, config.tracker; `Evaluator.check_reusable`), to reuse its compiled
    programs across calls; None builds one."""
    import coil_jax
    from coil_jax.eval import rollout
    from coil_jax.eval import tracker as tracker_lib

    coil_jax.enable_compilation_cache()
    _platform.count_cache_events()
    trk = tracker_lib.parse_config(config.get("tracker", ""))
    os.makedirs(config.workdir, exist_ok=True)
    data_dir = ensure_data(config)
    # Every variant trains on data_dir, so they all see its cameras and point clouds.
    eval_cfg = rollout.dataset_eval_config(data_dir, episode_length=int(config.episode_length) or None, tracker=trk)
    if evaluator is None:
        ev = rollout.Evaluator(config.task, eval_cfg)
    else:
        evaluator.check_reusable(config.task, eval_cfg)
        ev = evaluator
    rows = []
    results_dir = os.path.join(config.workdir, "results")
    for variant in config.variants:
        tc = variant_config(config.train, variant)
        tc.data_dir = data_dir
        tc.seed = int(config.seed)
        workdir = os.path.join(config.workdir, variant)
        tc.workdir = workdir
        if all(os.path.exists(result_path(results_dir, variant, g)) for g in config.granularities):
            # Every result stored: no checkpoint needed (a GPU session's results travel on; its checkpoints
            # go back with the machine).
            log(f"stored {variant}: every granularity evaluated")
            ckpt = os.path.join(workdir, "checkpoints")
        else:
            ckpt = ensure_trained(tc, workdir, log)
        per = {g: ensure_evaluated(variant, ckpt, ev, g, config, results_dir, log) for g in config.granularities}
        sr, te = average(list(per.values()))
        k, n, ci = pooled_interval(list(per.values()))
        rows.append({"variant": variant, "success_rate": sr, "ci95": ci, "successes": k, "episodes": n,
                     "tracking_error": te,
                     "paper_success_rate": PAPER[variant][0], "paper_tracking_error": PAPER[variant][1],
                     "per_granularity": per})
    write_outputs(rows, config.workdir)
    log(format_table(rows))
    return rows


def main(argv):
    del argv
    quiet_logs()
    run(_CONFIG.value)


if __name__ == "__main__":
    app.run(main)
