"""Checkpoints: orbax CheckpointManager (async, keep-last-N) + JSON sidecars.

Layout of `checkpoint_dir`::

    config.json        the full training config (model config under "model")
    norm_stats.json    action / proprio mean and std (coil_jax.train.normalize)
    split.json         the held-out validation episodes (coil_jax.train.validate)
    <step>/state/      orbax PyTree: step, params, ema_params, opt_state, rng
    <step>/sampler/    JSON: the sampler position ({"seed", "next_step", ...})

A step directory appears only once orbax has finished (and renamed) it, so a killed run leaves either a
complete checkpoint or none. The sidecars are written atomically before the first checkpoint.
"""
from __future__ import annotations

import json
import os

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp

from coil_jax.train import normalize

CONFIG_FILE = "config.json"
NORM_FILE = "norm_stats.json"
SPLIT_FILE = "split.json"  # the held-out episodes (coil_jax/train/validate.py)


class Checkpointer:
    """Thin wrapper over `ocp.CheckpointManager` with the items 'state' (PyTree) and 'sampler' (JSON)."""

    def __init__(self, directory: str, max_to_keep: int = 3, async_save: bool = True):
        self.directory = os.path.abspath(directory)
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                               enable_async_checkpointing=async_save)
        self.manager = ocp.CheckpointManager(self.directory, options=options, item_names=("state", "sampler"))

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def save(self, step: int, state: dict, sampler_state: dict) -> None:
        """Starts an (async) save of `state` (a dict pytree of arrays); returns before it is on disk."""
        self.manager.save(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardSave(state), sampler=ocp.args.JsonSave(sampler_state)), force=True)

    def restore(self, step: int, abstract_state) -> tuple[dict, dict]:
        """abstract_state: pytree of jax.ShapeDtypeStruct (with shardings) like the saved state."""
        out = self.manager.restore(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract_state), sampler=ocp.args.JsonRestore()))
        return out["state"], dict(out["sampler"])

    def reached_preemption(self, step: int) -> bool:
        """True at the step on which all processes agreed to stop after a SIGTERM (multi-host runs with
        JAX's preemption sync manager; always False on one process, see coil_jax.train.preemption)."""
        return bool(self.manager.reached_preemption(int(step)))

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def _atomic_write(path: str, text: str) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def write_sidecars(directory: str, config: ml_collections.ConfigDict, norm_stats: dict) -> None:
    """config.json + norm_stats.json (process 0 only in multi-host runs)."""
    os.makedirs(directory, exist_ok=True)
    _atomic_write(os.path.join(directory, CONFIG_FILE), config.to_json_best_effort(indent=1, sort_keys=True))
    normalize.save_norm_stats(os.path.join(directory, NORM_FILE), norm_stats)


def check_or_write_split(directory: str, num_episodes: int, val_episodes, resuming: bool) -> None:
    """Records the held-out episodes in split.json; on resume, refuses a dataset whose split differs
    (episodes added or removed since the run started would silently move frames between the splits)."""
    path = os.path.join(directory, SPLIT_FILE)
    rec = {"num_episodes": int(num_episodes), "val_episodes": [int(i) for i in val_episodes]}
    if resuming and os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
        if old != rec:
            raise ValueError(f"{path}: the run started with {old['num_episodes']} episodes, "
                             f"{len(old['val_episodes'])} held out; the dataset now gives "
                             f"{num_episodes} episodes, {len(rec['val_episodes'])} held out. Use a new workdir "
                             "or the original dataset.")
        return
    os.makedirs(directory, exist_ok=True)
    _atomic_write(path, json.dumps(rec))


def _tuplify(d):
    """JSON lists -> tuples (ml_collections / flax module attributes want hashable sequences)."""
    if isinstance(d, dict):
        return {k: _tuplify(v) for k, v in d.items()}
    if isinstance(d, list):
        return tuple(_tuplify(v) for v in d)
    return d


def load_config(directory: str) -> ml_collections.ConfigDict:
    with open(os.path.join(directory, CONFIG_FILE)) as f:
        return ml_collections.ConfigDict(_tuplify(json.load(f)))


def load_norm_stats(directory: str) -> dict:
    return normalize.load_norm_stats(os.path.join(directory, NORM_FILE))


def load_inference_bundle(checkpoint_dir: str, step: int | None = None):
    """-> (ema_params, config, norm_stats) of the latest (or the given) checkpoint in `checkpoint_dir`.

    ema_params: the EMA flax variables ({"params": ...}) as numpy arrays (no device placement, so a
      checkpoint trained on 8 GPUs loads on a laptop CPU); config: the training ConfigDict (the model
      config is `config.model`); norm_stats: dict of float32 numpy arrays 'action_mean', 'action_std',
      'proprio_mean', 'proprio_std'.
    Only the EMA subtree is read from disk.
    """
    directory = os.path.abspath(checkpoint_dir)
    mngr = ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(read_only=True),
                                 item_handlers={"state": ocp.PyTreeCheckpointHandler(),
                                                "sampler": ocp.JsonCheckpointHandler()})
    try:
        step = mngr.latest_step() if step is None else int(step)
        if step is None:
            raise FileNotFoundError(f"{directory}: no checkpoint")
        meta = mngr.item_metadata(step)["state"]
        ema_meta = meta["ema_params"]
        item = jax.tree.map(lambda m: np.zeros(m.shape, m.dtype), ema_meta)
        restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), ema_meta)
        out = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.PyTreeRestore(
            item={"ema_params": item}, restore_args={"ema_params": restore_args}, partial_restore=True)))
        ema_params = out["state"]["ema_params"]
    finally:
        mngr.close()
    return ema_params, load_config(directory), load_norm_stats(directory)
