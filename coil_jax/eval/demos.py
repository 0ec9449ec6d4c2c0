"""Demonstrations of an evaluation task: the scripted oracle's successful rollouts in the dataset schema.

The paper trains only on random primitives (coil_jax.data.collect); these demos are a diagnostic beside it.
A policy trained on the oracle's own rollouts of a task and evaluated closed loop on *other* scenes of that
task tells whether the closed-loop pipeline (observations, tracker, chunked execution, controller) lets a
policy that has learned the task succeed: if it cannot, a zero for the random-primitive policy says nothing
about the method. The demos use the task's held-out assets, so they are not for the paper's comparisons.

Scenes: `tasks.sample_task_scenes` with the batch seed `DEMO_SEED_BASE + 1000 * seed + shard`, far from the
evaluation's batch seeds (`1000 * seed + i`, rollout.oracle_batches), so demos and evaluation never share a
scene. Keypoints: the task's M = tasks.NUM_KEYPOINTS dense keypoints. Frames, actions and conventions are
the collector's (coil_jax.data.collect); `primitive` is 1 (tool use) for sweeping, else 0.

    python -m experiments.collect_demos --config=experiments/configs/demos_default.py --config.tasks=pick_place
    python -m experiments.collect_demos --config=experiments/configs/demos_default.py \
        --config.tasks=pick_place,place_beside --config.out_dir=data/demos_two   # shards alternate tasks
"""
from __future__ import annotations

import time

import ml_collections
import numpy as np

from coil_jax.data import dataset as ds
from coil_jax.spec.spec import POINT_CLOUD_CROP

DEMO_SEED_BASE = 1 << 30
PRIMITIVE_NAMES = ("random_6dof", "tool_use")  # the dataset's `primitive` ids (coil_jax.data.summary)


def default_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.tasks = ("pick_place",)   # coil_jax.eval.tasks.TASKS; shard i holds tasks[i % len(tasks)]
    c.out_dir = "data/demos_pick_place"
    c.seed = 0
    c.num_envs = 8              # attempted episodes per shard
    c.num_shards = 2
    c.points_every = 1          # ray-cast every k-th frame, held in between (the collector's convention)
    # observation settings (coil_jax.data.dataset.OBSERVATION_KEYS): the collector's defaults
    c.num_points = 1024
    c.camera_width, c.camera_height = 64, 36
    c.crop_low = POINT_CLOUD_CROP.lo
    c.crop_high = POINT_CLOUD_CROP.hi
    c.point_roi = True
    c.roi_cells = ()
    c.roi_rays = 0
    c.visibility_tol = 0.01
    c.sim = ml_collections.ConfigDict({"ctrl_dt": 0.05, "settle_time": 0.6})
    return c


def shard_seed(seed: int, shard: int) -> int:
    """The scene batch seed of demo shard `shard` (see the module docstring)."""
    return DEMO_SEED_BASE + 1000 * int(seed) + int(shard)


def task_list(cfg) -> tuple[str, ...]:
    """cfg.tasks as a tuple of names; names are split at commas (`--config.tasks=pick_place,place_beside`
    arrives as the 1-tuple ('pick_place,place_beside',))."""
    t = (cfg.tasks,) if isinstance(cfg.tasks, str) else tuple(cfg.tasks)
    return tuple(x.strip() for item in t for x in str(item).split(",") if x.strip())


def _check(cfg) -> None:
    from coil_jax.eval import tasks as tasks_lib

    tasks = task_list(cfg)
    if not tasks:
        raise ValueError(f"demos config: tasks: expected one or more of {tasks_lib.TASKS}, got ()")
    for t in tasks:
        if t not in tasks_lib.TASKS:
            raise ValueError(f"demos config: tasks: expected names from {tasks_lib.TASKS}, got {t!r}")
    for name in ("num_envs", "num_shards", "points_every", "num_points"):
        if int(cfg[name]) < 1:
            raise ValueError(f"demos config: {name}: expected an integer >= 1, got {cfg[name]}")


