"""CPU-small embedded default: `make collect` writes data/default in a few minutes (after compiling).

    python -m experiments.collect --config=experiments/configs/collect_default.py [--config.num_shards=...]
"""
from coil_jax.data.collect import default_config


def get_config():
    c = default_config()
    c.out_dir = "data/default"
    c.seed = 0
    c.num_envs = 8
    c.num_shards = 4
    c.num_points = 1024
    c.num_keypoints = 64
    c.camera_width, c.camera_height = 64, 36
    c.points_every = 2      # CPU: ray-cast the cloud every 2nd frame (held in between)
    return c
