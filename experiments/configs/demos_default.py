"""Oracle demonstrations of one evaluation task, CPU-small (the collector's observation settings).

    python -m experiments.collect_demos --config=experiments/configs/demos_default.py --config.tasks=pick_place
"""
from coil_jax.eval.demos import default_config


def get_config():
    c = default_config()
    c.tasks = ("pick_place",)
    c.out_dir = "data/demos_pick_place"
    c.num_envs = 16
    c.num_shards = 4
    c.points_every = 2  # CPU: as collect_default.py
    return c
