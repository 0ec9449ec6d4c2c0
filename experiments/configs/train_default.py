"""Training on the CPU-sized embedded default dataset (`make collect` -> data/default).

    python -m experiments.train --config=experiments/configs/train_default.py [--config.num_steps=...]

A small policy (the "tiny" model preset widened a little, Ta = 16) that trains in minutes on a laptop CPU.
"""
import ml_collections

from coil_jax.policy.config import model_config


def get_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.data_dir = "data/default"
    c.workdir = "runs/default"

    c.num_steps = 2000
    c.per_device_batch_size = 32  # global batch = per_device_batch_size * jax.device_count()
    c.log_every = 25
    c.checkpoint_every = 500
    c.max_to_keep = 3
    c.async_checkpoint = True
    c.resume = True  # continue from the latest checkpoint in <workdir>/checkpoints
    c.tensorboard = True
    c.progress_bar = True
    c.donate_state = True
    # Compile every train step (one per size bucket), the initialisation and the validation program before the
    # first step (coil_jax.train.loop.compile_concurrently); False: each compiles when first called.
    c.precompile = True
    # Threads for those compiles: 0 = one on a GPU or TPU (the autotuner times kernels on the device), one per
    # program on the CPU (coil_jax.train.loop.precompile_workers).
    c.precompile_workers = 0

    # Held-out validation (coil_jax/train/validate.py): floor(val_fraction * episodes) whole episodes never
    # trained on; every val_every steps, the EMA policy's loss and sampled-chunk errors on val_batches
    # fixed batches of their frames, and at the run's last step. No episode is held out when
    # val_fraction * episodes < 1. val_every = 0: no validation at all (nothing compiled for it: a GPU run
    # evaluated in closed loop right after saves the minute the first validation spends compiling).
    c.val_fraction = 0.05
    c.val_every = 500
    c.val_batches = 4
    # The same metrics on fixed frames of training episodes ('fit/*'): fit near hold-still = underfitting,
    # fit far below val = memorising. 0 = off.
    c.fit_batches = 2
    # The same metrics at the first frame of held-out episodes ('start/*'): where the policy reaches and how it
    # turns the hand from home, before anything moved. 0 = off.
    c.start_batches = 1

    # Share of each batch drawn at an episode's first early_frames frames instead of uniformly over frames
    # (coil_jax.train.sampler): there the policy must read the grasp yaw from the object, later the hand's own
    # turn shows it. 0 = the paper's uniform frames.
    c.early_fraction = 0.0
    c.early_frames = 8

    c.ema_decay = 0.995
    c.mask_padded_actions = True  # no loss on the chunk past the episode end (padded with the last action)

    # Multi-host (see coil_jax/train/sharding.py). Leave the coordinator empty to auto-detect the cluster.
    c.distributed = False
    c.coordinator_address = ""
    c.num_processes = 1
    c.process_id = 0

    c.optim = ml_collections.ConfigDict()
    c.optim.lr = 1e-3
    c.optim.warmup_steps = 100
    c.optim.final_lr_ratio = 0.05
    c.optim.b1 = 0.9
    c.optim.b2 = 0.999
    c.optim.eps = 1e-8
    c.optim.weight_decay = 1e-4
    c.optim.grad_clip_norm = 1.0

    c.augment = ml_collections.ConfigDict()
    c.augment.flow_randomization = True  # ablation "w/o flow randomization": False (H = h_max evenly, K = k_max)
    # H ~ U[2, h_max], K ~ U[k_min, k_max]. The policy takes no larger spec than it trained on
    # (model.trained_h_max / trained_k_max): 32 x 32 covers every evaluation granularity (Dense: 32 x 32).
    c.augment.h_max = 32
    c.augment.k_min = 1
    c.augment.k_max = 32
    # Spec size buckets (augment.size_buckets): () = every spec padded to (h_max, k_max), one compiled step.
    # With (16, 32) each: each step's batch shares one of 4 buckets, drawn so that H and K stay uniform.
    # On the 2-core CPU (bench_train --preset=cpu, session 10): 95 samples/s against 57 padded to 32 x 32
    # (243 for the former 16 x 8 range), for 4 compiles (~20 s each) instead of one.
    c.augment.h_buckets = (16, 32)
    c.augment.k_buckets = (16, 32)
    c.augment.keypoint_noise = True  # ablation "w/o tracked keypoint noise": False
    c.augment.sigma_visible = 0.005  # m, noise on u_t of keypoints some camera sees
    c.augment.sigma_occluded = 0.03  # m, of keypoints no camera sees
    c.augment.point_noise = 0.003  # m, per-point jitter of the point cloud
    c.augment.spurious_fraction = 0.03  # valid points replaced by uniform points in the workspace box
    c.augment.workspace_lo = ()  # () = the bounding box of the dataset's valid points
    c.augment.workspace_hi = ()

    m = model_config("tiny")
    m.embed_dim = 32
    m.encoder_hidden = 32
    m.num_layers = 2
    m.num_heads = 4
    m.num_context_tokens = 16
    m.knn_k = 8
    m.action_horizon = 16
    m.unet_down_dims = (32, 64)
    m.time_embed_dim = 32
    c.model = m
    return c
