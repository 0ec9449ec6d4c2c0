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
    # Ray casting was 39% of the rollout's time on the CPU (benchmarks/results/bench_collect_cpu_s11_profile.json).
    # 2,560 rays a camera into the 48 x 27 ROI cells instead of 96 x 54 = 5,184 still fill the 1,024 points
    # (100% valid, 0.3% of frames short) at 1.35x the control steps/s (bench_collect_cpu_s11_rays2.json).
    c.roi_rays = 2560
    # One core samples ~170-330 scenes/s (numpy), 6-12 s for 2,048 envs: the likely bulk of the 9.7 s a shard
    # spent before its 19.1 s rollout on one H100 in session 32 (benchmarks/results/device_h100_s32.json;
    # bench_collect's scenes / wait columns now measure it). 8 processes sample a shard in a fraction of the
    # rollout, behind the previous shard (the scenes, and so the data, are the same for any count).
    c.scene_workers = 8
    return c
