"""Batched closed-loop rollouts in MJX: the scripted oracle (to make specs) and a policy (to evaluate it).

    ev = Evaluator("sweeping")
    batch = ev.make_batch(seed=0, num_envs=8)                 # scenes (held-out assets), settled state
    oracle = ev.run_oracle(batch)                             # dense keypoint tracks + oracle success
    specs = eval_specs.make_specs(oracle["keypoints"], oracle["length"], oracle["kp_slot"], "sparse")
    result = ev.run_policy(batch, policy_fn, specs, key)      # success, tracking error, records

One episode batch is one compiled program: `lax.scan` over control steps, every per-env function vmapped.
Policy rollouts scan over chunks of `n_exec` control steps: at the start of a chunk the point cloud is
ray-cast, the policy is queried once for the whole batch (`policy_fn(Observation, SpecBatch, keys)` ->
actions [E, Ta, 10], e.g. a `coil_jax.load_policy` object; proprio RAW), and its first n_exec actions are
executed through the DLS IK controller (`coil_jax.control`); the simulated tracker (`coil_jax.eval.tracker`)
runs every control step. The reported tracking error uses the *ground-truth* keypoint trajectories.
"""
from __future__ import annotations

import collections
import dataclasses
import json
import time
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from coil_jax._platform import fresh_trace_caches
from coil_jax.data import labels as labels_lib
from coil_jax.data import pointcloud
from coil_jax.data import trajectory as tr
from coil_jax.eval import metrics, oracle as oracle_lib, tasks as tasks_lib, tracker as tracker_lib
from coil_jax.eval import specs as specs_lib
from coil_jax.policy.config import check_spec_size
from coil_jax.spec.spec import POINT_CLOUD_CROP


@dataclasses.dataclass
class EvalConfig:
    """camera size (16:9; the collector's default), point cloud size and crop, chunking, tracker noise."""

    camera_width: int = 64
    camera_height: int = 36
    num_points: int = 1024
    crop_low: tuple = POINT_CLOUD_CROP.lo
    crop_high: tuple = POINT_CLOUD_CROP.hi
    point_roi: bool = True  # as the collector's config.point_roi (coil_jax.data.pointcloud)
    roi_cells: tuple = ()  # as the collector's config.roi_cells / roi_rays: () and 0 = the defaults
    roi_rays: int = 0
    n_exec: int = 8
    visibility_tol: float = 0.01
    tracker: tracker_lib.TrackerConfig = tracker_lib.TrackerConfig()
    ctrl_dt: float = 0.05
    settle_time: float = 0.6
    ctrl_interp: str = "linear"  # targets across a control step's substeps (coil_jax.sim config.ctrl_interp)
    episode_length: int | None = None  # None: the task's default (TaskDef.length)
    impl: str = "jax"  # physics backend (coil_jax.sim config.impl): "jax" or "warp" (MuJoCo Warp)


def eval_config(observation=None, **overrides) -> EvalConfig:
    """EvalConfig with the observation settings a policy was trained with.

    observation: a mapping with any of coil_jax.data.dataset.OBSERVATION_KEYS, 'ctrl_dt' and 'ctrl_interp'
    (the trainer stores the dataset's as `config.observation` in the checkpoint's config.json;
    `dataset.observation_settings` reads them from a dataset; a 'ctrl_dt' without 'ctrl_interp' was recorded
    before the option and means "hold"), or None for the defaults. overrides: further EvalConfig fields.
    """
    fields = {f.name for f in dataclasses.fields(EvalConfig)}
    observation = dict(observation or {})
    if "ctrl_dt" in observation and "ctrl_interp" not in observation:
        # recorded from collected data before ctrl_interp existed: that data held each step's targets
        from coil_jax.sim.config import LEGACY_CTRL_INTERP

        observation["ctrl_interp"] = LEGACY_CTRL_INTERP
    kw = {k: (tuple(v) if isinstance(v, (list, tuple)) else v) for k, v in observation.items()
          if k in fields}
    kw.update(overrides)
    return EvalConfig(**kw)


def dataset_eval_config(data_dir: str | None, **overrides) -> EvalConfig:
    """eval_config from a dataset's metadata (the data the evaluated policies train on); the defaults when
    data_dir is empty or holds no dataset."""
    import os

    from coil_jax.data.dataset import METADATA_FILE, load_metadata, observation_settings

    if not data_dir or not os.path.exists(os.path.join(data_dir, METADATA_FILE)):
        return eval_config(None, **overrides)
    return eval_config(observation_settings(load_metadata(data_dir)), **overrides)


def policy_eval_config(policy, **overrides) -> EvalConfig:
    """eval_config from a loaded policy's training config (`config.observation`; defaults when absent, e.g.
    an untrained policy or a checkpoint written before the trainer recorded it)."""
    cfg = getattr(policy, "config", None)
    obs = cfg.get("observation") if cfg is not None and hasattr(cfg, "get") else None
    return eval_config(obs.to_dict() if hasattr(obs, "to_dict") else obs, **overrides)


@dataclasses.dataclass
class Batch:
    """A batch of task episodes: scene params (numpy), task info, device scene, settled state, labels."""

    params: object
    info: dict
    scene: object
    state: object
    lab: dict
    seed: int

    @property
    def num_envs(self) -> int:
        return int(self.state.nan.shape[0])


