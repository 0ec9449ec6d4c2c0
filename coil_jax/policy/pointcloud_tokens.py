"""Point-cloud tokenisation: farthest-point sampling (FPS) + local max-pooling.

Choice: the point cloud x [B, N, 3] is first encoded per point by the shared x-encoder (layers.CoordEncoder);
then M context tokens (config.num_context_tokens) are formed PointNet++-style: FPS picks M well-spread
centres among the valid points, and each token is the max-pool of the encoded features of the k
(config.knn_k) nearest valid points to its centre. FPS keeps coverage of thin or small objects that uniform
subsampling misses, and max-pooling keeps local geometry in a fixed token budget, so cross-attention cost
is O((H+1) K M) regardless of N.

Properties that `infer`'s padding relies on:
* masked points are never chosen as centres nor pooled as neighbours;
* FPS is deterministic: it starts at the first valid point and breaks ties by the lowest index, so
  appending masked padding points never changes the tokens;
* with fewer valid points than M, only the first n_valid tokens are valid (token_mask), the rest repeat
  the first centre and are masked out of attention.
"""
import jax
import jax.numpy as jnp


def farthest_point_sampling(points, mask, num_samples: int, unroll: bool = False):
    """Indices of `num_samples` farthest-point-sampled valid points.

    points: [B, N, 3], mask: [B, N] bool. Returns (idx [B, M] int32, token_mask [B, M] bool).
    unroll: unroll the sequential loop (same result; on a GPU a rolled loop costs a host round trip and a
    few small kernel launches per iteration).
    """
    points = points.astype(jnp.float32)
    B, N, _ = points.shape
    first = jnp.argmax(mask, axis=-1).astype(jnp.int32)  # first valid point (0 if none)
    # Distance of every point to the chosen set; invalid points sit at -inf so argmax never picks them.
    neg_inf = jnp.full((B, N), -jnp.inf, jnp.float32)
    min_d = jnp.where(mask, jnp.inf, neg_inf)
    idx = jnp.zeros((B, num_samples), jnp.int32).at[:, 0].set(first)

    def body(i, carry):
        idx, min_d = carry
        last = jnp.take_along_axis(points, idx[:, i - 1, None, None], axis=1)  # [B, 1, 3]
        d = jnp.sum((points - last) ** 2, axis=-1)
        min_d = jnp.where(mask, jnp.minimum(min_d, d), neg_inf)
        # Once every valid point is chosen all distances are 0; fall back to the first centre (masked below).
        nxt = jnp.where(jnp.max(min_d, axis=-1) > 0, jnp.argmax(min_d, axis=-1), first).astype(jnp.int32)
        return idx.at[:, i].set(nxt), min_d

    idx, _ = jax.lax.fori_loop(1, num_samples, body, (idx, min_d), unroll=bool(unroll))
    n_valid = jnp.sum(mask, axis=-1)
    token_mask = jnp.arange(num_samples)[None, :] < n_valid[:, None]
    return idx, token_mask


def knn_max_pool(points, mask, features, centre_idx, k: int, local_fn=None):
    """Max-pool of features over the k nearest valid points to each centre.

    points: [B, N, 3], mask: [B, N], features: [B, N, D], centre_idx: [B, M]; local_fn: None, or a map
    [B, M, k, 3] -> [B, M, k, D] of each neighbour's offset from its centre, added to its features before the
    pool (PointNet++'s local frame: the shape of a patch, whatever its place).
    Returns (centres [B, M, 3], pooled [B, M, D]).
    """
    points = points.astype(jnp.float32)
    k = min(k, points.shape[1])
    centres = jnp.take_along_axis(points, centre_idx[..., None], axis=1)  # [B, M, 3]
    d = jnp.sum((centres[:, :, None, :] - points[:, None, :, :]) ** 2, axis=-1)  # [B, M, N]
    d = jnp.where(mask[:, None, :], d, jnp.inf)
    neg_d, nbr = jax.lax.top_k(-d, k)  # [B, M, k], nearest first (the centre itself)
    nbr_valid = jnp.isfinite(neg_d)
    f = jax.vmap(lambda feat, ix: feat[ix])(features, nbr)  # [B, M, k, D]
    if local_fn is not None:
        offsets = jax.vmap(lambda p, ix: p[ix])(points, nbr) - centres[:, :, None, :]  # [B, M, k, 3]
        f = f + local_fn(offsets).astype(f.dtype)
    f = jnp.where(nbr_valid[..., None], f, jnp.finfo(f.dtype).min)
    return centres, jnp.max(f, axis=2)


def tokenize(points, mask, features, num_tokens: int, k: int, unroll: bool = False, local_fn=None):
    """FPS + kNN max-pool (local_fn: see knn_max_pool). Returns (tokens [B, M, D], token_mask [B, M],
    centres [B, M, 3])."""
    idx, token_mask = farthest_point_sampling(points, mask, num_tokens, unroll)
    centres, pooled = knn_max_pool(points, mask, features, idx, k, local_fn)
    # Invalid tokens (no valid point at all) would hold finfo.min; zero them to keep LayerNorm finite.
    pooled = jnp.where(token_mask[..., None], pooled, 0)
    return pooled, token_mask, centres
