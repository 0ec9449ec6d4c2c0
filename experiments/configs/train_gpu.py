"""H100-sized training: the default COIL model, bfloat16 compute, data-parallel over every GPU.

    python -m experiments.train --config=experiments/configs/train_gpu.py --config.data_dir=data/large
"""
import ml_collections

from coil_jax.policy.config import model_config
from experiments.configs import train_default


def get_config() -> ml_collections.ConfigDict:
    c = train_default.get_config()
    c.data_dir = "data/large"
    c.workdir = "runs/gpu"

    c.num_steps = 200_000
    c.per_device_batch_size = 128
    c.log_every = 100
    c.checkpoint_every = 5000
    c.val_every = 5000
    c.max_to_keep = 5
    c.ema_decay = 0.9995

    c.optim.lr = 3e-4
    c.optim.warmup_steps = 2000
    c.optim.b2 = 0.95
    c.optim.weight_decay = 1e-3

    c.augment.h_max = 32
    c.augment.k_min = 1
    c.augment.k_max = 32
    # Two H and two K buckets: 4 compiled steps, ~43% fewer transformer token-steps per batch than padding
    # every spec to 32 x 32 (augment.size_buckets); benchmarks/bench_train.py times them.
    c.augment.h_buckets = (16, 32)
    c.augment.k_buckets = (16, 32)

    c.model = model_config()
    c.model.dtype = "bfloat16"
    return c