class Evaluator:
    """Env + controller + cameras for one task; compiled rollouts are cached per shape.

    max_policy_programs: how many policies' compiled closed-loop rollouts are kept (least recently used
    dropped first). On a CPU each holds ~4,000 memory maps (XLA:CPU maps three per kernel; measured in the
    test suite), against Linux's cap of 65,530 a process (vm.max_map_count): an ablation or a comparison
    visits its policies one after another, so keeping every one would crash a long run with "Cannot
    allocate memory"."""

    def __init__(self, task: str, config: EvalConfig = EvalConfig(), max_policy_programs: int = 2):
        if max_policy_programs < 1:
            raise ValueError(f"max_policy_programs: expected >= 1, got {max_policy_programs}")
        from coil_jax import sim
        from franka_scene import cameras as cam_lib
        from franka_scene import robot as robot_lib

        self.task = tasks_lib.get_task(task)
        tracker_lib.check_config(config.tracker)
        self.config = config
        env_cfg = sim.default_config()
        env_cfg.ctrl_dt = config.ctrl_dt
        env_cfg.settle_time = config.settle_time
        env_cfg.ctrl_interp = config.ctrl_interp
        env_cfg.scene_config.camera_width = config.camera_width
        env_cfg.scene_config.camera_height = config.camera_height
        env_cfg.impl = config.impl
        self.env = sim.Env(env_cfg)
        mj = self.env.mj_model
        from coil_jax.data import collect as collect_lib

        self.collect_config = collect_lib.default_config()
        self._ctrl_fn = collect_lib._make_controller(self.env, self.collect_config)  # (data, action) -> ctrl
        self.cams = cam_lib.make_cameras(config.camera_width, config.camera_height)
        self.K = jnp.asarray(np.stack([c.K for c in self.cams]), jnp.float32)
        self.T_base_cam = jnp.asarray(np.stack([c.T_base_cam for c in self.cams]), jnp.float32)
        # every pixel of the image: the simulated real camera of coil_jax.deploy.sim_robot
        self.dirs = jnp.asarray(pointcloud.pixel_dirs(self.cams[0].K, config.camera_width, config.camera_height))
        self.tcp_site = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, robot_lib.TCP_SITE)
        self.base_body = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, "fr3_link0")
        self.rig = pointcloud.make_rig(mj, self.cams, crop_low=config.crop_low, crop_high=config.crop_high,
                                       num_points=config.num_points, base_body=self.base_body,
                                       roi=config.point_roi,
                                       **pointcloud.roi_options(config.roi_cells, config.roi_rays))
        self.slot_body = jnp.asarray(self.env.layout.slot_body_ids, jnp.int32)
        self.length = int(config.episode_length or self.task.length)
        self._oracle = _FirstTraceFresh(jax.jit(self._oracle_impl, static_argnames=("observe", "points_every")))
        self.max_policy_programs = int(max_policy_programs)
        self._policy_cache: collections.OrderedDict = collections.OrderedDict()

    # ------------------------------------------------------------------ host
    def make_batch(self, seed: int, num_envs: int) -> Batch:
        params, info = tasks_lib.sample_task_scenes(self.task.name, self.env.mj_model, num_envs, seed,
                                                    self.env.scene_config)
        scene = self.env.scene_from_params(params)
        state = self.env.reset(jax.random.split(jax.random.key(seed), num_envs), scene)
        lab = tasks_lib.labels_from_params(params)
        info = {k: jnp.asarray(v) for k, v in info.items()}
        return Batch(params=params, info=info, scene=scene, state=state, lab=lab, seed=int(seed))

    # ------------------------------------------------------------------ per-env observation helpers
    def _poses(self, d):
        bpos, brot = d.xpos[self.base_body], d.xmat[self.base_body]
        slot_pos = (d.xpos[self.slot_body] - bpos) @ brot
        slot_rot = jnp.einsum("ji,sjk->sik", brot, d.xmat[self.slot_body])
        tcp_pos = brot.T @ (d.site_xpos[self.tcp_site] - bpos)
        tcp_rot = brot.T @ d.site_xmat[self.tcp_site]
        return slot_pos, slot_rot, tcp_pos, tcp_rot

    def _keypoints(self, d, kp_slot, kp_local):
        bpos, brot = d.xpos[self.base_body], d.xmat[self.base_body]
        return labels_lib.track(d.xpos, d.xmat, self.slot_body, kp_slot, kp_local, bpos, brot)

    def _proprio(self, d, tcp_pos, tcp_rot):
        q = d.qpos
        return jnp.concatenate([q[:7], _opening(d)[None], tcp_pos, tcp_rot[:, 0], tcp_rot[:, 1]])

    def _visibility(self, st, kp):
        """One env: kp [M, 3] -> [M, C] bool, per camera inside the image and not occluded."""
        cfg = self.config
        return labels_lib.visibility(self.env.model_for(st.scene), st.data, kp, K=self.K, T_base_cam=self.T_base_cam,
                                     width=cfg.camera_width, height=cfg.camera_height, base_body=self.base_body,
                                     tol=cfg.visibility_tol)

    def _closing_axis(self, state):
        """Batched: -> [E, 3] the TCP's closing axis (y, base frame) now."""
        return jax.vmap(lambda st: self._poses(st.data)[3][:, 1])(state)

    def _point_cloud(self, state, key):
        """Batched: -> points [E, N, 3], mask [E, N] (the policy's fused, cropped cloud)."""
        def one(st, k):
            return pointcloud.point_cloud(self.env.model_for(st.scene), st.data, k, self.rig)

        return jax.vmap(one)(state, jax.random.split(key, state.nan.shape[0]))

    def _control(self, state, action):
        """Batched: action [E, 10] (base frame) -> next state, through the collector's DLS IK controller
        (the same action -> ctrl map the training data was generated with)."""
        def one(st, a):
            return self.env.step_one(st, self._ctrl_fn(st.data, a))

        return jax.vmap(one)(state, action)

    # ------------------------------------------------------------------ oracle
    def _oracle_impl(self, state, lab, info, key, observe=False, points_every=1):
        """observe: also record what the policy observes (the TCP pose, per-camera visibility of the dense
        keypoints, the point cloud every `points_every`-th frame, held in between), for demonstrations
        (eval.demos)."""
        td = self.task
        E = state.nan.shape[0]
        k_obs = jax.random.fold_in(key, 1)  # the plans keep `key` (same oracle as without observe)

        def init_one(st, lb, inf, k):
            slot_pos, slot_rot, tcp_pos, tcp_rot = self._poses(st.data)
            plan = oracle_lib.initial_plan(td, k, tcp_pos, tr.mat_to_quat(tcp_rot), slot_pos, slot_rot, lb,
                                           inf["goal"])
            return plan, slot_pos

        plan, start = jax.vmap(init_one)(state, lab, info, jax.random.split(key, E))
        mon = jax.vmap(tasks_lib.init_monitor)(self._closing_axis(state))
        # The scan casts at t = 0; the carry only needs the cloud's shape before that.
        cloud = (jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype),
                                        jax.eval_shape(self._point_cloud, state, k_obs)) if observe else None)

        def body(carry, t):
            state, plan, mon, cloud = carry

            def one(st, pl, mn, lb, inf, s0):
                slot_pos, slot_rot, tcp_pos, tcp_rot = self._poses(st.data)
                kp = self._keypoints(st.data, inf["kp_slot"], inf["kp_local"])
                tcp_quat = tr.mat_to_quat(tcp_rot)
                act, pl = oracle_lib.oracle_action(td, pl, t, tcp_pos, tcp_quat, slot_pos, slot_rot, lb)
                mn = tasks_lib.update_monitor(td, mn, slot_pos, slot_rot, s0, lb, tcp_pos, tcp_rot, _opening(st.data),
                                              act[9], inf["goal"])
                obs = {}
                if observe:  # joint positions and the opening are qpos's (recorded either way)
                    obs = {"tcp_pose": jnp.concatenate([tcp_pos, tcp_quat]), "visibility": self._visibility(st, kp)}
                return act, pl, mn, kp, tcp_pos, obs

            act, plan, mon, kp, tcp, obs = jax.vmap(one)(state, plan, mon, lab, info, start)
            if observe:
                cloud = jax.lax.cond(t % points_every == 0,
                                     lambda: self._point_cloud(state, jax.random.fold_in(k_obs, t + 1)), lambda: cloud)
                obs.update(points=cloud[0].astype(jnp.float16), points_mask=cloud[1])
            state = self._control(state, act)
            return (state, plan, mon, cloud), {"keypoints": kp, "tcp": tcp, "actions": act, "qpos": state.data.qpos,
                                               **obs}

        (state, plan, mon, _), rec = jax.lax.scan(body, (state, plan, mon, cloud), jnp.arange(self.length))
        rec = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), rec)
        ok, parts = self._success(state, mon, lab, info, start)
        return rec, ok, parts, plan["grasp_ok"]

    def _success(self, state, mon, lab, info, start):
        td = self.task

        def one(st, mn, lb, inf, s0):
            slot_pos, slot_rot, _, _ = self._poses(st.data)
            return tasks_lib.success(td, slot_pos, slot_rot, s0, mn, lb, inf["goal"], st.nan)

        return jax.vmap(one)(state, mon, lab, info, start)

    def run_oracle(self, batch: Batch, key=None, observe: bool = False, points_every: int = 1) -> dict:
        """Oracle rollout. Returns numpy: keypoints [E, T, M, 3] (ground truth), tcp
        [E, T, 3], actions [E, T, 10], qpos [E, T, nq] (the state at frame t, before its action, like
        keypoints) and qpos_end [E, nq] (after the last action), gripper [E, T] (the opening at frame t, m),
        length [E], kp_slot [E, M], success [E], parts. With observe, also what the policy sees at frame t:
        tcp_pose [E, T, 7] (pos + wxyz), visibility [E, T, M, C], points [E, T, N, 3] float16 and points_mask
        [E, T, N] (cast every `points_every`-th frame, held in between: the collector's convention)."""
        key = jax.random.key(batch.seed + 1) if key is None else key
        t0 = time.perf_counter()
        rec, ok, parts, grasp_ok = self._oracle(batch.state, batch.lab, batch.info, key, observe=observe,
                                                points_every=int(points_every))
        out = _align_qpos(jax.tree_util.tree_map(np.asarray, rec), batch)
        out["gripper"] = out["qpos"][..., 7] + out["qpos"][..., 8]  # finger joints: the opening (proprio[7])
        out["success"] = np.asarray(ok)
        out["parts"] = {k: np.asarray(v) for k, v in parts.items()}
        out["grasp_ok"] = np.asarray(grasp_ok)
        out["length"] = np.full(batch.num_envs, self.length, np.int32)
        out["kp_slot"] = np.asarray(batch.info["kp_slot"])
        out["time_s"] = time.perf_counter() - t0
        return out

    # ------------------------------------------------------------------ policy
    def spec_indices(self, specs, dense_keypoints0) -> np.ndarray:
        """Which dense keypoint each spec keypoint is: [E, K_BUCKET] int32 (0 for padding).

        Spec keypoints are a subset of the oracle's dense keypoints and their start targets are copied
        exactly, so the nearest dense start position identifies them."""
        E = len(specs)
        idx = np.zeros((E, specs_lib.K_BUCKET), np.int32)
        for e, s in enumerate(specs):
            d = np.linalg.norm(s.targets[0][:, None] - np.asarray(dense_keypoints0[e], np.float64)[None], axis=-1)
            idx[e, :s.num_keypoints] = np.argmin(d, axis=1)
        return idx

    def _policy_impl(self, state, lab, info, spec, cond, extra, kp_idx, key, policy_fn):
        td = self.task
        cfg = self.config
        E = state.nan.shape[0]
        kp_slot = jnp.take_along_axis(info["kp_slot"], kp_idx, 1)
        kp_local = jnp.take_along_axis(info["kp_local"], kp_idx[..., None], 1)

        def start_one(st):
            slot_pos, _, _, _ = self._poses(st.data)
            return slot_pos

        start = jax.vmap(start_one)(state)
        kp0 = jax.vmap(lambda st, s, l: self._keypoints(st.data, s, l))(state, kp_slot, kp_local)
        vis0 = jax.vmap(self._visibility)(state, kp0)
        trk = jax.vmap(tracker_lib.init)(spec.targets[:, 0], vis0)
        trk_pts = spec.targets[:, 0]
        cam_pos = self.T_base_cam[:, :3, 3]
        mon = jax.vmap(tasks_lib.init_monitor)(self._closing_axis(state))
        n_chunks = -(-self.length // cfg.n_exec)

        def chunk(carry, c):
            state, trk, trk_pts, mon = carry
            kc = jax.random.fold_in(key, c)

            def proprio_one(st):
                _, _, tcp_pos, tcp_rot = self._poses(st.data)
                return self._proprio(st.data, tcp_pos, tcp_rot)

            pts, mask = self._point_cloud(state, jax.random.fold_in(kc, 0))
            proprio = jax.vmap(proprio_one)(state)
            from coil_jax.policy.types import Observation
            obs = Observation(points=pts, points_mask=mask, keypoints=trk_pts, proprio=proprio)
            keys = jax.random.split(jax.random.fold_in(kc, 1), E)
            # Scripted baselines and replay policies may need the control step; learned policies do not.
            if getattr(policy_fn, "takes_step", False):
                actions = policy_fn(obs, cond, keys, c * cfg.n_exec, extra)
            else:
                actions = policy_fn(obs, cond, keys)

            def step(carry, i):
                state, trk, trk_pts, mon = carry
                kp = jax.vmap(lambda st, s, l: self._keypoints(st.data, s, l))(state, kp_slot, kp_local)
                vis = jax.vmap(self._visibility)(state, kp)
                trk, trk_pts, visible, cam = jax.vmap(
                    lambda ts, k, p, v: tracker_lib.step(ts, k, p, v, cam_pos, cfg.tracker))(
                    trk, jax.random.split(jax.random.fold_in(kc, 2 + i), E), kp, vis)
                act = actions[:, i]

                def mon_one(st, mn, lb, s0, a, g):
                    slot_pos, slot_rot, tcp_pos, tcp_rot = self._poses(st.data)
                    return tasks_lib.update_monitor(td, mn, slot_pos, slot_rot, s0, lb, tcp_pos, tcp_rot,
                                                    _opening(st.data), a[9], g), tcp_pos

                mon_new, tcp = jax.vmap(mon_one)(state, mon, lab, start, act, info["goal"])
                new = (self._control(state, act), trk, trk_pts, mon_new)
                if self.length % cfg.n_exec:  # the episode ends inside the last chunk: its steps past the
                    # episode leave everything as it was (their records are cut off below)
                    live = c * cfg.n_exec + i < self.length
                    new = jax.tree_util.tree_map(lambda n, o: jnp.where(live, n, o), new, carry)
                return new, {"keypoints": kp, "tracked": trk_pts, "visible": visible, "camera": cam, "tcp": tcp,
                             "actions": act, "qpos": new[0].data.qpos}

            (state, trk, trk_pts, mon), rec = jax.lax.scan(step, (state, trk, trk_pts, mon), jnp.arange(cfg.n_exec))
            # Success if the episode ended here: the policy never sees the episode's length and every key is
            # folded in per chunk, so a shorter episode is this one's prefix (one rollout, every length).
            return (state, trk, trk_pts, mon), (rec, self._success(state, mon, lab, info, start)[0])

        (state, trk, trk_pts, mon), (rec, ok_by_chunk) = jax.lax.scan(chunk, (state, trk, trk_pts, mon),
                                                                      jnp.arange(n_chunks))
        # [chunks, n_exec, E, ...] -> [E, length, ...]
        rec = jax.tree_util.tree_map(
            lambda x: jnp.moveaxis(x.reshape((-1,) + x.shape[2:])[:self.length], 0, 1), rec)
        ok, parts = self._success(state, mon, lab, info, start)
        te = metrics.tracking_error_batch(spec.targets, rec["keypoints"], spec.step_mask, spec.keypoint_mask,
                                          jnp.ones(rec["keypoints"].shape[:2], bool))
        progress = metrics.progress_batch(spec.targets, rec["keypoints"], spec.step_mask, spec.keypoint_mask)
        return rec, ok, parts, (te, *progress), ok_by_chunk.T

    def check_reusable(self, task: str, config: EvalConfig, name: str = "evaluator") -> None:
        """Refuse to serve a run that asks for another task or other settings (cameras, point count,
        tracker, episode length, ...): a caller's evaluator, passed in to reuse its compiled programs, would
        otherwise evaluate with settings the run did not ask for. name: how the error names it."""
        if self.task.name != task:
            raise ValueError(f"{name}: built for task {self.task.name!r}, not {task!r}")
        diff = [f"{f.name}={getattr(self.config, f.name)!r} (this run: {getattr(config, f.name)!r})"
                for f in dataclasses.fields(config) if getattr(self.config, f.name) != getattr(config, f.name)]
        if diff:
            raise ValueError(f"{name}: built with other settings than this run's: {'; '.join(diff)}")

    def _policy_program(self, pid, build: Callable) -> Callable:
        """The cached jitted rollout under key `pid` (built by `build()` if absent), most recent last."""
        if pid in self._policy_cache:
            self._policy_cache.move_to_end(pid)
        else:
            self._policy_cache[pid] = _FirstTraceFresh(build())
            while len(self._policy_cache) > self.max_policy_programs:
                self._policy_cache.popitem(last=False)  # its executables are freed with the jit object
        return self._policy_cache[pid]

    def _policy_call(self, batch: Batch, policy_fn: Callable, specs, key=None, policy_id=None, cond_specs=None,
                     extra=None):
        """(the cached jitted rollout, its arguments, the padded SpecBatch) of `run_policy`: the spec checks,
        padding and keypoint indices."""
        if len(specs) != batch.num_envs:
            raise ValueError(f"specs: expected {batch.num_envs} specs (one per env), got {len(specs)}")
        key = jax.random.key(batch.seed + 2) if key is None else key
        model_config = getattr(policy_fn, "model_config", None)
        if model_config is not None:  # inside the compiled rollout infer cannot see the valid sizes: check here
            given = specs if cond_specs is None else cond_specs
            check_spec_size(model_config, max(s.targets.shape[0] for s in given),
                            max(s.targets.shape[1] for s in given), "specs")
        spec_batch = specs_lib.batch_specs(specs)
        spec_batch = jax.tree_util.tree_map(jnp.asarray, spec_batch)
        cond_batch = spec_batch if cond_specs is None else jax.tree_util.tree_map(
            jnp.asarray, specs_lib.batch_specs(cond_specs))
        dense0 = np.asarray(jax.vmap(lambda st, s, l: self._keypoints(st.data, s, l))(
            batch.state, batch.info["kp_slot"], batch.info["kp_local"]))
        kp_idx = jnp.asarray(self.spec_indices(specs, dense0))
        if hasattr(policy_fn, "params") and hasattr(policy_fn, "infer"):
            # A LoadedPolicy: weights travel as a jit argument, so policies of one architecture share one
            # compiled rollout (make_infer returns one InferFn per model config).
            infer, params = policy_fn.infer, policy_fn.params
            program = self._policy_program(("infer", id(infer)), lambda: jax.jit(lambda prm, *a: self._policy_impl(
                *a, lambda o, s, k: infer(prm, o, s, k))))
            lead = (params,)
        else:
            pid = id(policy_fn) if policy_id is None else policy_id
            program = self._policy_program(pid, lambda: jax.jit(lambda *a: self._policy_impl(*a, policy_fn)))
            lead = ()
        args = lead + (batch.state, batch.lab, batch.info, spec_batch, cond_batch, extra, kp_idx, key)
        return program, args, spec_batch

    def compile_policy(self, batch: Batch, policy_fn: Callable, specs, key=None, policy_id=None, cond_specs=None,
                       extra=None) -> float:
        """Compile `run_policy`'s rollout for these inputs without running it (seconds taken). The compiled
        program is kept (a later run_policy of the same shapes and policy_id reuses it) and written to the
        persistent compilation cache, where another process's run_policy finds it: the program depends on the
        policy's architecture, not on its weights (`prepare_evaluation`)."""
        program, args, _ = self._policy_call(batch, policy_fn, specs, key, policy_id, cond_specs, extra)
        t0 = time.perf_counter()
        program.lower(*args).compile()
        return time.perf_counter() - t0

    def run_policy(self, batch: Batch, policy_fn: Callable, specs, key=None, policy_id=None, cond_specs=None,
                   extra=None) -> dict:
        """Closed-loop policy rollout on `batch` with one spec per env (coil_jax.spec.Spec list).

        policy_fn(obs, spec_batch, keys [E]) -> actions [E, Ta, 10] (traceable; Ta >= config.n_exec); with
        `policy_fn.takes_step = True` it is called as policy_fn(obs, spec_batch, keys, t, extra) with t the
        control step and `extra` the pytree given here (scripted baselines, replays).
        cond_specs: specs the policy is conditioned on instead of `specs` (a baseline's own task interface,
        e.g. an end-effector path); `specs` still define the tracked keypoints and the tracking error.
        policy_id: hashable key of the compiled program cache (default id(policy_fn)).
        Returns numpy: success [E], tracking_error [E] (m), progress / progress_hold [E] (metrics.progress),
        success_by_step [E, C] (the success check after each of the C chunks: success had the episode ended at
        control step success_steps [C] = n_exec, 2 n_exec, ..., length; the last is `success`), parts, and records
        keypoints / tracked [E, T, K, 3],
        visible [E, T, K], tcp [E, T, 3], actions [E, T, 10], qpos [E, T, nq] (the state at frame t, before
        its action, like keypoints; qpos_end [E, nq] after the last), spec_targets [E, H, K, 3] with
        spec_step_mask / spec_keypoint_mask, and scene_fields (the batch's per-env model rows, numpy
        [E, ...]): with the env's template they rebuild each episode's MuJoCo model (coil_jax.data.render)."""
        program, args, spec_batch = self._policy_call(batch, policy_fn, specs, key, policy_id, cond_specs, extra)
        t0 = time.perf_counter()
        rec, ok, parts, (te, prog, hold), ok_by_chunk = program(*args)
        out = _align_qpos(jax.tree_util.tree_map(np.asarray, rec), batch)
        out["scene_fields"] = {k: np.asarray(v) for k, v in batch.scene.fields.items()}
        out["success"] = np.asarray(ok)
        out["success_by_step"] = np.asarray(ok_by_chunk)
        out["success_steps"] = np.minimum(self.config.n_exec * np.arange(1, ok_by_chunk.shape[1] + 1), self.length)
        out["tracking_error"] = np.asarray(te)
        out["progress"], out["progress_hold"] = np.asarray(prog), np.asarray(hold)
        out["parts"] = {k: np.asarray(v) for k, v in parts.items()}
        out["spec_targets"] = np.asarray(spec_batch.targets)
        out["spec_step_mask"] = np.asarray(spec_batch.step_mask)
        out["spec_keypoint_mask"] = np.asarray(spec_batch.keypoint_mask)
        out["time_s"] = time.perf_counter() - t0
        return out


class _FirstTraceFresh:
    """A jitted function whose first call (or lower) for each set of static arguments starts from empty tracing
    caches (`coil_jax._platform.fresh_trace_caches`): its lowered module, the persistent compilation cache's key,
    is then the same in every process, whatever the process traced before (`prepare_evaluation`'s compiled
    rollout serves the evaluation; an ablation's evaluation after training finds a prepared program)."""

    def __init__(self, fn):
        self.fn = fn
        self._traced: set = set()

    def _fresh(self, kw):
        key = tuple(sorted(kw.items()))
        if key not in self._traced:
            fresh_trace_caches()
            self._traced.add(key)

    def __call__(self, *args, **kw):
        self._fresh(kw)
        return self.fn(*args, **kw)

    def lower(self, *args, **kw):
        self._fresh(kw)
        return self.fn.lower(*args, **kw)


def _mean_defined(v: np.ndarray) -> float | None:
    """Mean over the entries that are not NaN (None if there are none)."""
    v = np.asarray(v, np.float64)
    v = v[~np.isnan(v)]
    return float(v.mean()) if v.size else None


def _opening(d):
    """The gripper opening (m): the two finger joints' sum (proprio[7])."""
    return d.qpos[7] + d.qpos[8]


def _align_qpos(rec: dict, batch: Batch) -> dict:
    """The scans record qpos after each step's action; shift it so qpos[:, t] is the state at frame t
    (before action t, the frame keypoints[:, t] and tcp[:, t] describe) and keep the last as qpos_end."""
    after = rec["qpos"]
    rec["qpos_end"] = after[:, -1]
    rec["qpos"] = np.concatenate([np.asarray(batch.state.data.qpos)[:, None].astype(after.dtype), after[:, :-1]], 1)
    return rec


# ---------------------------------------------------------------------------------------------- evaluation
ORACLE_CACHE_KEYS = ("keypoints", "length", "kp_slot", "success", "actions", "tcp", "gripper")


def oracle_batches(ev: Evaluator, episodes: int, num_envs: int, seed: int, cache_dir: str | None = None):
    """Yield (batch, oracle) for ceil(episodes / num_envs) batches (batch i uses seed * 1000 + i).

    With cache_dir, the oracle's records (ORACLE_CACHE_KEYS) are stored as npz and reused: every policy and
    granularity of an experiment is evaluated on the same scenes and the same oracle tracks (a cache file
    missing one of the keys, written by an older version, is recomputed).
    """
    import os

    n_batches = -(-int(episodes) // int(num_envs))
    for i in range(n_batches):
        bseed = int(seed) * 1000 + i
        batch = ev.make_batch(bseed, num_envs)
        # The oracle's tracks depend on the physics (control rate and ramp, settling, backend) and the
        # episode length, not on the cameras.
        c = ev.config
        tag = f"{c.ctrl_dt:g}_{c.settle_time:g}_{c.ctrl_interp}_{c.impl}_{ev.length}"
        path = None if cache_dir is None else os.path.join(
            cache_dir, f"oracle_{ev.task.name}_{bseed}_{num_envs}_{tag}.npz")
        oracle = None
        if path is not None and os.path.exists(path):
            with np.load(path) as z:
                if all(k in z.files for k in ORACLE_CACHE_KEYS):
                    oracle = {k: z[k] for k in z.files} | {"time_s": 0.0}
        if oracle is None:
            oracle = ev.run_oracle(batch)
            if path is not None:
                os.makedirs(cache_dir, exist_ok=True)
                # a temporary of this process's own: evaluations side by side (an ablation's variants, each
                # in its own process, scripts/device_pipeline.sh APAR=1) store the same rollouts
                tmp = f"{path}.{os.getpid()}.tmp.npz"
                np.savez_compressed(tmp, **{k: oracle[k] for k in ORACLE_CACHE_KEYS})
                os.replace(tmp, path)
        yield batch, oracle


def prepare_oracle(ev: Evaluator, episodes: int, num_envs: int, seed: int, cache_dir: str) -> float:
    """Roll out (or find) the oracle's batches of an evaluation in cache_dir (`oracle_batches`); seconds taken."""
    return float(sum(oracle["time_s"] for _, oracle in oracle_batches(ev, episodes, num_envs, seed, cache_dir)))


def _policy_batches(ev: Evaluator, granularity: str, episodes: int, num_envs: int, seed: int, cache_dir,
                    cond_spec_fn=None, extra_fn=None):
    """Yield (batch, oracle, run_policy's per-batch keyword inputs: specs, key, cond_specs, extra) of an
    evaluation (`evaluate_policy`, `prepare_evaluation`)."""
    for i, (batch, oracle) in enumerate(oracle_batches(ev, episodes, num_envs, seed, cache_dir)):
        specs = specs_lib.make_specs(oracle["keypoints"], oracle["length"], oracle["kp_slot"], granularity,
                                     seed=seed * 1000 + i)
        yield batch, oracle, {"specs": specs, "key": jax.random.key(seed * 1000 + i),
                              "cond_specs": None if cond_spec_fn is None else cond_spec_fn(oracle, specs),
                              "extra": None if extra_fn is None else extra_fn(oracle, specs)}


def prepare_evaluation(ev: Evaluator, policy_fn: Callable, granularity: str, episodes: int = 100,
                       num_envs: int = 10, seed: int = 0, cache_dir: str | None = None, policy_id=None,
                       cond_spec_fn: Callable | None = None, extra_fn: Callable | None = None) -> dict:
    """All of `evaluate_policy` (same arguments) that does not need the policy's weights, done ahead: the
    oracle's rollouts, stored in cache_dir where evaluate_policy finds them, and the policy's closed-loop
    rollout compiled (`Evaluator.compile_policy`: kept in `ev`, and in the persistent compilation cache for
    another process). A training run's architecture is known when it starts (`coil_jax.policy.inference.
    untrained_policy`), so this can run beside the training, and the evaluation after it neither rolls out the
    oracle nor compiles (`experiments.evaluate --prepare=all`). Returns seconds {"oracle", "compile"}.

    Another process finds the compiled program because the key of XLA's persistent cache hashes the lowered
    module, and the rollout's first trace starts from empty tracing caches (`_FirstTraceFresh`): without that
    the module depended on what the process had traced before (rolling out the oracle first changed it, s52)."""
    if cache_dir is None:
        raise ValueError("cache_dir: prepare_evaluation stores the oracle's rollouts there for evaluate_policy; "
                         "got None")
    t_oracle = t_compile = 0.0
    for batch, oracle, inputs in _policy_batches(ev, granularity, episodes, num_envs, seed, cache_dir, cond_spec_fn,
                                                 extra_fn):
        t_oracle += oracle["time_s"]
        t_compile += ev.compile_policy(batch, policy_fn, policy_id=policy_id, **inputs)
    return {"oracle": t_oracle, "compile": t_compile}


PER_EPISODE_KEYS = ("success", "tracking_error", "progress", "progress_hold", "oracle_success", "success_by_step")


def per_episode(res: dict) -> dict:
    """The per-episode results of `evaluate_policy` as JSON-ready lists (PER_EPISODE_KEYS, and `parts`: the
    task's success terms per episode, e.g. container_moved / object_placed, to tell why an episode failed)."""
    out = {k: np.asarray(res[k]).tolist() for k in PER_EPISODE_KEYS}
    if "parts" in res:
        out["parts"] = {k: np.asarray(v).tolist() for k, v in res["parts"].items()}
    return out


def load_summary(path: str, config: EvalConfig) -> dict:
    """The summary of a stored `evaluate_policy` result (a results JSON, or a bare summary), checked to come
    from the same tracker as `config` (a result without the record predates the option: the default tracker).
    A reused result under another tracker would silently mix settings: ValueError naming the file."""
    with open(path) as f:
        d = json.load(f)
    s = d.get("summary", d)
    want = tracker_lib.describe(config.tracker)
    got = s.get("tracker", tracker_lib.describe(tracker_lib.TrackerConfig()))
    if got != want:
        raise ValueError(f"{path}: evaluated with tracker {got}, not the requested {want}; "
                         "evaluate into another output directory (or delete the file)")
    return s


def evaluate_policy(ev: Evaluator, policy_fn: Callable, granularity: str, episodes: int = 100, num_envs: int = 10,
                    seed: int = 0, cache_dir: str | None = None, policy_id=None, keep_records: bool = False,
                    cond_spec_fn: Callable | None = None, extra_fn: Callable | None = None) -> dict:
    """Success rate (Wilson 95% CI) and tracking error (m, mean over successful episodes) of a policy.

    Specs come from the oracle's ground-truth tracks at `granularity`; episodes whose oracle failed are
    excluded (their spec does not describe a solution). Returns the `metrics.summarize` dict (plus the task,
    the tracker, `parts_mean`: each part's mean over the counted episodes, and `grasp_yaw`:
    `metrics.grasp_yaw_split` of them (`tool_grasp_yaw`: of the tool's grasp, in a task with a tool), `carry`:
    `metrics.carry_split`, and `success_by_step`: {steps, successes}, how many counted episodes had succeeded
    had the episode ended at each chunk's end), per-episode arrays (success, tracking_error, progress,
    progress_hold, oracle_success, success_by_step [E, C]; `parts`: the success terms and the diagnostics of
    `tasks.success`) and, with keep_records, the rollout records of each batch (for videos).
    cond_spec_fn(oracle, specs) -> conditioning specs and extra_fn(oracle, specs) -> extra: per-batch inputs of
    baselines (see `Evaluator.run_policy`).
    """
    succ, te, prog, hold, oracle_ok, parts, records, by_step = [], [], [], [], [], [], [], []
    t_oracle = t_policy = 0.0
    for batch, oracle, inputs in _policy_batches(ev, granularity, episodes, num_envs, seed, cache_dir, cond_spec_fn,
                                                 extra_fn):
        t_oracle += oracle["time_s"]
        res = ev.run_policy(batch, policy_fn, policy_id=policy_id, **inputs)
        t_policy += res["time_s"]
        succ.append(res["success"])
        by_step.append(res["success_by_step"])
        te.append(res["tracking_error"])
        prog.append(res["progress"])
        hold.append(res["progress_hold"])
        oracle_ok.append(oracle["success"].astype(bool))
        parts.append(res["parts"])
        if keep_records:
            records.append(res)
    succ, te, prog, hold, oracle_ok, by_step = (np.concatenate(x)[:episodes]
                                                for x in (succ, te, prog, hold, oracle_ok, by_step))
    parts = {k: np.concatenate([p[k] for p in parts])[:episodes] for k in parts[0]}
    summary = metrics.summarize(succ[oracle_ok], te[oracle_ok], prog[oracle_ok], hold[oracle_ok])
    # why episodes fail: each part's mean (success terms and diagnostics) over the counted episodes (rates for the boolean ones)
    # (a part that is NaN where it is undefined, e.g. grasp_tilt where the gripper never closed near the object:
    # the mean over the episodes that define it)
    summary["parts_mean"] = {k: _mean_defined(v[oracle_ok]) for k, v in parts.items()}
    # the grasp's yaw against the lift (the failure the GPU-trained policies share: docs/RESULTS.md, section 4)
    summary["grasp_yaw"] = metrics.grasp_yaw_split(
        parts["grasp_tilt"][oracle_ok], parts["object_lifted"][oracle_ok],
        grasp_turn=parts["grasp_turn"][oracle_ok], start_tilt=parts["start_tilt"][oracle_ok])
    if "tool_grasp_tilt" in parts:  # a tool task: the hand's grasp is the tool's
        summary["tool_grasp_yaw"] = metrics.grasp_yaw_split(
            parts["tool_grasp_tilt"][oracle_ok], parts["tool_lifted"][oracle_ok],
            grasp_turn=parts["tool_grasp_turn"][oracle_ok], start_tilt=parts["tool_start_tilt"][oracle_ok])
    # ... and where the lifted objects went (s37: most lifted carrots failed their placement)
    summary["carry"] = metrics.carry_split(parts["object_lifted"][oracle_ok], succ[oracle_ok],
                                           parts["carry_goal_dist"][oracle_ok], parts["drop_goal_dist"][oracle_ok],
                                           held_at_end=parts["held_at_end"][oracle_ok])
    # ... and had the episodes been shorter (one rollout: a shorter episode is a prefix of this one)
    summary["success_by_step"] = {"steps": res["success_steps"].tolist(),
                                  "successes": by_step[oracle_ok].sum(0).astype(int).tolist()}
    summary.update(task=ev.task.name, granularity=granularity, episodes=int(len(succ)),
                   oracle_successes=int(oracle_ok.sum()), tracker=tracker_lib.describe(ev.config.tracker),
                   # wall time of the oracle's rollouts (0 where cached) and the policy's (compiling included)
                   time_s={"oracle": t_oracle, "policy": t_policy})
    out = {"summary": summary, "success": succ, "tracking_error": te, "progress": prog, "progress_hold": hold,
           "oracle_success": oracle_ok, "success_by_step": by_step, "parts": parts}
    if keep_records:
        out["records"] = records
    return out
