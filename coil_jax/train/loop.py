"""Train state, the jitted data-parallel train step, and the training loop.

The state is a dict pytree (what orbax saves)::

    {"step": int32 [], "params": flax variables, "ema_params": same, "opt_state": optax state,
     "rng": uint32 [2] (the run's base key; never advanced)}

Randomness: the step's key is fold_in(rng, step) -> (augmentation key, flow-matching key), and the host batch
of step s is a function of (seed, s, process) (`coil_jax.train.sampler`). So step s computes the same thing
whether or not the run was interrupted before it: resume is exact.

A step whose loss or gradient norm is not finite leaves the state unchanged (on device, by a select), and
the loop raises `FloatingPointError` naming that step before it saves anything, so no checkpoint ever holds
NaNs.
"""
from __future__ import annotations

import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from coil_jax.data.dataset import Dataset, observation_settings
from coil_jax.policy import flow
from coil_jax.policy.model import COILPolicy, example_batch, init_params
from coil_jax.train import augment, checkpoints, normalize, preemption, sharding, validate
from coil_jax.train.optim import apply_lr, lr_at, make_optimizer
from coil_jax.train.sampler import FIELDS, MMAP_FIELDS, Sampler

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------------------- state

def _state_init(config, model_config, tx):
    """() -> the fresh state of config.seed (jit it, or eval_shape it)."""
    def init():
        root = jax.random.PRNGKey(config.seed)
        k_init, k_run = jax.random.split(root)
        params = init_params(model_config, k_init, example_batch(model_config, B=1))
        return {"step": jnp.zeros((), jnp.int32), "params": params,
                "ema_params": jax.tree.map(jnp.copy, params), "opt_state": tx.init(params), "rng": k_run}

    return init


def state_initializer(config, model_config, tx, mesh):
    """jit() -> the fresh state, replicated over `mesh` (every process computes the same values)."""
    return jax.jit(_state_init(config, model_config, tx), out_shardings=sharding.replicated(mesh))


def create_train_state(config, model_config, tx, mesh) -> dict:
    """Fresh state from config.seed, replicated over `mesh`."""
    return state_initializer(config, model_config, tx, mesh)()


def abstract_train_state(config, model_config, tx, mesh):
    """Shapes / dtypes / shardings of the state without computing it (the restore target)."""
    shapes = jax.eval_shape(_state_init(config, model_config, tx))
    repl = sharding.replicated(mesh)
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=repl), shapes)


# ------------------------------------------------------------------------------------------------ step

def make_train_step(config, model, tx, mesh):
    """jit(step)(state, batch, norm, lr) -> (state, metrics); state/norm/lr replicated, batch sharded on 'data'.

    batch: the sampler's dict with a global leading axis; norm: normalize.NORM_KEYS -> arrays;
    lr: float32 scalar (optim.lr_at of this step).
    metrics: scalars 'loss', 'grad_norm', 'lr', 'finite' (bool), 'param_norm'.
    """
    aug_config = config.augment
    use_mask = config.mask_padded_actions
    positions = config.model.get("action_positions", "absolute")

    def step_fn(state, batch, norm, lr):
        key = jax.random.fold_in(state["rng"], state["step"])
        k_aug, k_loss = jax.random.split(key)
        obs, spec, actions, mask = augment.make_policy_batch(batch, k_aug, norm, aug_config, positions)

        def loss_fn(params):
            return flow.loss(model, params, obs, spec, actions, k_loss, mask if use_mask else None)

        (loss, _), grads = jax.value_and_grad(loss_fn, has_aux=True)(state["params"])
        grad_norm = optax.tree.norm(grads)
        updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], apply_lr(updates, lr))
        # EMA with the usual warm-up so the average is not dominated by the random init early on.
        step = state["step"]
        decay = jnp.minimum(config.ema_decay, (1.0 + step) / (10.0 + step)).astype(jnp.float32)
        ema = jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, state["ema_params"], params)
        new = {"step": step + 1, "params": params, "ema_params": ema, "opt_state": opt_state,
               "rng": state["rng"]}
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        new = jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, state)
        metrics = {"loss": loss, "grad_norm": grad_norm, "lr": lr, "finite": finite,
                   "param_norm": optax.tree.norm(params)}
        return new, metrics

    repl, data = sharding.replicated(mesh), sharding.data_sharded(mesh)
    return jax.jit(step_fn, in_shardings=(repl, data, repl, repl), out_shardings=(repl, repl),
                   donate_argnums=(0,) if config.get("donate_state", True) else ())


