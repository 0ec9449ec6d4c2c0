"""Batched scripted data collection with on-device hindsight correspondence labels.

One shard = one batch of E attempted episodes = one compiled program: `lax.scan` over T control steps of a
vmapped per-env step (primitive schedule -> IK -> MJX step -> observations and labels). A shard is a
deterministic function of (seed, shard index): scenes are sampled with numpy from
`default_rng([seed, shard])`, jax keys are `fold_in(key(seed), shard)`; only successful episodes are kept.

Per recorded frame t (control step, ctrl_dt): observation before the action, then the action a_t:
  joint_pos, gripper (opening m), tcp_pose (pos + wxyz, base frame); qpos (the whole scene model's, for
  replaying the episode in MuJoCo, with the env's scene rows `scene_<field>`; positions derived from MjData,
  i.e. tcp_pose, keypoints, visibility, points, are MuJoCo's from the start of the control step's last
  physics substep, since mj_step computes them before it integrates, so they lag qpos by sim_dt);
  keypoints (tracked ground truth);
  visibility per camera; points: ray-cast every `points_every`-th frame and held in between (frame t
  carries the cloud of frame points_every * floor(t / points_every)); actions: the TCP pose target + g
  the primitive sent to the controller at t (docs/ARCHITECTURE.md action space).

Multi-device: with several local devices the env batch is sharded over a 1-D mesh (axis "envs"); the
program is the same, so the same seed gives the same data on any device count (up to float
non-associativity across backends).
"""
from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import ml_collections
import mujoco
import numpy as np

from coil_jax.data import dataset as ds
from coil_jax.data import labels as labels_lib
from coil_jax.data import pointcloud
from coil_jax.data import primitives as prim
from coil_jax.data import trajectory as tr
from coil_jax.spec.spec import POINT_CLOUD_CROP

LABEL_FIELDS = ("active", "is_tool", "support", "surface_points", "bounds", "grasp_center", "grasp_axis",
                "grasp_close_dir", "grasp_half_length", "grasp_width", "tool_points", "tool_dirs",
                "tool_primitive", "interior_center", "interior_half")


def default_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.out_dir = "data/default"
    c.seed = 0
    c.num_envs = 8              # attempted episodes per shard (batch)
    c.num_shards = 2
    c.num_points = 1024         # N
    c.num_keypoints = 64        # M
    c.keypoint_focus_frac = 0.5  # share of keypoints on the grasped object (+ target in tool use)
    c.camera_width, c.camera_height = 64, 36   # 16:9 (franka_scene.cameras); low res keeps ray casting cheap
    c.menagerie_dir = ""        # a MuJoCo Menagerie checkout: the arm takes franka_fr3's inertials and meshes
    c.points_every = 1          # ray-cast the point cloud every k-th frame (held in between)
    # Processes sampling each shard's scenes (numpy, franka_scene.scene.SceneSamplerPool); 0 = the prefetch
    # thread alone. The scenes are the same for any value: a setting that does not change the data.
    c.scene_workers = 0
    # The scene distribution: SceneConfig's fields and defaults (the paper's appendix): num_containers and
    # num_objects (inclusive ranges, tools included), p_in_container. Narrower ranges give a curriculum a
    # small model can fit, e.g. --config.scene.num_objects="(1, 2)".
    from franka_scene.scene import SceneConfig
    scene_defaults = SceneConfig()
    c.scene = ml_collections.ConfigDict({k: getattr(scene_defaults, k)
                                         for k in ("num_containers", "num_objects", "p_in_container")})
    c.crop_low = POINT_CLOUD_CROP.lo   # workspace crop, base frame (z > table top: the table is dropped)
    c.crop_high = POINT_CLOUD_CROP.hi
    c.point_roi = True          # cast the rays over the image region of what is inside the crop (pointcloud.py)
    c.roi_cells = ()            # (nx, ny) ROI grid per camera; () = 2 x 2 pixel cells (pointcloud.ROI_CELL_PIXELS)
    c.roi_rays = 0              # rays per camera into the ROI; 0 = camera_width * camera_height
    c.visibility_tol = 0.01     # m
    c.p_tool_use = 0.5          # share of tool-use episodes when the scene has a tool and a target
    c.phases = prim.default_phases()
    # primitive geometry (m, rad), base frame
    c.table_z = 0.0
    c.gripper_stroke = 0.085
    c.pregrasp_dist = 0.1
    c.preshape_margin = 0.025  # m: approach with the fingers open to grasp width + this (<= stroke)
    c.lift_height = 0.12
    c.min_lift_z = 0.12
    c.waypoint_low = (0.3, -0.3, 0.18)
    c.waypoint_high = (0.65, 0.3, 0.35)
    c.release_max_z = 0.16
    c.max_rot_perturb = 0.5
    c.retreat_dist = 0.08
    c.max_tool_yaw = 0.8
    c.tool_standoff = 0.03
    c.tool_clearance = 0.006
    c.tool_above = 0.08
    c.push_dist = 0.12
    # success thresholds
    c.hold_tol = 0.03           # m drift of the grasped body in the TCP frame between lift and release
    c.min_lift = 0.05           # m the grasped body must rise by the end of the lift
    c.min_displacement = 0.02   # m the tool-use target must move (horizontally)
    c.table_margin = 0.03       # m below the table top counts as fallen
    c.ik_iters = 4              # DLS iterations per control step (coil_jax.control.ik)
    c.sim = ml_collections.ConfigDict()
    c.sim.ctrl_dt = 0.05
    c.sim.settle_time = 0.6
    c.sim.ctrl_interp = "linear"  # targets ramped across each control step's substeps (coil_jax.sim config)
    # Friction cone: with pyramidal cones a grasped object creeps out of the pads (~4 mm/s for a 0.5 kg box);
    # an elliptic cone with impratio 10 cuts that ~50x (franka_scene.robot.SIM_OPTIONS), but with the sim's
    # 5 Newton iterations it diverged (NaN) in every env and ran 10x slower on CPU. None = the sim default.
    # Placeholders: None unless set, and settable from the command line (--config.sim.iterations=20).
    c.sim.cone = ml_collections.config_dict.placeholder(str)
    c.sim.impratio = ml_collections.config_dict.placeholder(float)
    # Newton iterations and line-search iterations per physics step (None = the sim's 5 and 8).
    c.sim.iterations = ml_collections.config_dict.placeholder(int)
    c.sim.ls_iterations = ml_collections.config_dict.placeholder(int)
    # Physics backend (coil_jax.sim config.impl): "jax", or "warp" (MuJoCo Warp; pip install '.[warp]')
    c.sim.impl = "jax"
    return c


