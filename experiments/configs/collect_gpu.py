"""GPU scale: thousands of envs per shard, sharded over all local devices (1-D mesh, batch axis).

    python -m experiments.collect --config=experiments/configs/collect_gpu.py --config.num_envs=4096
"""
from coil_jax.data.collect import default_config


def get_config():
    c = default_config()
    c.out_dir = "data/gpu"
    c.seed = 0
    c.num_envs = 4096       # must be divisible by the number of local devices
    c.num_shards = 64
    c.camera_width, c.camera_height = 96, 54   # franka_scene.cameras default
    c.points_every = 1
    return c
