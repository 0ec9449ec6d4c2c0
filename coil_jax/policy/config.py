"""Model configuration of the COIL policy (sizes, ablation switches, input limits).

`model_config()` is the H100 default; `model_config("tiny")` is a few-thousand-parameter model for CPU tests.
Training-data switches (flow randomisation, tracked-keypoint noise) belong to the trainer's config, not here.
"""
import json

import ml_collections

from coil_jax.policy.actions import check_action_positions

# How the head's convolutions run (`unet_conv_impl`; same parameters, same values): "matmul" = one GEMM over
# the k shifted views (fast at batch 1; what `infer` always uses), "lax" = XLA's convolution (cuDNN on a GPU).
CONV_IMPLS = ("matmul", "lax")

PRESETS = ("default", "tiny")
POSITIONAL_ENCODINGS = ("normalized", "absolute")
ATTENTION_IMPLS = ("flax", "xla", "cudnn")
COORD_ENCODINGS = ("fourier", "linear")  # coil_jax.policy.layers.coord_features
DTYPES = ("float32", "bfloat16")
KEYPOINT_CENTERS = ("none", "mean", "moving")  # model.keypoint_center


def model_config(preset: str = "default") -> ml_collections.ConfigDict:
    """Returns the model ConfigDict for `preset` in {"default", "tiny"}."""
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, got {preset!r}")
    c = ml_collections.ConfigDict()

    # Input / output spaces.
    c.proprio_dim = 17  # 7 joints, gripper, tcp pos (3), tcp rot6d (6)
    c.action_dim = 10  # [x, y, z, r6, g] (docs/ARCHITECTURE.md "Action space")
    c.action_horizon = 16  # T_a
    # TCP position targets "absolute" (base frame) or "relative" to the TCP position at the chunk's first
    # frame (coil_jax/policy/actions.py); `infer` returns absolute actions either way.
    c.action_positions = "absolute"

    # Encoders and the spatio-temporal transformer.
    c.embed_dim = 256  # D
    c.encoder_hidden = 128  # hidden width of the per-point coordinate MLPs
    c.num_layers = 4
    c.num_heads = 8
    c.mlp_ratio = 4
    c.num_context_tokens = 64  # point-cloud tokens after farthest-point sampling
    c.knn_k = 16  # neighbours max-pooled into each point-cloud token
    c.pe_num_freqs = 8  # normalised PE: sin/cos(2^i * pi * s), i < pe_num_freqs (2^7 pi separates 1/63)
    # What the coordinate encoders see (layers.coord_features): "fourier" = (xyz - coord_center) / coord_scale
    # with sin/cos(2^i pi p), i < coord_num_freqs; "linear" = raw xyz (checkpoints written before the option:
    # a config without the key loads as "linear"). Default centre / scale: the point-cloud crop's box
    # (coil_jax.spec.POINT_CLOUD_CROP), so the workspace maps to about [-1, 1]^3; the finest period is 1/16 of
    # the half-size at 6 frequencies (~3 cm in x).
    c.coord_encoding = "fourier"
    c.coord_center = (0.55, 0.0, 0.35)
    c.coord_scale = (0.45, 0.65, 0.35)
    c.coord_num_freqs = 6
    # Spec offsets: each spec token also encodes c[j, k] - u[k] (where keypoint k must go from where it is
    # now), through a fourth coordinate MLP (Fourier features of the offset / spec_offset_scale). The paper's
    # encoders see absolute coordinates only (False, the default); offsets hand the model the motion that a
    # random primitive's spec asks for instead of leaving it to recover the difference through attention.
    c.spec_offsets = False
    c.spec_offset_scale = 0.3  # metres: offsets of this size map to about [-1, 1]
    # Local point offsets: each point-cloud token pools, with every neighbour's features, an encoding of its
    # offset from the token's centre (PointNet++'s local frame; a fifth coordinate MLP, Fourier features of the
    # offset / point_local_scale). Off (the default), a token pools absolute-coordinate features only. In the
    # yaw probe (docs/RESULTS.md, section 4) it learnt an object's yaw faster early on, not better at 6,000 steps.
    c.point_local_offsets = False
    c.point_local_scale = 0.05  # metres: a token's neighbourhood (knn_k points) spans a few centimetres
    # Centred keypoints: each tracked-keypoint token u[k] also encodes u[k] - a centroid of the valid keypoints
    # (a sixth coordinate MLP, Fourier features of the offset / keypoint_center_scale): the keypoints' shape (an
    # elongated object's axis, the grasp's yaw) in a translation-free frame, where from absolute coordinates the
    # spatial attention must learn to subtract them. "mean": the plain centroid; "moving": weighted by how far
    # the spec moves each keypoint (max_j |c[j, k] - c[0, k]|; the plain centroid where nothing moves), so that
    # it sits on the object the spec moves, not between it and the static ones. "none" (the default): the
    # paper's absolute encoders.
    c.keypoint_center = "none"
    c.keypoint_center_scale = 0.1  # metres: keypoints on one object lie within ~10 cm of their centroid

    # Ablations (evaluation issue).
    c.spatio_temporal = True  # False: separate temporal / spatial encoders + pooled point encoder, no cross-attn
    c.positional_encoding = "normalized"  # or "absolute": raw step index j with the Vaswani encoding

    # Flow-matching UNet head (Diffusion Policy's ConditionalUnet1D).
    c.unet_down_dims = (256, 512, 1024)
    c.unet_kernel_size = 5
    c.unet_n_groups = 8
    c.time_embed_dim = 128
    # The head's convolutions in training: "matmul" (GEMM over shifted views) or "lax" (XLA/cuDNN
    # convolution); same parameters and values. `infer` always uses "matmul", the fast form at batch 1.
    c.unet_conv_impl = "matmul"

    # Flow matching.
    c.num_sampling_steps = 16  # Euler steps, d tau = 1/16
    # tau ~ Beta(1.5, 1.0), the paper's words in its convention (tau = 0 noise, 1 data): more weight near the
    # data. pi0, whose prior this looks like, puts the Beta(1.5, 1) on 1 - tau (the noisy end): that is
    # tau_beta_a = 1.0, tau_beta_b = 1.5 here (docs/RESULTS.md section 4, the yaw probe of session 38).
    c.tau_beta_a = 1.5
    c.tau_beta_b = 1.0

    # Unroll the two sequential loops (farthest-point sampling, the Euler steps) into straight-line code:
    # identical results, longer compiles. None (auto): in training unrolled on GPU/TPU, rolled on the CPU (no
    # faster there, slower compile); `infer` (and the evaluation's rollouts) rolled everywhere: on an H200 in
    # session 54 rolled was the faster (Dense 10.2-10.5 ms against 11.0-11.1) and compiled 3-4x faster.
    c.unroll_loops = None

    # Compute dtype of activations; parameters stay float32.
    c.dtype = "float32"
    # Attention kernel (layers.attention_fn): "flax" einsum attention, "xla" or "cudnn" (fused, GPU + bf16,
    # prefix key masks) through jax.nn.dot_product_attention.
    c.attention_impl = "flax"
    # Recompute each transformer layer in the backward pass (less activation memory, more FLOPs).
    c.remat = False

    # Limits for `infer` (padding buckets and validation; base frame, metres).
    c.h_max = 32
    c.k_max = 32
    c.h_buckets = (8, 16, 32, 64)
    c.k_buckets = (8, 16, 32, 64)
    c.n_min_bucket = 256  # point clouds are padded to the next power of two >= this
    c.n_max = 8192
    c.workspace_low = (-0.6, -1.0, -0.5)
    c.workspace_high = (1.4, 1.0, 1.5)
    # The largest spec the policy was trained on (the trainer sets them from augment.h_max / k_max; None =
    # unknown, e.g. an untrained policy): `infer` refuses more valid steps or keypoints than this, as out of
    # the training distribution, whatever the padded shape (h_max / k_max above bound only that).
    c.trained_h_max = None
    c.trained_k_max = None

    if preset == "tiny":
        c.embed_dim = 16
        c.encoder_hidden = 16
        c.num_layers = 1
        c.num_heads = 2
        c.mlp_ratio = 2
        c.num_context_tokens = 8
        c.knn_k = 4
        c.pe_num_freqs = 4
        c.action_horizon = 8
        c.unet_down_dims = (16, 32)
        c.unet_kernel_size = 3
        c.unet_n_groups = 4
        c.time_embed_dim = 16
        c.h_buckets = (4, 8, 16, 32)
        c.k_buckets = (4, 8, 16, 32)
        c.n_min_bucket = 64
        c.n_max = 1024
    validate(c)
    return c