class DemoCollector:
    """One Evaluator (env, cameras, compiled oracle) per task of cfg.tasks; `make_shard(i)` -> dataset arrays.
    Episodes shorter than the longest task's are padded with their last frame (`length` says how many are
    valid)."""

    def __init__(self, cfg: ml_collections.ConfigDict):
        from coil_jax.eval import rollout

        _check(cfg)
        self.cfg = cfg
        self.tasks = task_list(cfg)
        ec = rollout.eval_config({k: cfg[k] for k in ds.OBSERVATION_KEYS}, ctrl_dt=float(cfg.sim.ctrl_dt),
                                 settle_time=float(cfg.sim.settle_time))
        self.evs = {t: rollout.Evaluator(t, ec) for t in dict.fromkeys(self.tasks)}
        self.T = max(ev.length for ev in self.evs.values())

    def metadata(self) -> dict:
        from coil_jax.data import collect as collect_lib
        from coil_jax.eval import tasks as tasks_lib
        from franka_scene import scene as scene_lib

        ev = next(iter(self.evs.values()))  # the tasks share the scene template and the cameras
        scene = collect_lib.env_scene_metadata(ev.env)
        dims = {"T": self.T, "N": int(self.cfg.num_points), "M": tasks_lib.NUM_KEYPOINTS, "C": len(ev.cams),
                "S": scene_lib.N_SLOT, **ds.scene_dims(scene)}
        return ds.make_metadata(dims, cameras=collect_lib.camera_metadata(ev.cams), config=self.cfg.to_dict(),
                                seed=self.cfg.seed, extra={
            **collect_lib.asset_metadata(), "ctrl_dt": float(self.cfg.sim.ctrl_dt),
            "points_every": int(self.cfg.points_every), "primitives": list(PRIMITIVE_NAMES),
            "episode_length": {t: e.length for t, e in self.evs.items()},
            "demos": {"tasks": list(self.tasks), "source": "scripted oracle", "shard_task": "tasks[shard % len(tasks)]"},
            "units": {"length": "m", "angle": "rad", "time": "control steps of ctrl_dt s"}, "scene": scene})

    def make_shard(self, shard: int) -> tuple[dict, dict]:
        """(arrays of the oracle's successful episodes in the dataset schema, info with the counts)."""
        ev = self.evs[self.tasks[shard % len(self.tasks)]]
        td = ev.task
        prim = int(td.goal == "sweep")  # the dataset's primitive id: sweeping is tool use
        t0 = time.perf_counter()
        batch = ev.make_batch(shard_seed(self.cfg.seed, shard), int(self.cfg.num_envs))
        rec = ev.run_oracle(batch, observe=True, points_every=int(self.cfg.points_every))
        keep = np.nonzero(rec["success"])[0]
        n = len(keep)

        def frames(x):  # [E, T_task, ...] -> the kept episodes, padded to T with their last frame
            x = np.asarray(x)[keep]
            return np.pad(x, [(0, 0), (0, self.T - x.shape[1])] + [(0, 0)] * (x.ndim - 2), mode="edge")

        qpos = frames(rec["qpos"]).astype(np.float32)
        params = batch.params
        arrays = {
            "length": np.full(n, ev.length, np.int32),
            "points": frames(rec["points"]).astype(np.float16),
            "points_mask": frames(rec["points_mask"]).astype(bool),
            "keypoints": frames(rec["keypoints"]).astype(np.float32),
            "visibility": frames(rec["visibility"]).astype(bool),
            "keypoint_slot": rec["kp_slot"][keep].astype(np.int32),
            "joint_pos": qpos[..., :7],
            "gripper": (qpos[..., 7] + qpos[..., 8])[..., None],
            "tcp_pose": frames(rec["tcp_pose"]).astype(np.float32),
            "actions": frames(rec["actions"]).astype(np.float32),
            "primitive": np.full(n, prim, np.int32),
            "asset_kind": np.asarray(params.asset_kind, np.int32)[keep],
            "seed": np.asarray(params.seed, np.int64)[keep],
            "target_slot": np.full(n, td.obj, np.int32),
            "tool_slot": np.full(n, td.tool, np.int32),
            "qpos": qpos,
            **{ds.SCENE_PREFIX + k: np.asarray(batch.scene.fields[k], np.float32)[keep] for k in ds.SCENE_ROW_FIELDS},
        }
        name = PRIMITIVE_NAMES[prim]
        info = {"task": td.name, "attempts": {name: int(batch.num_envs)}, "success": {name: n},
                "time_s": time.perf_counter() - t0,
                "failures": {k: int(np.sum(~np.asarray(v, bool))) for k, v in rec["parts"].items()
                             if np.asarray(v).dtype == bool and k != "nan"}}
        return arrays, info


def collect_demos(cfg: ml_collections.ConfigDict, progress: bool = True) -> ds.ShardWriter:
    """Resumable (rerun the same command): shards already written are skipped."""
    from tqdm import tqdm

    dc = DemoCollector(cfg)
    bar = tqdm(total=int(cfg.num_shards) * int(cfg.num_envs), unit="ep", disable=not progress,
               desc=f"demos {'+'.join(dc.tasks)} (attempts)", smoothing=0.0)
    kept = [0, 0]

    def on_start(todo):  # a resumed run counts only the shards it still has to make
        bar.reset(total=len(todo) * int(cfg.num_envs))

    def on_shard(_, info):
        kept[0] += sum(info["success"].values())
        kept[1] += sum(info["attempts"].values())
        bar.update(sum(info["attempts"].values()))
        bar.set_postfix(kept=f"{kept[0]}/{kept[1]} ({100 * kept[0] / max(kept[1], 1):.0f}%)")

    writer = ds.write_shards(cfg.out_dir, dc.metadata(), int(cfg.num_shards), dc.make_shard, on_shard, on_start)
    bar.close()
    return writer
