"""Ablation on the GPU machine with the pipeline's training recipe (train_gpu_short.py: specs up to 16 x 12,
batch 512, a 4,000-step schedule; s53's full method: 51 / 100 pick_place Sparse): all five variants on the same
data and schedule, 100 episodes per granularity, Sparse and Medium. Dense is left out: its 32 x 32 specs are
beyond this recipe's training range (train_gpu.py trains them, at ~4x the model FLOPs a sample).

    python -m experiments.ablate --config=experiments/configs/ablate_gpu.py --config.data_dir=runs/device/data

One variant trains for ~7 minutes on an H100 (4,000 steps at ~5,000 samples/s), so a study spans calls and
sessions: `STAGES=ablate` in scripts/device_pipeline.sh runs this under the call's timeout (a stopped training
resumes in the next call on the same machine; a stopped variant is never evaluated) and returns the results,
which a later session carries back in (experiments.ablate needs no checkpoint for a variant whose results are
all stored). --config.task=pick_place runs it on the task this recipe solves; sweeping is the paper's.
"""
import ml_collections

from experiments.configs import ablate_full, train_gpu_short


def get_config() -> ml_collections.ConfigDict:
    c = ablate_full.get_config()
    c.workdir = "runs/ablate_gpu"
    c.data_dir = "runs/device/data"
    c.granularities = ("sparse", "medium")
    c.num_envs = 100
    c.train = train_gpu_short.get_config()
    c.train.progress_bar = False
    return c