def validate(c: ml_collections.ConfigDict) -> None:
    """Raises ValueError for inconsistent model configs."""
    if c.positional_encoding not in POSITIONAL_ENCODINGS:
        raise ValueError(f"positional_encoding must be one of {POSITIONAL_ENCODINGS}, got {c.positional_encoding!r}")
    check_action_positions(c.get("action_positions", "absolute"))
    if c.get("unet_conv_impl", "matmul") not in CONV_IMPLS:
        raise ValueError(f"unet_conv_impl must be one of {CONV_IMPLS}, got {c.unet_conv_impl!r}")
    if c.dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {DTYPES}, got {c.dtype!r}")
    if c.get("unroll_loops", False) not in (True, False, None):
        raise ValueError(f"unroll_loops must be True, False or None (auto), got {c.unroll_loops!r}")
    enc = c.get("coord_encoding", "linear")
    if enc not in COORD_ENCODINGS:
        raise ValueError(f"coord_encoding must be one of {COORD_ENCODINGS}, got {enc!r}")
    if enc == "fourier":
        for name in ("coord_center", "coord_scale"):
            v = tuple(c.get(name) or ())
            if len(v) != 3:
                raise ValueError(f"{name}: expected 3 numbers (x, y, z, metres), got {v!r}")
        if min(c.coord_scale) <= 0:
            raise ValueError(f"coord_scale: expected 3 positive numbers, got {tuple(c.coord_scale)!r}")
        if not 0 <= int(c.coord_num_freqs) <= 16:
            raise ValueError(f"coord_num_freqs must be in [0, 16], got {c.coord_num_freqs!r}")
    if c.get("spec_offsets", False) and not float(c.spec_offset_scale) > 0:
        raise ValueError(f"spec_offset_scale: expected a positive length in metres, got {c.spec_offset_scale!r}")
    if c.get("point_local_offsets", False) and not float(c.point_local_scale) > 0:
        raise ValueError(f"point_local_scale: expected a positive length in metres, got {c.point_local_scale!r}")
    center = c.get("keypoint_center", "none")
    if center not in KEYPOINT_CENTERS:
        raise ValueError(f"keypoint_center must be one of {KEYPOINT_CENTERS}, got {center!r}")
    if center != "none" and not float(c.keypoint_center_scale) > 0:
        raise ValueError(f"keypoint_center_scale: expected a positive length in metres, "
                         f"got {c.keypoint_center_scale!r}")
    impl = c.get("attention_impl", "flax")
    if impl not in ATTENTION_IMPLS:
        raise ValueError(f"attention_impl must be one of {ATTENTION_IMPLS}, got {impl!r}")
    if impl == "cudnn" and c.dtype != "bfloat16":
        raise ValueError("attention_impl='cudnn' needs dtype='bfloat16' (cuDNN flash attention is bf16/fp16)")
    if c.embed_dim % c.num_heads:
        raise ValueError(f"embed_dim ({c.embed_dim}) must be divisible by num_heads ({c.num_heads})")
    factor = 2 ** (len(c.unet_down_dims) - 1)
    if c.action_horizon % factor:
        raise ValueError(f"action_horizon ({c.action_horizon}) must be divisible by "
                         f"2**(len(unet_down_dims)-1) = {factor}")
    for d in c.unet_down_dims:
        if d % c.unet_n_groups:
            raise ValueError(f"unet_down_dims entry {d} must be divisible by unet_n_groups ({c.unet_n_groups})")
    if c.h_max < 2 or c.k_max < 1:
        raise ValueError(f"need h_max >= 2 and k_max >= 1, got h_max={c.h_max}, k_max={c.k_max}")