# --------------------------------------------------------------------------------------------------- metadata

def env_scene_metadata(env) -> dict:
    """metadata['scene'] of a coil_jax.sim.Env: the template (its SceneConfig) and the randomised row ids
    (dataset.scene_metadata)."""
    r = env.rows
    return ds.scene_metadata(dataclasses.asdict(env.scene_config), env.mj_model.nq,
                             {"geom": r.geom, "body": r.body, "subtree": r.subtree, "dof": r.dof})


def camera_metadata(cams) -> dict:
    """metadata['cameras'] of franka_scene.cameras.make_cameras: size, intrinsics, base-frame extrinsics."""
    return {c.name: {"width": c.width, "height": c.height, "K": c.K.tolist(), "T_base_cam": c.T_base_cam.tolist(),
                     "convention": "OpenCV (x right, y down, z fwd)"} for c in cams}


def asset_metadata() -> dict:
    """metadata's asset and slot names (asset_kind and keypoint_slot index them)."""
    from franka_scene import assets as A
    from franka_scene import scene as scene_lib
    return {"asset_names": list(getattr(A, "KIND_NAMES", [])),
            "slot_names": [f"obj{i}" for i in range(scene_lib.N_OBJ)] + [f"cont{j}" for j in range(scene_lib.N_CONT)]}


# --------------------------------------------------------------------------------------------------- control

def _make_controller(env, cfg):
    """(data, action [10] base frame) -> ctrl [8] with coil_jax.control.ik (DLS, velocity-limited).

    The IK starts from the previous joint targets (d.ctrl[:7]), so the commanded joint trajectory is
    smooth and the position actuators track it (docs of ik.controller_ctrl). The opening target closes
    from the previous one at most GRIPPER_SPEED (franka_scene.robot: the fingers meet the object slowly);
    it opens at once: the servo squeezes until its target passes the object's width, so a rate-limited
    opening would hold the object up to 0.5 s into the retreat.
    """
    from coil_jax.control import ik as ik_lib
    from franka_scene import robot as robot_lib

    kin = ik_lib.prepare(env.mj_model)
    dt = float(cfg.sim.ctrl_dt)
    iters = int(cfg.ik_iters)
    step = robot_lib.GRIPPER_SPEED * dt

    def controller(d, a):
        ctrl = ik_lib.controller_ctrl(kin, d.ctrl[:7], a, dt, iters=iters)
        return ctrl.at[7].set(jnp.maximum(ctrl[7], d.ctrl[7] - step))
    return controller


