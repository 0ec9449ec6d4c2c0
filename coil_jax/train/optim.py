"""Optimiser: AdamW with linear warm-up + cosine decay, after global-norm gradient clipping.

The learning rate is computed on the host (`lr_at(config, step)`) and passed to the jitted step as an
argument, rather than baked into the optax chain: then the compiled step does not depend on num_steps /
warm-up / peak lr (changing them, or the CLI's --config.num_steps, reuses the compiled program from the
persistent cache). The update is exactly optax.adamw's:
    u = -lr * (adam(clip(g)) + weight_decay * p)    (no decay on 1-D leaves: biases, norm scales)
"""
from __future__ import annotations

import math

import jax
import optax


def lr_at(config, step: int) -> float:
    """Warm-up from 0 to config.optim.lr over warmup_steps, then cosine to lr * final_lr_ratio at num_steps.

    Same values as optax.warmup_cosine_decay_schedule(0, lr, warmup_steps, num_steps, lr * final_lr_ratio).
    """
    o = config.optim
    warmup = max(int(o.warmup_steps), 0)
    decay_steps = max(int(config.num_steps), warmup + 1)
    peak, end = float(o.lr), float(o.lr) * float(o.final_lr_ratio)
    if step < warmup:
        return peak * step / warmup
    frac = min(max(step - warmup, 0) / (decay_steps - warmup), 1.0)
    return end + (peak - end) * 0.5 * (1.0 + math.cos(math.pi * frac))


def _decay_mask(params):
    # No weight decay on biases and normalisation scales (1-D leaves): decaying them only hurts.
    return jax.tree.map(lambda p: p.ndim > 1, params)


def make_optimizer(config) -> optax.GradientTransformation:
    """The lr-free part of AdamW; multiply its updates by -lr (see `apply_lr`)."""
    o = config.optim
    return optax.chain(
        optax.clip_by_global_norm(o.grad_clip_norm),
        optax.scale_by_adam(b1=o.b1, b2=o.b2, eps=o.eps),
        optax.add_decayed_weights(o.weight_decay, mask=_decay_mask),
    )


def apply_lr(updates, lr):
    return jax.tree.map(lambda u: -lr * u, updates)
