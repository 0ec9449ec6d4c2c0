"""The COIL policy: 3D coordinate encoders, spatio-temporal transformer, flow-matching UNet head.

Token grid: the encoded spec c [B, H, K, D] (+ step positional encoding) and the encoded tracked keypoints
u [B, 1, K, D] (+ a learned "current" embedding instead of a step position) are concatenated along time
into [B, H+1, K, D] (u is slot 0). Each spatio-temporal layer does
    temporal self-attn (per keypoint, over H+1) -> cross-attn to point tokens -> MLP ->
    spatial self-attn (per step, over K) -> cross-attn to point tokens -> MLP,
all pre-LayerNorm residual blocks. With `spec_offsets`, each spec token adds an encoding of c[j, k] - u[k];
with `keypoint_center`, each u token one of u[k] minus a centroid of the valid keypoints (`_keypoint_centroid`).
Padded steps / keypoints are masked as keys and excluded from the final masked mean-pool, so they never
change the output. No positional encoding over keypoints, so the model is
permutation-equivariant over K and the pooled embedding permutation-invariant.

Condition: cond = [mean over valid tokens, mean over the valid u-slice tokens, MLP(proprio)] -> [B, 3D]
(ablation spatio_temporal=False: [temporal-encoder pool, spatial-encoder pool, point-cloud pool, MLP(proprio)]
-> [B, 4D]).
"""
import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from coil_jax.policy import layers
from coil_jax.policy.config import coord_encoder_options, unroll_loops, validate
from coil_jax.policy.pointcloud_tokens import tokenize
from coil_jax.policy.types import Observation, SpecBatch, check_batch
from coil_jax.policy.unet import ConditionalUnet1D


def _dtype(config):
    return jnp.bfloat16 if config.dtype == "bfloat16" else jnp.float32


class SpatioTemporalLayer(nn.Module):
    num_heads: int
    mlp_ratio: int
    dtype: object = jnp.float32
    attention_impl: str = "flax"

    @nn.compact
    def __call__(self, tok, time_mask, kp_mask, ctx, ctx_mask):
        """tok: [B, T, K, D] (T = H+1), time_mask: [B, T], kp_mask: [B, K], ctx: [B, M, D], ctx_mask: [B, M]."""
        B, T, K, D = tok.shape
        # (1) temporal self-attention, one sequence per keypoint: [B, K, T, D].
        x = jnp.swapaxes(tok, 1, 2)
        x = layers.SelfAttentionBlock(self.num_heads, self.dtype, self.attention_impl, name="temporal")(
            x, jnp.broadcast_to(time_mask[:, None, :], (B, K, T)))
        x = jnp.swapaxes(x, 1, 2).reshape(B, T * K, D)
        x = layers.CrossAttentionBlock(self.num_heads, self.dtype, self.attention_impl, name="cross0")(x, ctx, ctx_mask)
        x = layers.MlpBlock(self.mlp_ratio, self.dtype, name="mlp0")(x)
        # (2) spatial self-attention, one set per step: [B, T, K, D].
        x = x.reshape(B, T, K, D)
        x = layers.SelfAttentionBlock(self.num_heads, self.dtype, self.attention_impl, name="spatial")(
            x, jnp.broadcast_to(kp_mask[:, None, :], (B, T, K)))
        x = x.reshape(B, T * K, D)
        x = layers.CrossAttentionBlock(self.num_heads, self.dtype, self.attention_impl, name="cross1")(x, ctx, ctx_mask)
        x = layers.MlpBlock(self.mlp_ratio, self.dtype, name="mlp1")(x)
        return x.reshape(B, T, K, D)


class SelfAttentionLayer(nn.Module):
    """Ablation: one plain transformer layer over axis -2. x: [..., L, D], mask: [..., L]."""
    num_heads: int
    mlp_ratio: int
    dtype: object = jnp.float32
    attention_impl: str = "flax"

    @nn.compact
    def __call__(self, x, mask):
        x = layers.SelfAttentionBlock(self.num_heads, self.dtype, self.attention_impl, name="attn")(x, mask)
        return layers.MlpBlock(self.mlp_ratio, self.dtype, name="mlp")(x)


