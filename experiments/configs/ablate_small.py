"""Ablation, small preset: finishes on a CPU (tests). Tiny synthetic dataset, a few training steps, a few
episodes per granularity. The numbers mean nothing; the pipeline and resumability are what is checked.

    python -m experiments.ablate --config=experiments/configs/ablate_small.py
"""
import ml_collections

from experiments.configs import train_default


def get_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.workdir = "runs/ablate_small"
    c.data_dir = ""  # "" -> a synthetic dataset written to <workdir>/data
    c.synthetic_episodes = 8
    c.task = "sweeping"
    c.granularities = ("sparse", "medium", "dense")
    c.episodes = 2
    c.num_envs = 2
    c.episode_length = 0  # 0 -> the task's own length (the oracle must succeed for an episode to count)
    c.seed = 0
    c.tracker = ""  # simulated tracker at evaluation: "" default noise, "perfect", or field=value,...
    c.variants = ("full", "no_spatio_temporal", "no_normalized_pe", "no_flow_randomization", "no_keypoint_noise")
    t = train_default.get_config()
    t.num_steps = 4
    t.per_device_batch_size = 4
    t.log_every = 2
    t.checkpoint_every = 4
    t.async_checkpoint = False
    t.tensorboard = False
    t.progress_bar = False
    t.fit_batches = 0  # 4-step runs: no in-sample metric program to compile
    t.augment.h_buckets = t.augment.k_buckets = ()  # one compiled step; h_max = k_max = 32 cover Dense
    c.train = t
    return c
