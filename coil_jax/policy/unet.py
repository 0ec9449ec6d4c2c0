"""1D convolutional UNet velocity head, after Diffusion Policy's ConditionalUnet1D (Chi et al. 2023).

Layout is feature-last: x [B, T, C]. Every residual block is Conv1d-GroupNorm-Mish x2 with FiLM
(per-channel scale and bias) from the global condition = [flow-time embedding, policy condition].
"""
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from coil_jax.policy.config import CONV_IMPLS
from coil_jax.policy.layers import mish, time_embedding

Dtype = Any


class Conv1d(nn.Module):
    """1D convolution as one matmul over the k shifted views of the input (im2col).

    x [B, T, Cin] -> [B, T_out, features]; parameters as nn.Conv's ("kernel" [k, Cin, features], "bias"),
    padding "SAME" or (lo, hi); input_dilation 2 with padding (2, 2) and k = 4 is nn.ConvTranspose's stride-2
    "SAME" upsampling (zeros between the inputs, the kernel unflipped), same parameters. Why not nn.Conv:
    the head runs at T <= 16 and, at inference, batch 1, where a generic convolution kernel is latency-bound
    (measured on the CPU: 160 ms for one 1024-channel k = 5 conv at batch 1); as a GEMM of
    [B * T_out, k * Cin] x [k * Cin, features] it is one matmul call that streams the weights once.
    impl="lax" runs the same convolution as lax.conv_general_dilated instead (training at large batch).
    """
    features: int
    kernel_size: int
    strides: int = 1
    padding: Any = "SAME"
    input_dilation: int = 1
    dtype: Dtype = jnp.float32
    impl: str = "matmul"  # or "lax": lax.conv_general_dilated, same parameters and values (CONV_IMPLS)

    @nn.compact
    def __call__(self, x):
        k, s, d = self.kernel_size, self.strides, self.input_dilation
        cin = x.shape[2]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, cin, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        T = (x.shape[1] - 1) * d + 1  # length after input dilation
        if self.padding == "SAME":  # lax's SAME: out = ceil(T / s), extra padding on the high side
            t_out = -(-T // s)
            total = max((t_out - 1) * s + k - T, 0)
            lo, hi = total // 2, total - total // 2
        else:
            lo, hi = self.padding
        if self.impl == "lax":
            y = jax.lax.conv_general_dilated(
                x.astype(self.dtype), kernel.astype(self.dtype), window_strides=(s,), padding=[(lo, hi)],
                lhs_dilation=(d,), dimension_numbers=("NWC", "WIO", "NWC"))
            return y + bias.astype(self.dtype)
        if self.impl != "matmul":
            raise ValueError(f"unet_conv_impl must be one of {CONV_IMPLS}, got {self.impl!r}")
        if d > 1:  # zeros between the inputs: [x0, 0, x1, 0, ..., x_{T-1}]
            x = jnp.zeros((x.shape[0], T, cin), x.dtype).at[:, ::d].set(x)
        B = x.shape[0]
        xp = jnp.pad(x.astype(self.dtype), ((0, 0), (lo, hi), (0, 0)))
        t_out = (T + lo + hi - k) // s + 1
        cols = jnp.stack([xp[:, i:i + s * (t_out - 1) + 1:s] for i in range(k)], axis=2)  # [B, T_out, k, Cin]
        y = cols.reshape(B, t_out, k * cin) @ kernel.reshape(k * cin, self.features).astype(self.dtype)
        return y + bias.astype(self.dtype)


class Conv1dBlock(nn.Module):
    features: int
    kernel_size: int
    n_groups: int
    dtype: Dtype = jnp.float32
    conv_impl: str = "matmul"

    @nn.compact
    def __call__(self, x):
        x = Conv1d(self.features, self.kernel_size, dtype=self.dtype, impl=self.conv_impl, name="conv")(x)
        x = nn.GroupNorm(num_groups=self.n_groups, dtype=self.dtype, name="gn")(x)
        return mish(x)


class ConditionalResidualBlock1D(nn.Module):
    features: int
    kernel_size: int
    n_groups: int
    dtype: Dtype = jnp.float32
    conv_impl: str = "matmul"

    @nn.compact
    def __call__(self, x, cond):
        """x: [B, T, Cin], cond: [B, Dc] -> [B, T, features]."""
        h = Conv1dBlock(self.features, self.kernel_size, self.n_groups, self.dtype, self.conv_impl, name="block0")(x)
        film = nn.Dense(2 * self.features, dtype=self.dtype, name="film")(mish(cond))
        scale, bias = jnp.split(film[:, None, :], 2, axis=-1)
        h = scale * h + bias
        h = Conv1dBlock(self.features, self.kernel_size, self.n_groups, self.dtype, self.conv_impl, name="block1")(h)
        res = x if x.shape[-1] == self.features else Conv1d(
            self.features, 1, dtype=self.dtype, impl=self.conv_impl, name="residual")(x)
        return h + res


class ConditionalUnet1D(nn.Module):
    """Velocity of an action chunk. __call__(x [B, T, A], tau [B], cond [B, C]) -> [B, T, A] (float32)."""
    out_dim: int
    down_dims: Sequence[int] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    time_embed_dim: int = 128
    dtype: Dtype = jnp.float32
    conv_impl: str = "matmul"

    @nn.compact
    def __call__(self, x, tau, cond):
        t = time_embedding(tau, self.time_embed_dim)
        t = nn.Dense(4 * self.time_embed_dim, dtype=self.dtype, name="time_fc0")(t)
        t = nn.Dense(self.time_embed_dim, dtype=self.dtype, name="time_fc1")(mish(t))
        g = jnp.concatenate([t, cond.astype(t.dtype)], axis=-1)

        block = lambda f, name: ConditionalResidualBlock1D(  # noqa: E731
            f, self.kernel_size, self.n_groups, self.dtype, self.conv_impl, name=name)
        h = x.astype(self.dtype)
        skips = []
        n = len(self.down_dims)
        for i, f in enumerate(self.down_dims):
            h = block(f, f"down{i}_res0")(h, g)
            h = block(f, f"down{i}_res1")(h, g)
            skips.append(h)
            if i < n - 1:  # stride-2 conv halves T
                h = Conv1d(f, 3, strides=2, padding=(1, 1), dtype=self.dtype, impl=self.conv_impl,
                           name=f"down{i}_pool")(h)
        mid = self.down_dims[-1]
        h = block(mid, "mid_res0")(h, g)
        h = block(mid, "mid_res1")(h, g)
        for i in reversed(range(n - 1)):
            f = self.down_dims[i]
            # Upsample back to the resolution of level i, then merge its skip
            # (= nn.ConvTranspose(.., (4,), strides=(2,), padding="SAME")).
            h = Conv1d(self.down_dims[i + 1], 4, padding=(2, 2), input_dilation=2, dtype=self.dtype,
                       impl=self.conv_impl, name=f"up{i}_upsample")(h)
            h = jnp.concatenate([h, skips[i]], axis=-1)
            h = block(f, f"up{i}_res0")(h, g)
            h = block(f, f"up{i}_res1")(h, g)
        h = Conv1dBlock(self.down_dims[0], self.kernel_size, self.n_groups, self.dtype, self.conv_impl,
                        name="final_block")(h)
        out = Conv1d(self.out_dim, 1, dtype=self.dtype, impl=self.conv_impl, name="final_conv")(h)
        return out.astype(jnp.float32)
