"""Building blocks: coordinate encoders, positional encodings, pre-LayerNorm attention blocks.

All modules are Flax linen. `dtype` is the activation dtype; parameters are always float32.
Masks are boolean, True = valid; masked keys get the most negative logit (never attended to).
"""
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from coil_jax.policy.config import COORD_ENCODINGS

Dtype = Any


def mish(x):
    return x * jnp.tanh(nn.softplus(x))


def _valid_index(step_mask):
    """Index of each step among the valid ones: [B, H] bool -> [B, H] float32 (exact: sums of 0 / 1).

    A log-depth associative scan, not jnp.cumsum: on a GPU XLA runs cumsum as a while loop, whose every trip
    waits for the host and splits the step's CUDA graph (session 51, an H100: the train step without its loops ran
    1.27x the samples/s).
    """
    return jax.lax.associative_scan(jnp.add, step_mask.astype(jnp.float32), axis=-1) - 1.0


def normalized_step_positions(step_mask):
    """Step j of H valid steps -> j / (H - 1) in [0, 1].

    step_mask: [B, H] bool (valid steps need not be a prefix). Returns [B, H] float32; padded steps get 0.
    """
    m = step_mask.astype(jnp.float32)
    j = _valid_index(step_mask)
    n = jnp.sum(m, axis=-1, keepdims=True)
    return jnp.where(step_mask, j / jnp.maximum(n - 1.0, 1.0), 0.0)


def absolute_step_positions(step_mask):
    """Ablation "absolute": the raw integer index j of each valid step. [B, H] -> [B, H] float32."""
    return jnp.where(step_mask, _valid_index(step_mask), 0.0)


def nerf_encoding(s, num_freqs: int):
    """High-frequency encoding of s in [0, 1]: [sin(2^i pi s), cos(2^i pi s)], i < num_freqs.

    s: [...] -> [..., 2 * num_freqs]. Frequencies grow geometrically so nearby steps (1/(H-1) apart) separate.
    """
    freqs = (2.0 ** jnp.arange(num_freqs, dtype=s.dtype)) * jnp.pi
    ang = s[..., None] * freqs
    return jnp.concatenate([jnp.sin(ang), jnp.cos(ang)], axis=-1)


def vaswani_encoding(pos, dim: int, max_period: float = 10000.0):
    """Standard transformer encoding of (integer) positions: [sin(pos w_i), cos(pos w_i)], w_i = P^(-2i/dim).

    pos: [...] -> [..., dim] (dim even).
    """
    half = dim // 2
    w = max_period ** (-jnp.arange(half, dtype=pos.dtype) * 2.0 / dim)
    ang = pos[..., None] * w
    return jnp.concatenate([jnp.sin(ang), jnp.cos(ang)], axis=-1)


