"""Ablation, full preset: the paper's protocol (100 episodes per granularity on the sweeping task, all
five variants on the same data and budget), sized for the GPU machine.

    python -m experiments.ablate --config=experiments/configs/ablate_full.py --config.data_dir=data/large
"""
import ml_collections

from experiments.configs import train_gpu


def get_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.workdir = "runs/ablate_full"
    c.data_dir = "data/large"
    c.synthetic_episodes = 0
    c.task = "sweeping"
    c.granularities = ("sparse", "medium", "dense")
    c.episodes = 100
    c.num_envs = 50
    c.episode_length = 0  # 0 -> the task's own length
    c.seed = 0
    c.tracker = ""  # simulated tracker at evaluation: "" default noise, "perfect", or field=value,...
    c.variants = ("full", "no_spatio_temporal", "no_normalized_pe", "no_flow_randomization", "no_keypoint_noise")
    c.train = train_gpu.get_config()
    return c
