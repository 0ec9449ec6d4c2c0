"""Training: on-device augmentation, normalisation, data-parallel sharding, optimiser, checkpoints, loop.

    from coil_jax.train import train, load_inference_bundle
    ema_params, config, norm_stats = load_inference_bundle("runs/default/checkpoints")
"""
from coil_jax.train.checkpoints import load_inference_bundle

__all__ = ["load_inference_bundle", "train"]


def __getattr__(name):
    # Lazy: `load_inference_bundle` (used by the policy's `load_policy`) should not import the loop.
    if name == "train":
        from coil_jax.train.loop import train

        return train
    raise AttributeError(f"module 'coil_jax.train' has no attribute {name!r}")