# Compiled steps shared by every `train` call of this process with the same config and mesh (tests and
# resume-in-process reuse them instead of recompiling).
_STEP_CACHE: dict = {}


PROGRAM_KEYS = ("model", "augment", "optim.b1", "optim.b2", "optim.eps", "optim.weight_decay",
                "optim.grad_clip_norm", "ema_decay", "mask_padded_actions", "donate_state")


def _program_key(config):
    """The config entries the compiled step depends on (not num_steps, lr, paths, logging, ...)."""
    out = {}
    for k in PROGRAM_KEYS:
        v = config
        for part in k.split("."):
            v = v.get(part) if hasattr(v, "get") else None
        out[k] = v.to_dict() if hasattr(v, "to_dict") else v
    return repr(sorted(out.items()))


def _cached_step(config, model, tx, mesh):
    key = (_program_key(config), tuple(d.id for d in mesh.devices.flat))
    if key not in _STEP_CACHE:
        _STEP_CACHE[key] = make_train_step(config, model, tx, mesh)
    return _STEP_CACHE[key]


def compile_concurrently(jobs: dict, workers: int | None = None) -> dict:
    """{name: (jitted fn, example args)} -> {name: the fn compiled ahead of time for those args' shapes}.

    The programs are traced one after another (tracing holds the GIL) and compiled side by side in up to
    `workers` threads (None: one per program; XLA compiles outside the GIL): the spec size buckets' train
    steps and the validation program build together at start-up, instead of each stalling the loop when
    first drawn (on an H100 a train step of the gpu preset compiles for ~100 s). They are the programs a call
    with arguments of these shapes and shardings builds, so jit's own caches (and the persistent one) serve
    the later calls. workers=1 compiles them in turn, in the calling thread.
    """
    lowered = {name: fn.lower(*args) for name, (fn, args) in jobs.items()}
    if workers == 1:
        return {name: low.compile() for name, low in lowered.items()}
    with ThreadPoolExecutor(max_workers=workers or max(1, len(lowered))) as pool:
        futures = {name: pool.submit(low.compile) for name, low in lowered.items()}
        return {name: f.result() for name, f in futures.items()}


def precompile_workers(config, backend: str | None = None) -> int | None:
    """Threads for compile_concurrently (config.precompile_workers; 0 or unset = by backend): one on a GPU or
    TPU, where XLA's autotuner times candidate kernels on the device, so compiles side by side disturb each
    other's timings (and may pick slower kernels): on an H200 (session 34) three compiling threads logged
    "Delay kernel timed out" and the six programs had not finished after 281 s, about what one after another
    takes at ~47 s a program (an estimate, not a side-by-side run). None (one per program) on the CPU, whose
    compiles are host work (1.06x, 2 cores, session 33)."""
    n = int(config.get("precompile_workers", 0) or 0)
    if n < 0:
        raise ValueError(f"config.precompile_workers = {n}: expected >= 0 (0 = one on a GPU or TPU, one per "
                         "program on the CPU)")
    if n:
        return n
    return None if (backend or jax.default_backend()) == "cpu" else 1


def bucket_configs(config) -> tuple[list, list[float]]:
    """(training config per spec size bucket, their probabilities) (augment.size_buckets); without buckets
    ([config], [1.0])."""
    buckets = augment.size_buckets(config.augment)
    if len(buckets) == 1:
        return [config], [1.0]
    configs = []
    for overrides, _ in buckets:
        c = ml_collections.ConfigDict(config.to_dict())
        c.augment = augment.bucket_config(config.augment, overrides)
        configs.append(c)
    return configs, [p for _, p in buckets]


# ------------------------------------------------------------------------------------------------ loop

# The workspace box's grid (m): the data's box rounded outward to it (resolve_config then clips it to the
# collector's crop). Why: the box is a constant of the compiled train step (augment.point_cloud_noise), so a box
# that moves with the data (its extremes over up to 1,024 sampled episodes) is another program, with another
# persistent-cache key, for every dataset: most likely why s52's fresh run on the grown dataset compiled its
# first step again (88.8 s, H200). Rounded, the datasets of one collector share one program.
WORKSPACE_GRID = 0.05


