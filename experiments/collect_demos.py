"""Scripted-oracle demonstrations of an evaluation task, in the dataset schema (a diagnostic; see
coil_jax.eval.demos). Resumable: rerun the same command.

    python -m experiments.collect_demos --config=experiments/configs/demos_default.py --config.tasks=pick_place
"""
from absl import app
from ml_collections import config_flags

import coil_jax

_CONFIG = config_flags.DEFINE_config_file("config", "experiments/configs/demos_default.py",
                                          "demo config (coil_jax.eval.demos.default_config)")


def main(_):
    coil_jax.enable_compilation_cache()
    from coil_jax.data import summary
    from coil_jax.eval import demos

    cfg = _CONFIG.value
    demos.collect_demos(cfg)
    print(summary.format_summary(summary.summarize(cfg.out_dir)))


if __name__ == "__main__":
    app.run(main)
