"""1D convolutional UNet velocity head, after Diffusion Policy's ConditionalUnet1D (Chi et al. 2023).

Layout is feature-last: x [B, T, C]. Every residual block is Conv1d-GroupNorm-Mish x2 with FiLM
(per-channel scale and bias) from the global condition = [flow-time embedding, policy condition].
The head runs in two phases, `ConditionalUnet1D.conditioning` (all that depends on the condition only: the
flow-time MLP, the FiLM Dense layers) and `.denoise` (the convolutions), so that a sampler runs the first once
for all its Euler steps.
"""
import functools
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
    """Conv1dBlock -> FiLM (per-channel scale and bias of the global condition) -> Conv1dBlock, plus the input
    (through a 1x1 conv where the width changes). Two phases: modulation(g [B, Dc]) -> film [B, 2 * features]
    depends on the condition only (a sampler computes it once for all its steps); __call__(x [B, T, Cin], film)
    -> [B, T, features]."""
    features: int
    kernel_size: int
    n_groups: int
    dtype: Dtype = jnp.float32
    conv_impl: str = "matmul"

    def setup(self):
        conv_block = lambda: Conv1dBlock(  # noqa: E731
            self.features, self.kernel_size, self.n_groups, self.dtype, self.conv_impl)
        self.block0 = conv_block()
        self.film = nn.Dense(2 * self.features, dtype=self.dtype)
        self.block1 = conv_block()
        # Called only where Cin != features; an uncalled submodule gets no parameters.
        self.residual = Conv1d(self.features, 1, dtype=self.dtype, impl=self.conv_impl)

    def modulation(self, g):
        """g: [B, Dc] -> [B, 2 * features] (scale, bias)."""
        return self.film(mish(g))

    def __call__(self, x, film):
        """x: [B, T, Cin], film: [B, 2 * features] (`modulation`) -> [B, T, features]."""
        h = self.block0(x)
        scale, bias = jnp.split(film[:, None, :], 2, axis=-1)
        h = self.block1(scale * h + bias)
        res = x if x.shape[-1] == self.features else self.residual(x)
        return h + res


class ConditionalUnet1D(nn.Module):
    """Velocity of an action chunk. __call__(x [B, T, A], tau [B], cond [B, C]) -> [B, T, A] (float32)
    = denoise(x, conditioning(tau, cond)).

    conditioning(tau, cond) -> films, {residual block name: [B, 2F]}: the flow-time MLP and every block's FiLM
    Dense, all of what depends on (tau, cond) only, so a sampler runs it once for all its Euler steps;
    denoise(x, films) -> [B, T, A] float32: the convolution path. Submodule names (time_fc0, down0_res0,
    down0_pool, mid_res0, up0_upsample, final_block, final_conv, ...) are the parameter paths.
    """
    out_dim: int
    down_dims: Sequence[int] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    time_embed_dim: int = 128
    dtype: Dtype = jnp.float32
    conv_impl: str = "matmul"

    def _res_blocks(self):
        """(name, features) of the residual blocks, in the order denoise runs them."""
        n, mid = len(self.down_dims), self.down_dims[-1]
        down = [(f"down{i}_res{j}", f) for i, f in enumerate(self.down_dims) for j in (0, 1)]
        up = [(f"up{i}_res{j}", self.down_dims[i]) for i in reversed(range(n - 1)) for j in (0, 1)]
        return down + [("mid_res0", mid), ("mid_res1", mid)] + up

    def setup(self):
        self.time_fc0 = nn.Dense(4 * self.time_embed_dim, dtype=self.dtype)
        self.time_fc1 = nn.Dense(self.time_embed_dim, dtype=self.dtype)
        # setattr: setup names a submodule after its attribute, and these names are computed.
        for name, f in self._res_blocks():
            setattr(self, name, ConditionalResidualBlock1D(f, self.kernel_size, self.n_groups, self.dtype,
                                                           self.conv_impl))
        conv = functools.partial(Conv1d, dtype=self.dtype, impl=self.conv_impl)
        for i, f in enumerate(self.down_dims[:-1]):
            setattr(self, f"down{i}_pool", conv(f, 3, strides=2, padding=(1, 1)))  # stride 2 halves T
            # Back to the resolution of level i (= nn.ConvTranspose(.., (4,), strides=(2,), padding="SAME")).
            setattr(self, f"up{i}_upsample", conv(self.down_dims[i + 1], 4, padding=(2, 2), input_dilation=2))
        self.final_block = Conv1dBlock(self.down_dims[0], self.kernel_size, self.n_groups, self.dtype,
                                       self.conv_impl)
        self.final_conv = conv(self.out_dim, 1)

    def conditioning(self, tau, cond):
        """tau [B], cond [B, C] -> {residual block name: FiLM [B, 2F]}."""
        t = time_embedding(tau, self.time_embed_dim)
        t = self.time_fc1(mish(self.time_fc0(t)))
        g = jnp.concatenate([t, cond.astype(t.dtype)], axis=-1)
        return {name: getattr(self, name).modulation(g) for name, _ in self._res_blocks()}

    def denoise(self, x, films):
        """x [B, T, A], films (`conditioning`) -> [B, T, A] float32."""
        block = lambda name, h: getattr(self, name)(h, films[name])  # noqa: E731
        h = x.astype(self.dtype)
        skips = []
        n = len(self.down_dims)
        for i in range(n):
            h = block(f"down{i}_res1", block(f"down{i}_res0", h))
            skips.append(h)
            if i < n - 1:
                h = getattr(self, f"down{i}_pool")(h)
        h = block("mid_res1", block("mid_res0", h))
        for i in reversed(range(n - 1)):
            h = jnp.concatenate([getattr(self, f"up{i}_upsample")(h), skips[i]], axis=-1)  # merge level i's skip
            h = block(f"up{i}_res1", block(f"up{i}_res0", h))
        out = self.final_conv(self.final_block(h))
        return out.astype(jnp.float32)

    def __call__(self, x, tau, cond):
        return self.denoise(x, self.conditioning(tau, cond))