def workspace_box(points, points_mask, margin: float = 0.0, max_episodes: int = 1024,
                  grid: float | None = WORKSPACE_GRID):
    """Bounding box of the valid points (the collector's crop box, unless the scene never fills it) of every
    episode, or of `max_episodes` evenly spaced ones in larger datasets (the clouds may be on disk), widened by
    `margin` and rounded outward to multiples of `grid` (m; None: not rounded)."""
    E = points.shape[0]
    episodes = np.arange(E) if E <= max_episodes else np.linspace(0, E - 1, max_episodes).round().astype(np.int64)
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for e in episodes:
        one = np.array([e])  # an index array: the form a ShardedArray (memory-mapped clouds) gathers
        p = np.asarray(points[one][0], np.float32)[np.asarray(points_mask[one][0], bool)]
        if p.size:
            lo, hi = np.minimum(lo, p.min(0)), np.maximum(hi, p.max(0))
    lo, hi = lo - margin, hi + margin
    if grid:
        # round() first: a box already on the grid (0.1 / 0.05 = 2.0000000000000004) stays where it is
        lo = np.floor(np.round(lo / grid, 6)) * grid
        hi = np.ceil(np.round(hi / grid, 6)) * grid
    return tuple(round(float(x), 9) for x in lo), tuple(round(float(x), 9) for x in hi)


def resolve_config(config, arrays, observation=None) -> ml_collections.ConfigDict:
    """A copy of `config` with the data-dependent defaults filled in (saved with the checkpoint), and the
    trained spec range (augment.h_max / k_max) recorded as model.trained_h_max / trained_k_max.

    observation: the dataset's observation settings (coil_jax.data.dataset.observation_settings), stored as
    `config.observation` so that evaluation and deployment see what the policy was trained on.
    """
    config = ml_collections.ConfigDict(config.to_dict())
    for field in ("h_max", "k_max"):
        trained, limit = int(config.augment[field]), int(config.model[field])
        if trained > limit:
            raise ValueError(f"augment.{field} = {trained} exceeds model.{field} = {limit} (the largest spec the "
                             "policy takes): raise model." + field)
        # `infer` refuses specs beyond what the policy trained on (policy.config.check_spec_size)
        config.model["trained_" + field] = trained
    if observation is not None:
        config.observation = dict(observation)
    if not config.augment.workspace_lo or not config.augment.workspace_hi:
        lo, hi = workspace_box(arrays["points"], arrays["points_mask"])
        crop_lo, crop_hi = (observation or {}).get("crop_low"), (observation or {}).get("crop_high")
        if crop_lo is not None and crop_hi is not None:  # no spurious points where the collector crops
            lo = tuple(float(x) for x in np.maximum(lo, crop_lo))
            hi = tuple(float(x) for x in np.minimum(hi, crop_hi))
        config.augment.workspace_lo, config.augment.workspace_hi = lo, hi
    return config


def _check_finite(step, metrics):
    if not bool(metrics["finite"]):
        raise FloatingPointError(f"non-finite loss or gradient at step {step} (loss={float(metrics['loss'])}, "
                                 f"grad_norm={float(metrics['grad_norm'])}); the state was not updated and "
                                 "nothing after the last good checkpoint was saved")


