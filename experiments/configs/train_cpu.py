"""The largest policy that trains in about an hour on a 2-core CPU (`train_default.py` is the minutes-long
one): 4x wider, for specs up to Medium (H <= 16, K <= 12: the Sparse and Medium settings, not Dense).

    python -m experiments.train --config=experiments/configs/train_cpu.py --config.data_dir=data/cpu_medium

Session 10, 2-core CPU, data/cpu_medium (685 episodes): see docs/RESULTS.md, section 6.
"""
import ml_collections

from experiments.configs import train_default


def get_config() -> ml_collections.ConfigDict:
    c = train_default.get_config()
    c.data_dir = "data/cpu_medium"
    c.workdir = "runs/cpu"
    c.num_steps = 6000
    c.val_every = 1500
    c.checkpoint_every = 1500
    c.fit_batches = 4
    # Medium is 8-12 keypoints x 16 steps; one compiled shape (buckets would cost more compiles than they save)
    c.augment.h_max = 16
    c.augment.k_max = 12
    c.augment.h_buckets = c.augment.k_buckets = ()
    m = c.model
    m.embed_dim = 128
    m.encoder_hidden = 64
    m.num_context_tokens = 32
    m.unet_down_dims = (64, 128, 256)
    m.time_embed_dim = 64
    return c
