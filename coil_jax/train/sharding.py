"""Data parallelism: one 1-D mesh over every device of every host.

Parameters, optimiser state and EMA are replicated (`NamedSharding(mesh, P())`); every batch array is
split on its leading axis over the mesh axis 'data'. The train step is a plain `jax.jit` with these
in/out shardings: XLA inserts the gradient all-reduce (this replaces `pmap` + `lax.pmean`).

Multi-host use (GPU clusters; copy into the README)::

    # On every host, the same command; JAX discovers the cluster from SLURM / the TPU or GKE
    # environment, or from the explicit coordinator flags:
    python -m experiments.train --config=experiments/configs/train_gpu.py \
        --config.distributed=True \
        [--config.coordinator_address=host0:1234 --config.num_processes=4 --config.process_id=$RANK]

    * `jax.distributed.initialize()` runs first (before any other JAX call) when `config.distributed`.
    * Every host loads the dataset (or its own copy of it) and samples its own
      `per_device_batch_size * jax.local_device_count()` examples per step, seeded by
      (seed, step, process_index), so hosts never draw the same batch and the run is reproducible.
    * Global batch = `per_device_batch_size * jax.device_count()`; the learning rate is not rescaled.
    * Only process 0 writes TensorBoard events and the JSON sidecars; orbax checkpoints are written
      collectively (every host must see the same checkpoint directory, e.g. a shared filesystem or GCS).
"""
from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXIS = "data"


def maybe_initialize_distributed(config) -> None:
    """`jax.distributed.initialize` for multi-host runs; call before anything touches a JAX backend."""
    if not config.get("distributed", False):
        return
    kw = {}
    if config.get("coordinator_address"):
        kw = dict(coordinator_address=config.coordinator_address, num_processes=config.num_processes,
                  process_id=config.process_id)
    jax.distributed.initialize(**kw)


def make_mesh(devices=None) -> Mesh:
    """1-D mesh over `devices` (default: every device of every process), axis 'data'."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def data_sharded(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(DATA_AXIS))


def replicate(tree, mesh: Mesh):
    """Host values that are identical on every process -> replicated global arrays."""
    sharding = replicated(mesh)

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree.map(put, tree)


def shard_batch(batch, mesh: Mesh):
    """This process's slice of the batch (numpy, leading axis B_local) -> global arrays sharded on 'data'.

    The global batch is the concatenation of the hosts' slices in process order.
    """
    sharding = data_sharded(mesh)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), batch)


def local_batch_size(per_device_batch_size: int) -> int:
    return int(per_device_batch_size) * jax.local_device_count()


def global_batch_size(per_device_batch_size: int) -> int:
    return int(per_device_batch_size) * jax.device_count()