def _keypoint_centroid(keypoints, targets, step_mask, kp_mask, mode: str):
    """[B, 3]: the centroid of the valid keypoints [B, K, 3] ("mean"), or ("moving") their mean weighted by how
    far the spec moves each, max over valid steps j of |c[j, k] - c[0, k]| (targets [B, H, K, 3]); the plain
    mean where no valid keypoint moves. Padded steps and keypoints get no weight."""
    w = kp_mask.astype(keypoints.dtype)  # [B, K]
    if mode == "moving":
        moved = jnp.linalg.norm(targets - targets[:, :1], axis=-1)  # [B, H, K]
        motion = jnp.max(jnp.where(step_mask[:, :, None], moved, 0.0), axis=1) * w
        w = jnp.where(jnp.sum(motion, 1, keepdims=True) > 1e-6, motion, w)
    return jnp.sum(keypoints * w[..., None], 1) / jnp.maximum(jnp.sum(w, 1, keepdims=True), 1e-9)


class COILPolicy(nn.Module):
    """COIL policy. encode(obs, spec, train) -> cond [B, C]; velocity(cond, A^tau [B,Ta,A], tau [B]) -> [B,Ta,A]
    (= velocity_from_conditioning(head_conditioning(cond, tau), A^tau): the head's two phases)."""
    config: ml_collections.ConfigDict

    def setup(self):
        c = self.config
        validate(c)
        dt = _dtype(c)
        D = c.embed_dim
        enc = coord_encoder_options(c)
        self.x_encoder = layers.CoordEncoder(c.encoder_hidden, D, dt, **enc)
        self.u_encoder = layers.CoordEncoder(c.encoder_hidden, D, dt, **enc)
        self.c_encoder = layers.CoordEncoder(c.encoder_hidden, D, dt, **enc)
        def offset_encoder(scale):  # Fourier features of a displacement / scale (metres)
            s = float(scale)
            return layers.CoordEncoder(c.encoder_hidden, D, dt, encoding="fourier", center=(0.0, 0.0, 0.0),
                                       scale=(s, s, s), num_freqs=int(c.get("coord_num_freqs", 6)))

        if c.get("spec_offsets", False):
            self.offset_encoder = offset_encoder(c.spec_offset_scale)
        if c.get("point_local_offsets", False):
            self.local_encoder = offset_encoder(c.point_local_scale)
        if c.get("keypoint_center", "none") != "none":
            self.centered_encoder = offset_encoder(c.keypoint_center_scale)
        self.step_pe_proj = nn.Dense(D, dtype=dt)
        self.current_embed = self.param("current_embed", nn.initializers.normal(0.02), (D,))
        self.proprio_encoder = layers.Mlp(D, D, dt)
        attn = c.get("attention_impl", "flax")
        # remat: recompute each layer's activations in the backward pass (memory for batch size)
        st_cls = nn.remat(SpatioTemporalLayer) if c.get("remat", False) else SpatioTemporalLayer
        sa_cls = nn.remat(SelfAttentionLayer) if c.get("remat", False) else SelfAttentionLayer
        if c.spatio_temporal:
            self.ctx_norm = nn.LayerNorm(dtype=dt)
            self.st_layers = [st_cls(c.num_heads, c.mlp_ratio, dt, attn) for _ in range(c.num_layers)]
        else:
            self.temporal_layers = [sa_cls(c.num_heads, c.mlp_ratio, dt, attn) for _ in range(c.num_layers)]
            self.spatial_layers = [sa_cls(c.num_heads, c.mlp_ratio, dt, attn) for _ in range(c.num_layers)]
            self.point_mlp = layers.Mlp(D, D, dt)
        self.out_norm = nn.LayerNorm(dtype=dt)
        self.head = ConditionalUnet1D(
            out_dim=c.action_dim, down_dims=tuple(c.unet_down_dims), kernel_size=c.unet_kernel_size,
            n_groups=c.unet_n_groups, time_embed_dim=c.time_embed_dim, dtype=dt,
            conv_impl=c.get("unet_conv_impl", "matmul"))

    def _step_encoding(self, step_mask):
        """[B, H] -> [B, H, D] positional encoding of the spec steps."""
        c = self.config
        if c.positional_encoding == "normalized":
            pe = layers.nerf_encoding(layers.normalized_step_positions(step_mask), c.pe_num_freqs)
        else:
            pe = layers.vaswani_encoding(layers.absolute_step_positions(step_mask), 2 * c.pe_num_freqs)
        return self.step_pe_proj(pe)

    def encode(self, obs: Observation, spec: SpecBatch, train: bool = False):
        """Condition for the head. Returns cond [B, C] float32 (C = 3D, or 4D without spatio-temporal attn).

        `train` is accepted for the API (no dropout in this model).
        """
        del train
        check_batch(obs, spec)
        c = self.config
        if obs.proprio.shape[-1] != c.proprio_dim:
            raise ValueError(f"proprio: expected shape [B, {c.proprio_dim}], got {obs.proprio.shape}")
        step_mask = spec.step_mask.astype(bool)
        kp_mask = spec.keypoint_mask.astype(bool)
        pts_mask = obs.points_mask.astype(bool)
        B = obs.points.shape[0]

        # 3D encoding: one shared MLP per modality.
        ct = self.c_encoder(spec.targets) + self._step_encoding(step_mask)[:, :, None, :]  # [B, H, K, D]
        if c.get("spec_offsets", False):
            ct = ct + self.offset_encoder(spec.targets - obs.keypoints[:, None])  # c[j, k] - u[k]
        ut = self.u_encoder(obs.keypoints)[:, None] + self.current_embed.astype(ct.dtype)  # [B, 1, K, D]
        if c.get("keypoint_center", "none") != "none":
            centroid = _keypoint_centroid(obs.keypoints, spec.targets, step_mask, kp_mask, c.keypoint_center)
            ut = ut + self.centered_encoder(obs.keypoints - centroid[:, None])[:, None]
        tok = jnp.concatenate([ut, ct], axis=1)  # [B, H+1, K, D]
        time_mask = jnp.concatenate([jnp.ones((B, 1), bool), step_mask], axis=1)  # [B, H+1]
        pt_feat = self.x_encoder(obs.points)  # [B, N, D]
        local_fn = self.local_encoder if c.get("point_local_offsets", False) else None
        ctx, ctx_mask, _ = tokenize(obs.points, pts_mask, pt_feat, c.num_context_tokens, c.knn_k,
                                  unroll_loops(c), local_fn)

        tok_mask = time_mask[:, :, None] & kp_mask[:, None, :]  # [B, H+1, K]
        if c.spatio_temporal:
            ctx = self.ctx_norm(ctx)
            for layer in self.st_layers:
                tok = layer(tok, time_mask, kp_mask, ctx, ctx_mask)
            tok = self.out_norm(tok).astype(jnp.float32)
            pooled = [layers.masked_mean(tok, tok_mask, (1, 2)),
                      layers.masked_mean(tok[:, 0], kp_mask, 1)]
        else:
            # Ablation: a temporal encoder and a spatial encoder on the same tokens, pooled separately, and a
            # pooled point encoder; concatenated (no cross-attention).
            H1, K = tok.shape[1:3]
            xt = jnp.swapaxes(tok, 1, 2)  # [B, K, H+1, D]
            tmask = jnp.broadcast_to(time_mask[:, None, :], (B, K, H1))
            for layer in self.temporal_layers:
                xt = layer(xt, tmask)
            xs = tok
            smask = jnp.broadcast_to(kp_mask[:, None, :], (B, H1, K))
            for layer in self.spatial_layers:
                xs = layer(xs, smask)
            xt = self.out_norm(jnp.swapaxes(xt, 1, 2)).astype(jnp.float32)
            xs = self.out_norm(xs).astype(jnp.float32)
            p = self.point_mlp(ctx).astype(jnp.float32)
            pooled = [layers.masked_mean(xt, tok_mask, (1, 2)), layers.masked_mean(xs, tok_mask, (1, 2)),
                      layers.masked_mean(p, ctx_mask, 1)]
        prop = self.proprio_encoder(obs.proprio.astype(_dtype(c))).astype(jnp.float32)
        return jnp.concatenate(pooled + [prop], axis=-1)

    def _check_head_inputs(self, B, noisy_actions=None, tau=None):
        c = self.config
        expected = (B, c.action_horizon, c.action_dim)
        if noisy_actions is not None and noisy_actions.shape != expected:
            raise ValueError(f"noisy_actions: expected shape [B, Ta, A] = {expected}, got {noisy_actions.shape}")
        if tau is not None and tau.shape != (B,):
            raise ValueError(f"tau: expected shape [B] = ({B},), got {tau.shape}")

    def velocity(self, cond, noisy_actions, tau):
        """cond [B, C], noisy_actions A^tau [B, Ta, A], tau [B] -> predicted velocity [B, Ta, A] float32."""
        self._check_head_inputs(cond.shape[0], noisy_actions, tau)
        return self.head(noisy_actions, tau, cond)

    def head_conditioning(self, cond, tau):
        """cond [B, C], tau [B] -> films: the head's FiLM scales and biases at (tau, cond), a dict of [B, 2F] arrays.

        velocity_from_conditioning(head_conditioning(cond, tau), A^tau) == velocity(cond, A^tau, tau); the split
        lets a sampler compute the films of all its steps in one batched pass.
        """
        self._check_head_inputs(cond.shape[0], tau=tau)
        return self.head.conditioning(tau, cond)

    def velocity_from_conditioning(self, films, noisy_actions):
        """films (`head_conditioning`, batch B), noisy_actions A^tau [B, Ta, A] -> velocity [B, Ta, A] float32."""
        sizes = {x.shape[0] for x in jax.tree.leaves(films)}
        if len(sizes) != 1:
            raise ValueError(f"films: expected one batch size B over its arrays, got {sorted(sizes)}")
        self._check_head_inputs(sizes.pop(), noisy_actions)
        return self.head.denoise(noisy_actions, films)

    def __call__(self, obs, spec, noisy_actions, tau, train: bool = False):
        return self.velocity(self.encode(obs, spec, train), noisy_actions, tau)