def train(config, workdir: str | None = None, stop_at: int | None = None) -> dict:
    """Trains (or resumes) per `config`; returns {'state', 'history', 'val_history', 'norm_stats', 'config'}.

    workdir: checkpoints go to <workdir>/checkpoints (+ config.json, norm_stats.json, split.json), TensorBoard
      events to <workdir>/tb. Resumes from the latest checkpoint there when config.resume.
    stop_at: stop (after checkpointing) once this step is reached, as if killed there (for tests).
    A SIGTERM or Ctrl-C also stops it: the step in flight finishes and is checkpointed
    (`coil_jax.train.preemption`); 'stopped_at' in the result is that step (None otherwise).
    history: per logged step {'step', 'loss', 'grad_norm', 'lr', 'param_norm', 'samples_per_s', 'step_ms',
      'host_ms', 'dispatch_ms', 'wait_ms'}: the last four per step of the logged interval (the first step left
      out): its wall time and the parts of it spent building and sending the batch, dispatching the step, and
      waiting for the previous step's result (NaN for an interval of the first step alone).
    timings: seconds of the start-up phases ('load': dataset, config and split; 'sampler': the sampler and
      validators; 'compile': the initialisation, every train step (one per size bucket) and the validation
      program, compiled before the first step (config.precompile, precompile_workers); 'state': statistics and initialisation, after
      'compile', or the restore, before it; 'first_step': the first step, its compilation included without
      precompile) and 'validation' (every validation pass, the first one compiling). Logged at
      INFO ('coil_jax' logger), with one line per logged step when the progress bar is off.
    val_history: per validation step {'step', validate.METRICS...} of the held-out episodes (absent when no
      episode is held out: config.val_fraction * episodes < 1), plus 'fit_<metric>' of fixed frames of
      training episodes when config.fit_batches > 0 and 'start_<metric>' of held-out first frames when
      config.start_batches > 0; empty when neither.
    """
    workdir = workdir or config.workdir
    ckpt_dir = os.path.join(workdir, "checkpoints")
    is_main = jax.process_index() == 0
    mesh = sharding.make_mesh()
    local_bs = sharding.local_batch_size(config.per_device_batch_size)
    global_bs = sharding.global_batch_size(config.per_device_batch_size)

    timings, t_phase = {"validation": []}, time.perf_counter()

    def phase(name):
        nonlocal t_phase
        now = time.perf_counter()
        timings[name], t_phase = now - t_phase, now
        log.info("start-up: %s took %.1f s", name, timings[name])

    dataset = Dataset(config.data_dir)
    arrays = dataset.load_all(FIELDS, mmap=MMAP_FIELDS)
    config = resolve_config(config, arrays, observation_settings(dataset.metadata))
    train_ids, val_ids = validate.split_episodes(len(arrays["length"]), config.get("val_fraction", 0.0),
                                                 config.seed)
    phase("load")
    sampler = Sampler(arrays, batch_size=local_bs, action_horizon=config.model.action_horizon,
                      seed=config.seed, process_index=jax.process_index(), episodes=train_ids,
                      early_fraction=config.get("early_fraction", 0.0), early_frames=config.get("early_frames", 8))
    del arrays
    model = COILPolicy(config.model)
    # {prefix: Validator}: held-out episodes ('val') and, as the in-sample reference, training ones ('fit').
    validators = {}
    val_every = config.get("val_every", config.checkpoint_every)
    if val_every < 0:
        raise ValueError(f"config.val_every: expected >= 1 (steps between validations) or 0 (none), got {val_every}")
    if val_ids.size and val_every:  # val_every = 0: nothing validated, nothing compiled for it
        validators["val"] = validate.Validator(sampler, val_ids, config, model, mesh,
                                               config.get("val_batches", 4))
    if config.get("fit_batches", 0) > 0 and val_every:
        shared = validators["val"].step_fn if validators else None
        validators["fit"] = validate.Validator(sampler, train_ids, config, model, mesh, config.fit_batches,
                                               validate.FIT_SEED_OFFSET, shared)
    if val_ids.size and val_every and config.get("start_batches", 0) > 0:  # the held-out episodes' first frames
        validators["start"] = validate.Validator(sampler, val_ids, config, model, mesh, config.start_batches,
                                                 validate.START_SEED_OFFSET, validators["val"].step_fn,
                                                 first_frames=True)

    phase("sampler")
    tx = make_optimizer(config)
    ckpt = checkpoints.Checkpointer(ckpt_dir, max_to_keep=config.max_to_keep,
                                    async_save=config.async_checkpoint)
    latest = ckpt.latest_step() if config.resume else None
    abstract = abstract_train_state(config, config.model, tx, mesh)
    init_fn = None
    if latest is not None:
        # Resume with the statistics the run started with (recomputing could differ if data were added).
        norm_stats = checkpoints.load_norm_stats(ckpt_dir)
        state, sampler_state = ckpt.restore(latest, abstract)
        if sampler_state["seed"] != config.seed:
            raise ValueError(f"{ckpt_dir}: checkpoint seed {sampler_state['seed']} != config.seed {config.seed}")
        start = int(sampler_state["next_step"])
        assert start == int(state["step"]) == latest, (start, int(state["step"]), latest)
        log.info("resumed from %s step %d", ckpt_dir, start)
        jax.block_until_ready(state)
        phase("state")
    else:
        # Statistics of the training split only: held-out episodes count as empty (no copy of the arrays).
        train_length = np.zeros_like(sampler.length)
        train_length[train_ids] = sampler.length[train_ids]
        norm_stats = normalize.compute_norm_stats(
            [{"length": train_length, "actions": sampler.actions, "proprio": sampler.proprio}],
            action_positions=config.model.get("action_positions", "absolute"),
            action_horizon=config.model.action_horizon)
        init_fn = state_initializer(config, config.model, tx, mesh)
        start = 0
    norm = sharding.replicate({k: jnp.asarray(v) for k, v in norm_stats.items()}, mesh)
    # One compiled step per spec size bucket (augment.size_buckets; a single one by default), chosen per
    # step from (seed, step): the same on every host and after a resume. Compiled at start-up
    # (config.precompile) or when first drawn.
    configs, probs = bucket_configs(config)
    step_fns: dict = {}
    if config.get("precompile", True):
        # Every program this run calls (the initialisation too), compiled before the first step, side by side on
        # the CPU, in turn on a GPU (precompile_workers); the calls then find them in jit's cache.
        example = (abstract, sharding.shard_batch(sampler.batch(start), mesh), norm,
                   sharding.replicate(np.float32(0.0), mesh))
        jobs = {b: (_cached_step(c, model, tx, mesh), example) for b, c in enumerate(configs)}
        # The validators share one program or not; each compiles once.
        jobs.update({("val", id(v.step_fn)): (v.step_fn, (abstract["ema_params"], v.batches[0], norm, v.key))
                     for v in validators.values() if v.batches})
        if init_fn is not None:
            jobs["init"] = (init_fn, ())
        compile_concurrently(jobs, precompile_workers(config))
        phase("compile")
    if init_fn is not None:
        state = jax.block_until_ready(init_fn())
        phase("state")
    if is_main:
        checkpoints.check_or_write_split(ckpt_dir, sampler.length.shape[0], val_ids, resuming=latest is not None)
        # Rewritten on resume too (e.g. a longer num_steps), with the run's original norm stats.
        checkpoints.write_sidecars(ckpt_dir, config, norm_stats)

    def step_fn_for(step):
        """(compiled step of this step's bucket, whether this run calls it for the first time)."""
        b = augment.draw_bucket(config.seed, step, probs) if len(configs) > 1 else 0
        new = b not in step_fns
        if new:
            step_fns[b] = _cached_step(configs[b], model, tx, mesh)
        return step_fns[b], new

    writer = None
    if is_main and config.tensorboard:
        from tensorboardX import SummaryWriter

        writer = SummaryWriter(os.path.join(workdir, "tb"))
    end = config.num_steps if stop_at is None else min(stop_at, config.num_steps)
    bar = None
    if is_main and config.progress_bar:
        from tqdm import tqdm

        bar = tqdm(total=config.num_steps, initial=start, desc="train", dynamic_ncols=True)

    history, val_history, pending, stopped_at = [], [], None, None
    t_log, n_log = time.perf_counter(), 0
    # Where a step's wall time goes, per logged interval: the host building and sending the batch, the step's
    # dispatch, and the wait for the previous step's result. A wait near zero means the host, not the device,
    # bounds the throughput.
    split = {"host": 0.0, "dispatch": 0.0, "wait": 0.0}
    try:
        with preemption.StopRequest() as stop:
            for step in range(start, end):
                t_host = time.perf_counter()
                batch = sharding.shard_batch(sampler.batch(step), mesh)
                lr = sharding.replicate(np.float32(lr_at(config, step)), mesh)
                fn, new_program = step_fn_for(step)
                t_call = time.perf_counter()
                state, metrics = fn(state, batch, norm, lr)
                t_called = time.perf_counter()
                compiling = 0.0
                if new_program and step != start:
                    compiling = t_called - t_call  # a later bucket's compilation: out of the throughput
                    t_log += compiling
                # Check the previous step while this one runs (no pipeline stall).
                if pending is not None:
                    _check_finite(*pending)
                pending = (step, metrics)
                split["host"] += t_call - t_host
                split["dispatch"] += t_called - t_call - compiling
                split["wait"] += time.perf_counter() - t_called
                if step == start:
                    # Leave the first step (compilation) out of the throughput.
                    jax.block_until_ready(metrics)
                    phase("first_step")
                    t_log, n_log = time.perf_counter(), -1
                    split = dict.fromkeys(split, 0.0)
                n_log += 1
                done = step + 1
                if done % config.log_every == 0 or done == end:
                    _check_finite(*pending)
                    m = jax.device_get(metrics)
                    dt = time.perf_counter() - t_log
                    rec = {"step": done, "loss": float(m["loss"]), "grad_norm": float(m["grad_norm"]),
                           "lr": float(m["lr"]), "param_norm": float(m["param_norm"]),
                           "samples_per_s": n_log * global_bs / dt if n_log > 0 else float("nan"),
                           "step_ms": 1e3 * dt / n_log if n_log > 0 else float("nan"),
                           **{f"{k}_ms": 1e3 * v / n_log if n_log > 0 else float("nan") for k, v in split.items()}}
                    history.append(rec)
                    if writer is not None:
                        for k in ("loss", "grad_norm", "lr", "param_norm", "samples_per_s", "host_ms", "dispatch_ms",
                                  "wait_ms"):
                            if np.isfinite(rec[k]):
                                writer.add_scalar(f"train/{k}", rec[k], done)
                    if bar is not None:
                        bar.set_postfix(loss=f"{rec['loss']:.4f}", sps=f"{rec['samples_per_s']:.1f}")
                    elif is_main:  # a log file (no progress bar) still shows the run advancing
                        log.info("step %d/%d loss %.5f grad_norm %.3f lr %.2e %.1f samples/s (a step: host %.1f ms, "
                                 "dispatch %.1f ms, wait %.1f ms)", done, config.num_steps, rec["loss"],
                                 rec["grad_norm"], rec["lr"], rec["samples_per_s"], rec["host_ms"], rec["dispatch_ms"],
                                 rec["wait_ms"])
                    t_log, n_log = time.perf_counter(), 0
                    split = dict.fromkeys(split, 0.0)
                if bar is not None:
                    bar.update(1)
                # SIGTERM / Ctrl-C (or the hosts' agreed preemption step): keep this step, then return.
                # Saved before validating: a kill during validation (whose first call compiles for a minute on a
                # GPU) then loses no step; a stopping run skips validation.
                stopping = stop.requested or ckpt.reached_preemption(done)
                if stopping or done % config.checkpoint_every == 0 or done == end:
                    _check_finite(*pending)
                    ckpt.save(done, state, sampler.state(done))
                val_now = val_every > 0 and (done % val_every == 0 or done == end)
                if validators and val_now and not stopping:
                    _check_finite(*pending)
                    rec, t_val = {"step": done}, time.perf_counter()
                    for prefix, validator in validators.items():
                        m = validator(state["ema_params"], norm)
                        # Held-out metrics keep their plain names; the others are 'fit_<metric>', 'start_<metric>'.
                        rec.update(m if prefix == "val" else {f"{prefix}_{k}": v for k, v in m.items()})
                        if writer is not None:
                            for k in validate.METRICS:
                                if np.isfinite(m[k]):  # NaN: no entry counted (e.g. no closed chunk)
                                    writer.add_scalar(f"{prefix}/{k}", m[k], done)
                    val_history.append(rec)
                    timings["validation"].append(time.perf_counter() - t_val)
                    t_log += timings["validation"][-1]  # validation time is not training throughput
                    log.info("step %d validation (%.1f s) %s", done, timings["validation"][-1],
                             {k: round(v, 5) for k, v in rec.items()})
                if stopping:
                    stopped_at = done
                    log.warning("stop requested (signal %s): checkpoint at step %d, rerun to resume", stop.signum,
                                done)
                    break
        if pending is not None:
            _check_finite(*pending)
    finally:
        ckpt.close()  # waits for the async save in flight
        if writer is not None:
            writer.close()
        if bar is not None:
            bar.close()
    return {"state": state, "history": history, "val_history": val_history, "norm_stats": norm_stats,
            "config": config, "stopped_at": stopped_at, "timings": timings}