def time_embedding(tau, dim: int, min_period: float = 4e-3, max_period: float = 4.0):
    """Sinusoidal embedding of flow time tau in [0, 1], periods log-spaced in [min, max] (openpi). [B] -> [B, dim]."""
    frac = jnp.linspace(0.0, 1.0, dim // 2, dtype=jnp.float32)
    period = min_period * (max_period / min_period) ** frac
    ang = tau.astype(jnp.float32)[:, None] * (2 * jnp.pi / period)[None]
    return jnp.concatenate([jnp.sin(ang), jnp.cos(ang)], axis=-1)


def numpy_nerf_encoding(s, num_freqs: int):
    """float64 numpy reference of `nerf_encoding` (used by tests)."""
    s = np.asarray(s, np.float64)
    ang = s[..., None] * (2.0 ** np.arange(num_freqs)) * np.pi
    return np.concatenate([np.sin(ang), np.cos(ang)], axis=-1)


def coord_features(xyz, center, scale, num_freqs: int):
    """Fourier features of workspace-normalised coordinates: [..., 3] -> [..., 3 + 6 * num_freqs].

    p = (xyz - center) / scale (about [-1, 1] over the workspace), then [p, sin(2^i pi p), cos(2^i pi p)],
    i < num_freqs. Why not the raw coordinates: the encoder's first layer is bias-free at initialisation
    and followed by a LayerNorm, so LN(W xyz) is invariant to scaling xyz: every point on a ray from the
    origin (the robot base) got the same feature, and the bias had to learn depth back. The features are
    also what lets a small MLP resolve millimetres (Tancik et al. 2020, Fourier features).
    """
    p = (xyz - jnp.asarray(center, xyz.dtype)) / jnp.asarray(scale, xyz.dtype)
    if num_freqs <= 0:
        return p
    enc = nerf_encoding(p, num_freqs).reshape(p.shape + (2, num_freqs))  # [..., 3 (xyz), 2 (sin, cos), F]
    enc = jnp.moveaxis(enc, -3, -1).reshape(p.shape[:-1] + (6 * num_freqs,))  # sin, cos blocks; xyz fastest
    return jnp.concatenate([p, enc], axis=-1)


def numpy_coord_features(xyz, center, scale, num_freqs: int):
    """float64 numpy reference of `coord_features` (used by tests)."""
    p = (np.asarray(xyz, np.float64) - np.asarray(center, np.float64)) / np.asarray(scale, np.float64)
    ang = np.concatenate([p * (2.0 ** i) * np.pi for i in range(num_freqs)], axis=-1)
    return np.concatenate([p, np.sin(ang), np.cos(ang)], axis=-1)


class CoordEncoder(nn.Module):
    """Shared per-point MLP on 3D coordinates: [..., 3] -> [..., out_dim] (same weights for every point).

    encoding: "fourier" (`coord_features` of the coordinates normalised by center / scale) or "linear"
    (the raw coordinates, as checkpoints written before the option; see `coord_features` for why not).
    """
    hidden: int
    out_dim: int
    dtype: Dtype = jnp.float32
    encoding: str = "linear"
    center: tuple = (0.0, 0.0, 0.0)
    scale: tuple = (1.0, 1.0, 1.0)
    num_freqs: int = 0

    @nn.compact
    def __call__(self, xyz):
        if self.encoding == "fourier":
            x = coord_features(xyz.astype(jnp.float32), self.center, self.scale, self.num_freqs)
        elif self.encoding == "linear":
            x = xyz
        else:
            raise ValueError(f"coord_encoding must be one of {COORD_ENCODINGS}, got {self.encoding!r}")
        h = nn.Dense(self.hidden, dtype=self.dtype, name="fc0")(x.astype(self.dtype))
        h = nn.gelu(nn.LayerNorm(dtype=self.dtype, name="ln0")(h))
        h = nn.Dense(self.hidden, dtype=self.dtype, name="fc1")(h)
        h = nn.gelu(nn.LayerNorm(dtype=self.dtype, name="ln1")(h))
        return nn.Dense(self.out_dim, dtype=self.dtype, name="out")(h)


class Mlp(nn.Module):
    hidden: int
    out_dim: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        h = nn.gelu(nn.Dense(self.hidden, dtype=self.dtype, name="fc0")(x))
        return nn.Dense(self.out_dim, dtype=self.dtype, name="fc1")(h)


def _key_mask(kv_mask):
    """[..., Lk] bool -> attention mask [..., 1 (heads), 1 (queries), Lk]."""
    return kv_mask[..., None, None, :]


CUDNN_SEQ_MULTIPLE = 8  # cuDNN's fused attention needs even lengths when training; 8 keeps tiles aligned


def _pad_axis(x, axis: int, multiple: int):
    """x zero-padded at the end of `axis` to a multiple of `multiple` (no copy if it already is one)."""
    n = x.shape[axis]
    extra = -n % multiple
    if extra == 0:
        return x
    widths = [(0, 0)] * x.ndim
    widths[axis] = (0, extra)
    return jnp.pad(x, widths)


def attention_fn(impl: str):
    """The attention kernel of every MHA block (config.attention_impl).

    "flax": flax's einsum attention (any key mask). "xla" / "cudnn": jax.nn.dot_product_attention; cuDNN
    is the fused (flash) kernel, GPU only, bf16/fp16 only, and takes key padding as per-sequence lengths:
    it needs *prefix* key masks (valid keys first), which is what `infer`'s bucketing and the training
    augmentation produce (coil_jax/train/augment.py), and reads only the mask's count of valid keys.
    cuDNN also refuses odd sequence lengths when training (the temporal axis is H_max + 1 = 33 by
    default), so its queries and keys are zero-padded to a multiple of CUDNN_SEQ_MULTIPLE: padded keys lie
    past every sequence length (never attended), padded query rows are dropped.
    """
    if impl == "flax":
        return nn.dot_product_attention
    if impl not in ("xla", "cudnn"):
        raise ValueError(f"attention_impl must be 'flax', 'xla' or 'cudnn', got {impl!r}")

    def attend(query, key, value, mask=None):
        """query [..., Lq, N, Dh], key/value [..., Lk, N, Dh], mask [..., 1, 1, Lk] bool (keys only)."""
        lead, (lq, n, dh), lk = query.shape[:-3], query.shape[-3:], key.shape[-3]
        q, k, v = (a.reshape((-1,) + a.shape[-3:]) for a in (query, key, value))
        kv_mask = jnp.ones(lead + (lk,), bool) if mask is None else jnp.broadcast_to(mask[..., 0, 0, :], lead + (lk,))
        kv_mask = kv_mask.reshape(-1, lk)
        if impl == "cudnn":
            pad = lambda a: _pad_axis(a, 1, CUDNN_SEQ_MULTIPLE)
            out = jax.nn.dot_product_attention(
                pad(q), pad(k), pad(v), key_value_seq_lengths=jnp.sum(kv_mask, -1).astype(jnp.int32),
                implementation="cudnn")[:, :lq]
        else:
            out = jax.nn.dot_product_attention(q, k, v, mask=kv_mask[:, None, None, :], implementation="xla")
        return out.reshape(lead + (lq, n, dh))

    return attend


class SelfAttentionBlock(nn.Module):
    """x + MHA(LN(x)) over axis -2, keys masked by `mask`. x: [..., L, D], mask: [..., L]."""
    num_heads: int
    dtype: Dtype = jnp.float32
    attention_impl: str = "flax"

    @nn.compact
    def __call__(self, x, mask):
        h = nn.LayerNorm(dtype=self.dtype, name="ln")(x)
        h = nn.MultiHeadDotProductAttention(num_heads=self.num_heads, dtype=self.dtype, name="attn",
                                            attention_fn=attention_fn(self.attention_impl))(
            h, h, mask=_key_mask(mask))
        return x + h


class CrossAttentionBlock(nn.Module):
    """x + MHA(LN(x), LN(ctx)), ctx keys masked. x: [B, L, D], ctx: [B, M, D], ctx_mask: [B, M]."""
    num_heads: int
    dtype: Dtype = jnp.float32
    attention_impl: str = "flax"

    @nn.compact
    def __call__(self, x, ctx, ctx_mask):
        q = nn.LayerNorm(dtype=self.dtype, name="ln_q")(x)
        kv = nn.LayerNorm(dtype=self.dtype, name="ln_kv")(ctx)
        h = nn.MultiHeadDotProductAttention(num_heads=self.num_heads, dtype=self.dtype, name="attn",
                                            attention_fn=attention_fn(self.attention_impl))(
            q, kv, mask=_key_mask(ctx_mask))
        return x + h


class MlpBlock(nn.Module):
    """x + MLP(LN(x))."""
    mlp_ratio: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        d = x.shape[-1]
        h = nn.LayerNorm(dtype=self.dtype, name="ln")(x)
        return x + Mlp(d * self.mlp_ratio, d, dtype=self.dtype, name="mlp")(h)


def masked_mean(x, mask, axes):
    """Mean of x [..., D] over `axes` where mask [...] (same leading shape, no D) is True; 0 if none valid."""
    m = mask.astype(x.dtype)[..., None]
    return jnp.sum(x * m, axis=axes) / jnp.maximum(jnp.sum(m, axis=axes), 1.0)
