"""Scripted data collection with hindsight correspondence labels (resumable: rerun the same command).

    python -m experiments.collect --config=experiments/configs/collect_default.py
    python -m experiments.collect --config=experiments/configs/collect_gpu.py --config.num_envs=4096
"""
import json

from absl import app
from ml_collections import config_flags

import coil_jax

_CONFIG = config_flags.DEFINE_config_file("config", "experiments/configs/collect_default.py",
                                          "collection config (coil_jax.data.collect.default_config)")


def main(_):
    coil_jax.enable_compilation_cache()
    from coil_jax.data import collect, summary

    cfg = _CONFIG.value
    writer = collect.collect(cfg)
    print(json.dumps(summary.success_rates(writer.meta), indent=1))
    print(summary.format_summary(summary.summarize(cfg.out_dir)))


if __name__ == "__main__":
    app.run(main)
