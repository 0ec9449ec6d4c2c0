"""Train the COIL policy.

    python -m experiments.train --config=experiments/configs/train_default.py \
        [--config.data_dir=data/default --config.workdir=runs/default --config.num_steps=3000 ...]

Checkpoints (orbax, async, keep-last-N) + config.json + norm_stats.json go to <workdir>/checkpoints,
TensorBoard events to <workdir>/tb. Re-running the same command resumes from the latest checkpoint.
SIGTERM or Ctrl-C checkpoints the step in flight before exiting (a second Ctrl-C aborts).
Multi-host: add --config.distributed=True on every host (coil_jax/train/sharding.py).
"""
from absl import app, flags, logging
from ml_collections import config_flags

from coil_jax.train import sharding
from experiments import quiet_logs

_CONFIG = config_flags.DEFINE_config_file("config", "experiments/configs/train_default.py", "training config")
_STOP_AT = flags.DEFINE_integer("stop_at", None, "stop (after a checkpoint) at this step, as if killed")


def main(argv):
    del argv
    config = _CONFIG.value
    sharding.maybe_initialize_distributed(config)  # before anything else touches JAX

    import jax

    import coil_jax
    from coil_jax.train.loop import train

    coil_jax.enable_compilation_cache()
    quiet_logs()
    print(f"devices: {jax.devices()} ({jax.process_count()} processes)")
    out = train(config, config.workdir, stop_at=_STOP_AT.value)
    if out["stopped_at"] is not None:
        print(f"stopped by a signal at step {out['stopped_at']} (checkpointed); rerun the same command to resume")
    if out["history"]:
        last = out["history"][-1]
        logging.info("done: step %d loss %.5f (%.1f samples/s)", last["step"], last["loss"],
                     last["samples_per_s"])
        print(f"final step {last['step']} loss {last['loss']:.5f} samples/s {last['samples_per_s']:.1f}")
    for v in out["val_history"]:
        for name, p in (("validation", ""), ("training frames", "fit_")):
            if p + "loss" in v:
                print(f"{name} step {v['step']}: loss {v[p + 'loss']:.4f}, TCP position error "
                      f"{1e3 * v[p + 'pos_err']:.1f} mm (holding still: {1e3 * v[p + 'pos_err_hold']:.1f} mm), "
                      f"rotation {v[p + 'rot_err_deg']:.1f} deg, gripper {v[p + 'grip_err']:.3f}; "
                      f"carrying {1e3 * v[p + 'pos_err_closed']:.1f} mm (holding still: "
                      f"{1e3 * v[p + 'pos_err_hold_closed']:.1f} mm), with another example's spec "
                      f"{1e3 * v[p + 'pos_err_other_spec']:.1f} mm")
        if "start_loss" in v:
            print(f"first frames step {v['step']}: TCP position error {1e3 * v['start_pos_err']:.1f} mm (holding "
                  f"still: {1e3 * v['start_pos_err_hold']:.1f} mm), rotation {v['start_rot_err_deg']:.1f} deg "
                  f"(holding still: {v['start_rot_err_hold']:.1f} deg)")


if __name__ == "__main__":
    app.run(main)
