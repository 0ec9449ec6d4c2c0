"""Ablation on oracle demonstrations, CPU-sized: the variants of experiments/ablate.py trained with the
`train_cpu.py` model on one task's oracle demos (coil_jax.eval.demos), evaluated closed loop on that task's
held-out scenes at Sparse and Medium (train_cpu.py's specs stop at H = 16, K = 12, so no Dense).

A diagnostic, not the paper's Table 2 (which trains on random primitives): the full method reaches 96-98% here
on a CPU, so what each variant removes shows up at a scale where the full method succeeds.

    python -m experiments.collect_demos --config=experiments/configs/demos_default.py --config.tasks=pick_place \
        --config.num_envs=16 --config.num_shards=10 --config.out_dir=data/demos_pp
    python -m experiments.ablate --config=experiments/configs/ablate_demos.py \
        [--config.variants="('full','no_flow_randomization')"]

~1 h of training per variant on 2 cores (4,000 steps of batch 32). The `full` variant is docs/RESULTS.md's
session 14 run (same data, config and seed): a copy of (or link to) its workdir at <workdir>/full is
reused.
"""
import ml_collections

from experiments.configs import ablate_full, train_cpu


def get_config() -> ml_collections.ConfigDict:
    c = ablate_full.get_config()  # the same five variants and seed
    c.workdir = "runs/ablate_demos"
    c.data_dir = "data/demos_pp"
    c.task = "pick_place"
    c.granularities = ("sparse", "medium")
    c.episodes = 50
    c.num_envs = 25
    t = train_cpu.get_config()
    t.num_steps = 4000
    t.val_every = 1000
    t.checkpoint_every = 1000
    c.train = t
    return c