def example_batch(config, B: int = 2, N: int = 128, H: int = 4, K: int = 3, seed: int = 0):
    """A random, fully valid batch with the right shapes: (Observation, SpecBatch, actions [B, Ta, A])."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform([0.2, -0.4, 0.0], [0.8, 0.4, 0.3], size=(B, N, 3)).astype(np.float32)
    kp = pts[:, :K] + 0.01 * rng.normal(size=(B, K, 3)).astype(np.float32)
    drift = np.linspace(0.0, 1.0, H, dtype=np.float32)[None, :, None, None] * rng.normal(
        scale=0.1, size=(B, 1, K, 3)).astype(np.float32)
    obs = Observation(points=jnp.asarray(pts), points_mask=jnp.ones((B, N), bool), keypoints=jnp.asarray(kp),
                      proprio=jnp.asarray(rng.normal(size=(B, config.proprio_dim)).astype(np.float32)))
    spec = SpecBatch(targets=jnp.asarray(kp[:, None] + drift), step_mask=jnp.ones((B, H), bool),
                     keypoint_mask=jnp.ones((B, K), bool))
    actions = jnp.asarray(rng.normal(size=(B, config.action_horizon, config.action_dim)).astype(np.float32))
    return obs, spec, actions


def init_params(config, rng, batch_example=None):
    """Model variables {"params": ...} (float32). batch_example: (obs, spec[, actions]) or None for example_batch."""
    if batch_example is None:
        batch_example = example_batch(config, B=1)
    obs, spec = batch_example[0], batch_example[1]
    B = obs.points.shape[0]
    model = COILPolicy(config)
    a = jnp.zeros((B, config.action_horizon, config.action_dim), jnp.float32)
    # jit: eager init of the UNet is op-by-op and slow on a CPU.
    return jax.jit(model.init)(rng, obs, spec, a, jnp.zeros((B,), jnp.float32))


def param_count(params) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))
