"""A GPU policy in minutes: the recipe of the device pipeline's best pick_place runs (sessions 40-50).

    python -m experiments.train --config=experiments/configs/train_gpu_short.py --config.data_dir=data/gpu

train_gpu.py's model with the options those runs measured (docs/RESULTS.md, section 4): specs up to 16 x 12
(Sparse and Medium; not Dense) padded into one compiled program, batch 512 a device, a 4,000-step schedule,
spec offsets and actions relative to the TCP, keypoints centred on the moving object, pi0's flow-time prior,
less noise on unseen keypoints, and a quarter of each batch at the episodes' first frames. On one H100 or
H200 it trains ~6,000 samples/s; s46 (H200, 3,945 steps) solved 48 / 100 pick_place Sparse episodes.
`scripts/device_pipeline.sh` trains it by default (TCFG).
"""
import ml_collections

from experiments.configs import train_gpu


def get_config() -> ml_collections.ConfigDict:
    c = train_gpu.get_config()
    c.num_steps = 4000
    c.per_device_batch_size = 512
    c.optim.warmup_steps = 300
    c.checkpoint_every = 2500   # each save of the 1.35 GB state cost 2.4-4 s (s34, s36); SIGTERM saves anyway
    # No validation: its first call compiles for over a minute (s41), a minute of a ten-minute run.
    c.val_every = 0
    # One padded program (no size buckets, nothing compiled up front): training starts in ~80-150 s cold
    # instead of compiling six programs for over 280 s (s34).
    c.augment.h_buckets = ()
    c.augment.k_buckets = ()
    c.precompile = False
    # Specs up to 16 x 12: 12.6 instead of 52.7 model GFLOP a sample (s35).
    c.augment.h_max = 16
    c.augment.k_max = 12
    c.augment.sigma_occluded = 0.01   # s39
    c.early_fraction = 0.25           # s40: the grasp yaw read from the object
    c.model.spec_offsets = True       # s27
    c.model.action_positions = "relative"
    c.model.keypoint_center = "moving"  # s38
    c.model.tau_beta_a = 1.0          # pi0's flow-time prior (s39)
    c.model.tau_beta_b = 1.5
    return c