# --------------------------------------------------------------------------------------------------- collector

@dataclasses.dataclass
class Collector:
    """Holds the env, cameras and the compiled rollout for one config."""
    cfg: ml_collections.ConfigDict

    def __post_init__(self):
        from coil_jax import sim
        from franka_scene import cameras as cam_lib
        from franka_scene import robot as robot_lib
        from franka_scene import scene as scene_lib

        cfg = self.cfg
        env_cfg = sim.default_config()
        env_cfg.ctrl_dt = cfg.sim.ctrl_dt
        env_cfg.settle_time = cfg.sim.settle_time
        env_cfg.ctrl_interp = cfg.sim.get("ctrl_interp", sim.config.LEGACY_CTRL_INTERP)
        for key, cast in (("cone", str), ("impratio", float), ("iterations", int), ("ls_iterations", int)):
            if cfg.sim.get(key) is not None:  # configs saved before a key existed keep the sim default
                env_cfg.solver[key] = cast(cfg.sim[key])
        env_cfg.impl = cfg.sim.get("impl", "jax")  # configs saved before `impl` existed mean "jax"
        env_cfg.scene_config.camera_width = cfg.camera_width
        env_cfg.scene_config.camera_height = cfg.camera_height
        env_cfg.scene_config.menagerie_dir = cfg.get("menagerie_dir", "")
        for key, value in (cfg.get("scene") or {}).items():
            env_cfg.scene_config[key] = tuple(value) if isinstance(value, list) else value
        self.env = sim.Env(env_cfg)
        try:
            scene_lib.check_distribution(self.env.scene_config)
        except ValueError as e:
            raise ValueError(f"collect config scene: {e}") from None
        self.scene_lib = scene_lib
        mj = self.env.mj_model
        self.layout = self.env.layout
        self.cams = cam_lib.make_cameras(cfg.camera_width, cfg.camera_height)
        self.tcp_site = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, robot_lib.TCP_SITE)
        self.hand_body = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, "fr3_hand")
        self.base_body = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, "fr3_link0")
        try:
            self.rig = pointcloud.make_rig(mj, self.cams, crop_low=cfg.crop_low, crop_high=cfg.crop_high,
                                           num_points=cfg.num_points, base_body=self.base_body, roi=cfg.point_roi,
                                           **pointcloud.roi_options(cfg.get("roi_cells", ()), cfg.get("roi_rays", 0)))
        except ValueError as e:
            raise ValueError(f"collect config (num_points, camera_width/height, crop_low/high, roi_cells, roi_rays): "
                             f"{e}") from None
        self.slot_body = np.asarray(self.layout.slot_body_ids, np.int32)
        self.n_obj = scene_lib.N_OBJ
        self.T = max(prim.episode_length(cfg.phases, p) for p in (prim.RANDOM_6DOF, prim.TOOL_USE))
        self.lengths = np.array([prim.episode_length(cfg.phases, p) for p in (prim.RANDOM_6DOF, prim.TOOL_USE)],
                                np.int32)
        self.controller = _make_controller(self.env, cfg)
        self.devices = jax.local_devices()
        self._rollout = jax.jit(self._rollout_batch)

    # ------------------------------------------------------------------ metadata
    def scene_metadata(self) -> dict:
        return env_scene_metadata(self.env)

    def dims(self) -> dict:
        return {"T": int(self.T), "N": int(self.cfg.num_points), "M": int(self.cfg.num_keypoints),
                "C": len(self.cams), "S": int(self.scene_lib.N_SLOT), **ds.scene_dims(self.scene_metadata())}

    def metadata(self) -> dict:
        return ds.make_metadata(self.dims(), cameras=camera_metadata(self.cams), config=self.cfg.to_dict(),
                                seed=self.cfg.seed, extra={
            **asset_metadata(),
            "ctrl_dt": float(self.cfg.sim.ctrl_dt), "points_every": int(self.cfg.points_every),
            "primitives": ["random_6dof", "tool_use"],
            "episode_length": {"random_6dof": int(self.lengths[0]), "tool_use": int(self.lengths[1])},
            "units": {"length": "m", "angle": "rad", "time": "control steps of ctrl_dt s"},
            "scene": self.scene_metadata(),
        })

    # ------------------------------------------------------------------ device program
    def _obs(self, m, d):
        q = d.qpos
        tcp = jnp.concatenate([d.site_xpos[self.tcp_site] - d.xpos[self.base_body],
                               tr.mat_to_quat(d.xmat[self.base_body].T @ d.site_xmat[self.tcp_site])])
        return q[:7], (q[7] + q[8])[None], tcp

    def _init_one(self, key, state, lab):
        cfg = self.cfg
        d = state.data
        S = self.slot_body.shape[0]
        k_prim, k_obj, k_tool, k_tgt, k_plan, k_kp = jax.random.split(key, 6)
        is_obj = jnp.arange(S) < self.n_obj
        active = lab["active"]
        on_table = lab["support"] == -1
        tools = active & is_obj & lab["is_tool"]
        targets = active & is_obj & ~lab["is_tool"] & on_table
        bpos, brot = d.xpos[self.base_body], d.xmat[self.base_body]
        slot_pos = (d.xpos[self.slot_body] - bpos) @ brot
        slot_rot = jnp.einsum("ji,sjk->sik", brot, d.xmat[self.slot_body])
        _, _, tcp = self._obs(None, d)
        # Every object slot's grasp, planned with the key initial_plan would use (the chosen one is passed on;
        # lax.map over the slots bounds the candidates' working memory at large batches).
        # Prefer slots with a feasible top grasp (closing direction not vertical, width within the stroke,
        # gripper clear of container walls and neighbours on the way down): the scripted policy picks what it
        # can grasp, falling back to any object when none can be (that attempt is then not ok).
        k_grasp = jax.random.split(k_plan, 5)[0]
        grasps = jax.lax.map(lambda s: prim.plan_grasp_for(k_grasp, s, tcp[3:], slot_pos, slot_rot, lab, cfg),
                             jnp.arange(self.n_obj))
        feasible = jnp.concatenate([grasps["ok"], jnp.zeros(S - self.n_obj, bool)])
        prefer = lambda mask: jnp.where(jnp.any(mask & feasible), mask & feasible, mask)
        tools = prefer(tools)
        objs = prefer(active & is_obj)
        can_tool = jnp.any(tools) & jnp.any(targets)
        use_tool = can_tool & (jax.random.uniform(k_prim) < cfg.p_tool_use)
        pick = lambda k, mask: jax.random.categorical(k, jnp.where(mask, 0.0, -jnp.inf))
        obj = pick(k_obj, objs)
        tool = pick(k_tool, jnp.where(can_tool, tools, objs))
        tgt = pick(k_tgt, jnp.where(can_tool, targets, objs))
        primitive = jnp.where(use_tool, prim.TOOL_USE, prim.RANDOM_6DOF).astype(jnp.int32)
        grasp_slot = jnp.where(use_tool, tool, obj).astype(jnp.int32)
        target_slot = jnp.where(use_tool, tgt, obj).astype(jnp.int32)
        plan = prim.initial_plan(k_plan, primitive, tcp[:3], tcp[3:], slot_pos, slot_rot, lab, grasp_slot,
                                 cfg, cfg.phases, grasp=jax.tree_util.tree_map(lambda x: x[grasp_slot], grasps))
        focus = (jnp.arange(S) == grasp_slot) | (jnp.arange(S) == target_slot)
        kslot, kidx = labels_lib.sample_keypoints(k_kp, active, focus, cfg.num_keypoints,
                                                  lab["surface_points"].shape[1], cfg.keypoint_focus_frac)
        local = lab["surface_points"][kslot, kidx]
        carry = {"plan": plan, "hold_ref": jnp.zeros(3), "hold_dev": jnp.zeros(()),
                 "lift_ok": jnp.zeros((), bool)}
        info = {"primitive": primitive, "grasp_slot": grasp_slot, "target_slot": target_slot, "kslot": kslot,
                "local": local, "slot_pos0": slot_pos}
        return carry, info

    def _labels_one(self, m, d, info):
        bpos, brot = d.xpos[self.base_body], d.xmat[self.base_body]
        kp = labels_lib.track(d.xpos, d.xmat, jnp.asarray(self.slot_body), info["kslot"], info["local"], bpos, brot)
        vis = labels_lib.visibility(m, d, kp, K=jnp.asarray(self.rig.K), T_base_cam=jnp.asarray(self.rig.T_base_cam),
                                    width=self.cfg.camera_width, height=self.cfg.camera_height,
                                    base_body=self.base_body, tol=self.cfg.visibility_tol)
        return kp, vis

    def _points_one(self, m, d, key):
        return pointcloud.point_cloud(m, d, key, self.rig)

    def _control_one(self, t, state, carry, info, lab, key):
        """Replan (tool use, end of lift), compute the action, step the env, update success monitors.
        Named scopes (primitive, controller, physics; the rollout adds plan, point_cloud, labels) let a
        profile split the time (benchmarks/bench_collect.py --profile)."""
        with jax.named_scope("primitive"):
            carry, action = self._primitive_one(t, state, carry, info, lab, key)
        with jax.named_scope("controller"):
            ctrl = self.controller(state.data, action)
        with jax.named_scope("physics"):
            state = self.env.step_one(state, ctrl)
        return state, carry, action

    def _primitive_one(self, t, state, carry, info, lab, key):
        """-> (carry, action [10]): the scripted primitive's action at control step t, its updated plan and
        success monitors."""
        cfg = self.cfg
        d = state.data
        m = self.env.model_for(state.scene)
        bpos, brot = d.xpos[self.base_body], d.xmat[self.base_body]
        slot_pos = (d.xpos[self.slot_body] - bpos) @ brot
        slot_rot = jnp.einsum("ji,sjk->sik", brot, d.xmat[self.slot_body])
        _, _, tcp = self._obs(m, d)
        plan = carry["plan"]
        t_lift = plan["key_t"][prim.K_LIFT]
        at_lift = t == t_lift
        replanned = prim.replan_tool(key, plan, tcp[:3], tcp[3:], slot_pos, slot_rot, lab, info["grasp_slot"],
                                     info["target_slot"], cfg)
        do = at_lift & (info["primitive"] == prim.TOOL_USE)
        plan = jax.tree_util.tree_map(lambda a, b: jnp.where(do, a, b), replanned, plan)
        pos, quat, g = prim.target_at(plan, t)
        action = prim.action_from_target(pos, quat, g)
        # Grasp monitor: the grasped body's position in the TCP frame must stay put from lift to release.
        R_tcp = tr.quat_to_mat(tcp[3:])
        rel = R_tcp.T @ (slot_pos[info["grasp_slot"]] - tcp[:3])
        t_rel = jnp.where(info["primitive"] == prim.TOOL_USE, plan["key_t"][prim.KT_PUSH],
                          plan["key_t"][prim.K6_MOVE])
        hold_ref = jnp.where(at_lift, rel, carry["hold_ref"])
        in_hold = (t > t_lift) & (t <= t_rel)
        hold_dev = jnp.where(in_hold, jnp.maximum(carry["hold_dev"], jnp.linalg.norm(rel - hold_ref)),
                             carry["hold_dev"])
        lifted = slot_pos[info["grasp_slot"], 2] - info["slot_pos0"][info["grasp_slot"], 2] > cfg.min_lift
        lift_ok = jnp.where(at_lift, lifted, carry["lift_ok"])
        return {"plan": plan, "hold_ref": hold_ref, "hold_dev": hold_dev, "lift_ok": lift_ok}, action

    def _success_one(self, state, carry, info, lab):
        cfg = self.cfg
        d = state.data
        S = self.slot_body.shape[0]
        bpos, brot = d.xpos[self.base_body], d.xmat[self.base_body]
        slot_pos = (d.xpos[self.slot_body] - bpos) @ brot
        tx, ty = self.scene_lib.TABLE_X, self.scene_lib.TABLE_Y
        on = ((slot_pos[:, 2] > cfg.table_z - cfg.table_margin) & (slot_pos[:, 0] > tx[0]) & (slot_pos[:, 0] < tx[1])
              & (slot_pos[:, 1] > ty[0]) & (slot_pos[:, 1] < ty[1]))
        is_obj = jnp.arange(S) < self.n_obj
        nothing_fell = jnp.all(on | ~(lab["active"] & is_obj))
        held = carry["lift_ok"] & (carry["hold_dev"] < cfg.hold_tol)
        disp = jnp.linalg.norm(slot_pos[info["target_slot"], :2] - info["slot_pos0"][info["target_slot"], :2])
        moved = (info["primitive"] == prim.RANDOM_6DOF) | (disp > cfg.min_displacement)
        ok = carry["plan"]["grasp_ok"] & held & moved & nothing_fell & ~state.nan
        return ok, {"held": held, "moved": moved, "nothing_fell": nothing_fell, "no_nan": ~state.nan,
                    "grasp_ok": carry["plan"]["grasp_ok"], "displacement": disp}

    def _rollout_batch(self, state, lab, key):
        """state, lab: batched [E]; key: one key. -> dict of per-env outputs ([E, T, ...] for per-frame)."""
        E = state.nan.shape[0]
        k_init, k_run = jax.random.split(key)
        with jax.named_scope("plan"):  # grasp planning, primitive sampling, keypoint sampling
            carry, info = jax.vmap(self._init_one)(jax.random.split(k_init, E), state, lab)

        def obs_all(state, key):
            m_d = lambda st: (self.env.model_for(st.scene), st.data)

            def one(st, k):
                m, d = m_d(st)
                return self._points_one(m, d, k)
            return jax.vmap(one)(state, jax.random.split(key, E))

        with jax.named_scope("point_cloud"):
            pts0, mask0 = obs_all(state, jax.random.fold_in(k_run, 10 ** 6))

        def body(c, t):
            state, carry, pts, mask = c
            kt = jax.random.fold_in(k_run, t)
            with jax.named_scope("point_cloud"):
                pts, mask = jax.lax.cond(t % self.cfg.points_every == 0, lambda: obs_all(state, kt),
                                         lambda: (pts, mask))

            def per_env(st, ca, inf, lb, k):
                m = self.env.model_for(st.scene)
                with jax.named_scope("labels"):
                    jp, gr, tcp = self._obs(m, st.data)
                    kp, vis = self._labels_one(m, st.data, inf)
                    bpos, brot = st.data.xpos[self.base_body], st.data.xmat[self.base_body]
                    slot_pos = (st.data.xpos[self.slot_body] - bpos) @ brot
                qpos = st.data.qpos
                st, ca, act = self._control_one(t, st, ca, inf, lb, k)
                return st, ca, {"joint_pos": jp, "gripper": gr, "tcp_pose": tcp, "keypoints": kp,
                                "visibility": vis, "actions": act, "slot_pos": slot_pos,
                                "qpos": qpos.astype(jnp.float32)}

            state, carry, out = jax.vmap(per_env)(state, carry, info, lab, jax.random.split(jax.random.fold_in(kt, 1), E))
            out["points"] = pts.astype(jnp.float16)
            out["points_mask"] = mask
            return (state, carry, pts, mask), out

        (state, carry, _, _), frames = jax.lax.scan(body, (state, carry, pts0, mask0), jnp.arange(self.T))
        frames = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), frames)
        ok, why = jax.vmap(self._success_one)(state, carry, info, lab)
        return {**frames, "success": ok, "why": why, "primitive": info["primitive"],
                "keypoint_slot": info["kslot"], "target_slot": info["target_slot"],
                "grasp_slot": info["grasp_slot"]}

    # ------------------------------------------------------------------ host side
    def sample(self, shard_index: int):
        """Scenes of one shard (numpy, deterministic in (seed, shard); the same with any cfg.scene_workers)."""
        rng = np.random.default_rng([int(self.cfg.seed), int(shard_index)])
        workers = int(self.cfg.get("scene_workers", 0))
        if workers > 0:
            if "_scene_pool" not in self.__dict__:
                self._scene_pool = self.scene_lib.SceneSamplerPool(self.env.scene_config, workers)
            return self._scene_pool.sample(int(self.cfg.num_envs), rng)
        return self.scene_lib.sample_scenes(self.env.mj_model, int(self.cfg.num_envs), rng, self.env.scene_config)

    def close(self) -> None:
        """Stops the host threads and scene-sampling processes (a later shard starts them again)."""
        self.__dict__.pop("_pending", None)
        self.__dict__.pop("_started", None)
        for name in ("_pool", "_device"):
            thread = self.__dict__.pop(name, None)
            if thread is not None:
                thread.shutdown(wait=True, cancel_futures=True)
        scene_pool = self.__dict__.pop("_scene_pool", None)
        if scene_pool is not None:
            scene_pool.close()

    def _shard_batch(self, tree):
        if len(self.devices) <= 1:
            return tree
        from jax.sharding import Mesh, NamedSharding, PartitionSpec
        mesh = Mesh(np.array(self.devices), ("envs",))
        sh = NamedSharding(mesh, PartitionSpec("envs"))
        return jax.device_put(tree, sh)

    def _host_scenes(self, shard_index: int):
        """(SceneParams, Scene, seconds) of one shard: the host-side part of a shard (numpy sampling, ~3-6 ms
        an env on one core)."""
        t = time.perf_counter()
        params = self.sample(shard_index)
        return params, self.env.scene_from_params(params), time.perf_counter() - t

    def _take_scenes(self, shard_index: int):
        pending = self.__dict__.pop("_pending", None)
        if pending is not None and pending[0] == shard_index:
            return pending[1].result()
        return self._host_scenes(shard_index)

    def _prefetch_scenes(self, shard_index: int) -> None:
        """Samples shard `shard_index`'s scenes on a host thread while the device runs the current shard
        (deterministic in (seed, shard): the same data as sampling it when it is needed)."""
        self._pending = (shard_index, self._thread("_pool", "coil-scenes").submit(self._host_scenes, shard_index))

    def _thread(self, attr: str, name: str):
        """The one-worker host thread kept in `attr` (started on first use, stopped by `close`)."""
        if attr not in self.__dict__:
            from concurrent.futures import ThreadPoolExecutor
            setattr(self, attr, ThreadPoolExecutor(1, thread_name_prefix=name))
        return self.__dict__[attr]

    def rollout_inputs(self, shard_index: int, scenes: tuple | None = None):
        """(SceneParams, scene fields (numpy), reset state, labels, rollout key) of one shard: the arguments of
        the compiled rollout `self._rollout(state, lab, key)`, deterministic in (seed, shard).

        scenes: the shard's (SceneParams, Scene) if already taken (`_take_scenes`)."""
        params, scene = scenes if scenes is not None else self._take_scenes(shard_index)[:2]
        scene_fields = {k: np.asarray(v, np.float32) for k, v in scene.fields.items()}
        key = jax.random.fold_in(jax.random.key(int(self.cfg.seed)), int(shard_index))
        k_reset, k_roll = jax.random.split(key)
        lab = {k: jnp.asarray(getattr(params, k)) for k in LABEL_FIELDS}
        scene, lab = self._shard_batch((scene, lab))
        state = self.env.reset(jax.random.split(k_reset, int(self.cfg.num_envs)), scene)
        return params, scene_fields, state, lab, k_roll

    def start_shard(self, shard_index: int, prefetch_next: bool = True) -> dict:
        """Takes one shard's scenes and hands its reset and rollout to the device thread; `finish_shard`
        collects it.

        The reset and the rollout run on a thread of their own (one, so shards run in order) because a call
        of a compiled program does not return at once: on the GPU the calling thread drives the program's
        loops (MJX's solver, the control scan) and returns only near its end. On that thread the host keeps
        copying and writing the previous shard while the device rolls this one out.
        prefetch_next: sample shard_index + 1's scenes on a host thread while this shard runs on the device.
        """
        t0 = time.perf_counter()
        params, scene, t_sample = self._take_scenes(shard_index)
        t_wait = time.perf_counter() - t0
        future = self._thread("_device", "coil-device").submit(self._device_work, shard_index, params, scene)
        if prefetch_next:
            self._prefetch_scenes(shard_index + 1)
        return {"future": future, "params": params, "time": {"scenes_wait": t_wait, "scenes_sample": t_sample}}

    def _device_work(self, shard_index: int, params, scene) -> tuple:
        """(rollout outputs on the device, scene fields, time of the call, {'reset', 'dispatch'} s) of one
        shard; 'dispatch' is how long the rollout's call took to return (near 'rollout' where the call drives
        the program to its end)."""
        t0 = time.perf_counter()
        _, scene_fields, state, lab, k_roll = self.rollout_inputs(shard_index, (params, scene))
        t1 = time.perf_counter()
        out = self._rollout(state, lab, k_roll)
        t_dispatch = time.perf_counter() - t1
        # Done here, not in finish_shard's copy: its 'wait' is then the device's work, 'copy' the transfer alone.
        jax.block_until_ready(out)
        return out, scene_fields, t1, {"reset": t1 - t0, "dispatch": t_dispatch}

    def finish_shard(self, started: dict) -> dict:
        """Host numpy outputs (all attempts) and timing of a `start_shard`. 'reset': the scene sampling this
        shard waited for ('scenes_wait'; the scenes took 'scenes_sample' s, on the prefetch thread unless it
        is the first shard) and the reset; 'rollout': from the rollout's call until the outputs are on the
        host (behind a shard started before it, if any); 'dispatch': the part of it the call took to return;
        'wait': how long this call waited for the device thread, 'copy': then the outputs' copy to the host."""
        t0 = time.perf_counter()
        out, scene_fields, t1, t_dev = started["future"].result()
        t_wait = time.perf_counter() - t0
        out = jax.tree_util.tree_map(np.asarray, out)
        t_copy = time.perf_counter() - t0 - t_wait
        params = started["params"]
        out["asset_kind"] = np.asarray(params.asset_kind, np.int32)
        out["seed"] = np.asarray(params.seed, np.int64)
        out["scene_fields"] = scene_fields
        t = started["time"]
        out["_time"] = {**t, "reset": t["scenes_wait"] + t_dev["reset"], "dispatch": t_dev["dispatch"],
                        "rollout": time.perf_counter() - t1, "wait": t_wait, "copy": t_copy}
        return out

    def run_shard(self, shard_index: int, prefetch_next: bool = True) -> dict:
        """Rolls out one shard's attempts; returns host numpy outputs (all attempts) and timing."""
        return self.finish_shard(self.start_shard(shard_index, prefetch_next))

    def prepare_shard(self, shard_index: int) -> None:
        """Dispatches shard_index's rollout now unless it is in flight; its `make_shard` collects it. The
        collection loop prepares the next shard before it copies and writes the current one, so the device
        rolls out while the host works (the shard's content does not depend on when it is dispatched)."""
        started = self.__dict__.setdefault("_started", {})
        if shard_index not in started:
            started[shard_index] = self.start_shard(shard_index)

    def make_shard(self, shard_index: int) -> tuple[dict, dict]:
        """(arrays of the successful episodes in the dataset schema, info with success counts per primitive)."""
        started = self.__dict__.get("_started", {}).pop(shard_index, None)
        out = self.finish_shard(started if started is not None else self.start_shard(shard_index))
        t0 = time.perf_counter()
        ok = out["success"]
        keep = np.nonzero(ok)[0]
        arrays = {
            "length": self.lengths[out["primitive"][keep]].astype(np.int32),
            "points": out["points"][keep].astype(np.float16),
            "points_mask": out["points_mask"][keep].astype(bool),
            "keypoints": out["keypoints"][keep].astype(np.float32),
            "visibility": out["visibility"][keep].astype(bool),
            "keypoint_slot": out["keypoint_slot"][keep].astype(np.int32),
            "joint_pos": out["joint_pos"][keep].astype(np.float32),
            "gripper": out["gripper"][keep].astype(np.float32),
            "tcp_pose": out["tcp_pose"][keep].astype(np.float32),
            "actions": out["actions"][keep].astype(np.float32),
            "primitive": out["primitive"][keep].astype(np.int32),
            "asset_kind": out["asset_kind"][keep].astype(np.int32),
            "seed": out["seed"][keep].astype(np.int64),
            "target_slot": out["target_slot"][keep].astype(np.int32),
            "tool_slot": np.where(out["primitive"][keep] == prim.TOOL_USE, out["grasp_slot"][keep], -1).astype(np.int32),
            "qpos": out["qpos"][keep].astype(np.float32),
            **{ds.SCENE_PREFIX + k: out["scene_fields"][k][keep].astype(np.float32) for k in ds.SCENE_ROW_FIELDS},
        }
        # 'select': the host's selection and conversion of the kept episodes (the shard's copy: 'copy')
        info = {"attempts": {}, "success": {}, "time_s": {**out["_time"], "select": time.perf_counter() - t0},
                "failures": {k: int(np.sum(~np.asarray(v, bool))) for k, v in out["why"].items()
                             if np.asarray(v).dtype == bool}}
        for p, name in enumerate(("random_6dof", "tool_use")):
            sel = out["primitive"] == p
            info["attempts"][name] = int(sel.sum())
            info["success"][name] = int((ok & sel).sum())
        return arrays, info