def coord_encoder_options(c) -> dict:
    """The coordinate encoders' keyword arguments (layers.CoordEncoder) from a model config; a config
    written before `coord_encoding` existed gets the raw coordinates it was trained with."""
    enc = c.get("coord_encoding", "linear")
    if enc == "linear":
        return {"encoding": "linear"}
    return {"encoding": enc, "center": tuple(float(v) for v in c.coord_center),
            "scale": tuple(float(v) for v in c.coord_scale), "num_freqs": int(c.coord_num_freqs)}


def spec_limits(c) -> tuple[int, int]:
    """(H, K): the most valid spec steps and keypoints the policy takes (trained range, else h_max / k_max)."""
    h, k = c.get("trained_h_max"), c.get("trained_k_max")
    return (int(c.h_max) if h is None else int(h)), (int(c.k_max) if k is None else int(k))


def check_spec_size(c, h: int, k: int, what: str = "spec") -> None:
    """Raises ValueError if a spec of h valid steps and k valid keypoints exceeds `spec_limits(c)`."""
    h_lim, k_lim = spec_limits(c)
    trained = c.get("trained_h_max") is not None
    for name, n, lim, field in (("steps (H)", h, h_lim, "h_max"), ("keypoints (K)", k, k_lim, "k_max")):
        if n > lim:
            src = (f"the largest this policy was trained on (augment.{field}; retrain with a larger "
                   f"--config.augment.{field} to use such specs)") if trained else f"model.{field}"
            raise ValueError(f"{what}: {n} valid spec {name} exceeds {lim}, {src}")


def unroll_loops(c) -> bool:
    """The model's `unroll_loops` setting resolved for the default backend (True / False / None = auto)."""
    u = c.get("unroll_loops", False)
    if u is None:
        import jax

        return jax.default_backend() != "cpu"
    return bool(u)


def config_to_json(c: ml_collections.ConfigDict) -> str:
    """Canonical JSON of a model config (hashable: used as static pytree data of PolicyParams)."""
    return json.dumps(c.to_dict(), sort_keys=True, default=list)


def config_from_json(s: str) -> ml_collections.ConfigDict:
    d = json.loads(s)
    # JSON turns tuples into lists; the model wants tuples (hashable, as module attributes).
    d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    return ml_collections.ConfigDict(d)