def collect(cfg: ml_collections.ConfigDict, progress: bool = True) -> ds.ShardWriter:
    """Resumable collection into cfg.out_dir with a tqdm bar (episodes/s and success rates)."""
    from tqdm import tqdm

    collector = Collector(cfg)
    meta = collector.metadata()
    totals = {"random_6dof": [0, 0], "tool_use": [0, 0]}
    bar = tqdm(total=int(cfg.num_shards) * int(cfg.num_envs), unit="ep", disable=not progress,
               desc="collect (attempts)", smoothing=0.0)

    def on_start(todo):  # a resumed run counts only the shards it still has to make
        bar.reset(total=len(todo) * int(cfg.num_envs))
    t0 = time.perf_counter()
    kept = [0]

    def on_shard(i, info):
        for k in totals:
            totals[k][0] += info["success"][k]
            totals[k][1] += info["attempts"][k]
        kept[0] += sum(info["success"].values())
        bar.update(int(cfg.num_envs))
        post = {k: f"{s}/{a} ({100 * s / max(a, 1):.0f}%)" for k, (s, a) in totals.items()}
        post["kept/s"] = f"{kept[0] / (time.perf_counter() - t0):.2f}"
        bar.set_postfix(post)

    try:
        writer = ds.write_shards(cfg.out_dir, meta, int(cfg.num_shards), collector.make_shard, on_shard, on_start,
                                 prepare=collector.prepare_shard)
    finally:
        bar.close()
        collector.close()
    return writer
