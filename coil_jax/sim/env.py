"""Batched MJX environment: pure `reset` / `step` over a dataclass state, one program for E distinct scenes.

    env = Env(config)                        # builds the template model, closes over the mjx model
    scene = env.sample_scenes(seed=0, num_envs=64)   # host numpy sampling -> Scene (device arrays [E, ...])
    state = env.reset(jax.random.split(key, 64), scene)   # jitted vmap; settles the scene on device
    state = env.step(state, ctrl)            # ctrl [E, 8]; jitted vmap; ctrl_dt / sim_dt physics substeps
                                             # ramping from the previous targets (config.ctrl_interp)

`reset_one` / `step_one` are the un-batched pure functions (jit/vmap them yourself). The per-env scene
(`Scene`: initial qpos + the randomised model rows, see batch_model) is an *argument*, and it is carried
in `EnvState.scene`, so `step` needs nothing else; resampling scenes (a new `Scene` of the same E) reuses
the compiled programs. The template `mjx.Model` is closed over, so its non-randomised fields are
compile-time constants.

Divergence: after every control step each env checks qpos/qvel/qacc are finite and |qvel|, |qacc| are
under config.nan_qvel_limit / nan_qacc_limit. A failing env gets `nan = True` (sticky) and keeps its last
good `data` (the state before the failing step) from then on: it is frozen, while the other envs of the
batch continue bit-identically (everything is elementwise over the batch axis). `EnvState.data` therefore
only ever holds states that passed the check.

Backends (config.impl): "jax" runs MJX's JAX code; "warp" runs MuJoCo Warp's kernels through MJX on the
same `mjx.Model` / `mjx.Data` API. Warp stores the contacts of all envs in one buffer shared by the batch
(config.warp.nconmax per env), so its data template depends on the batch size: `reset` sizes it from the
number of keys; a caller of the pure `init_one` passes `num_envs` (the size of the vmap it runs in).
"""
from __future__ import annotations

import copy
import functools
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from coil_jax.sim import batch_model
from coil_jax.sim import config as config_lib

NU = 8  # 7 joint position targets (rad) + gripper opening (m)


@struct.dataclass
class Scene:
    """Per-env scene data (leading axis E when batched, none for one env).

    qpos: [E, nq] initial joint positions (robot at home, objects slightly above their supports).
    fields: randomised model rows, name -> [E, rows, *row_shape] (batch_model.SceneFields).
    active: [E, S] bool, which object/container slots are in use (S = 0 for the reference scene).
    """

    qpos: jax.Array
    fields: dict
    active: jax.Array


@struct.dataclass
class EnvState:
    """State of one env (or E envs: every leaf gets a leading axis E).

    data: mjx.Data; scene: the env's Scene; nan: bool [] sticky divergence flag; step: int32 [] number of
    control steps taken since reset (not advanced while frozen).
    """

    data: mjx.Data
    scene: Scene
    nan: jax.Array
    step: jax.Array


def apply_solver(mj_model: mujoco.MjModel, config: ml_collections.ConfigDict) -> mujoco.MjModel:
    """Write config.sim_dt and config.solver into a compiled model, in place (returns it).

    MJX's `max_contact_points` / `max_geom_pairs` are <custom> numerics: a compiled model can only change
    the values of ones its MJCF declares (None in the config keeps the scene's own value; -1 = no limit).
    """
    s = config.solver
    # configs saved before `jacobian` existed mean MJX's "auto"
    choice = {"integrator": s.integrator, "solver": s.solver, "cone": s.cone, "jacobian": s.get("jacobian", "auto")}
    for key, allowed in (("integrator", config_lib.INTEGRATORS), ("solver", config_lib.SOLVERS),
                         ("cone", config_lib.CONES), ("jacobian", config_lib.JACOBIANS)):
        if choice[key] not in allowed:
            raise ValueError(f"config.solver.{key}={choice[key]!r} not in {allowed}")
    o = mj_model.opt
    o.timestep = config.sim_dt
    o.integrator = {"euler": mujoco.mjtIntegrator.mjINT_EULER,
                    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
                    "rk4": mujoco.mjtIntegrator.mjINT_RK4}[s.integrator]
    o.solver = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}[s.solver]
    o.cone = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}[s.cone]
    o.jacobian = {"auto": mujoco.mjtJacobian.mjJAC_AUTO, "dense": mujoco.mjtJacobian.mjJAC_DENSE,
                  "sparse": mujoco.mjtJacobian.mjJAC_SPARSE}[choice["jacobian"]]
    o.iterations = int(s.iterations)
    o.ls_iterations = int(s.ls_iterations)
    o.tolerance = float(s.tolerance)
    o.ls_tolerance = float(s.ls_tolerance)
    o.impratio = float(s.impratio)
    bit = int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    o.disableflags = (o.disableflags & ~bit) if s.eulerdamp else (o.disableflags | bit)
    for name in ("max_contact_points", "max_geom_pairs"):
        value = s.get(name)
        if value is None:
            continue
        i = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
        if i < 0:
            raise ValueError(f"config.solver.{name}={value}: the scene's MJCF declares no <numeric "
                             f"name='{name}'>, so it cannot be set after compiling")
        mj_model.numeric_data[mj_model.numeric_adr[i]] = float(value)
    return mj_model


def _warp_model(mj_model: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of the compiled model for MuJoCo Warp, which rejects a disabled mid-phase (the template
    disables it for MuJoCo C, whose compile-time bounding-volume trees the per-env geometry makes stale;
    Warp bounds each env's geoms from its own geom_aabb / geom_rbound rows)."""
    m = copy.deepcopy(mj_model)
    m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_MIDPHASE)
    return m


class Env:
    """The batched environment over one structural template (config.scene: "full" or "reference")."""

    def __init__(self, config: ml_collections.ConfigDict | None = None):
        self.config = config = config if config is not None else config_lib.default_config()
        self.n_substeps = config_lib.n_substeps(config)
        # reset settles with whole control steps, so it reuses the compiled step program
        self.n_settle_ctrl = -(-config_lib.n_settle_steps(config) // self.n_substeps)
        if config.scene == "full":
            from franka_scene import scene as scene_lib

            self._scene_lib = scene_lib
            self.scene_config = scene_lib.SceneConfig(**(config.scene_config.to_dict() if config.get("scene_config") else {}))
            self.mj_model = scene_lib.build_scene_model(self.scene_config)
            self.layout = scene_lib.scene_layout(self.mj_model)
            self.rows = batch_model.field_rows(self.mj_model, self.layout.slot_geom_ids,
                                               self.layout.slot_body_ids)
            self.home_ctrl = np.asarray(self.layout.home_ctrl, np.float32)
            if not np.array_equal(np.asarray(self.layout.robot_qpos_adr[:7]), np.arange(7)):
                raise ValueError("the scene must put the arm joints first (qpos[0:7]); got robot_qpos_adr "
                                 f"{self.layout.robot_qpos_adr}")
        elif config.scene == "reference":
            from franka_scene import reference

            self._scene_lib = None
            self.scene_config = None
            self.mj_model = reference.build_reference_model()
            self.layout = None
            self.rows = batch_model.field_rows(self.mj_model, [], [])
            self.home_ctrl = reference.home_ctrl(self.mj_model).astype(np.float32)
        else:
            raise ValueError(f"config.scene={config.scene!r}: expected 'full' or 'reference'")
        apply_solver(self.mj_model, config)
        if self.mj_model.nu != NU:
            raise ValueError(f"the scene has {self.mj_model.nu} actuators, expected {NU}")
        self.impl = config.get("impl", "jax")  # configs saved before `impl` existed mean MJX's JAX code
        if self.impl not in config_lib.IMPLS:
            raise ValueError(f"config.impl={self.impl!r} not in {config_lib.IMPLS}")
        # mjx_model: MJX's JAX layout, what model_for gives every reader (ray casting, geometry); physics runs
        # on _physics_model, the same for "jax" and a Warp copy (Warp's own field layouts) for "warp"
        self.mjx_model = mjx.put_model(self.mj_model)
        self._physics_model = self.mjx_model
        if self.impl == "warp":
            self._warp_mj_model = _warp_model(self.mj_model)
            self._physics_model = mjx.put_model(self._warp_mj_model, impl="warp")
        self._templates: dict[int, mjx.Data] = {}
        self._data0 = self.data_template(1)
        self._inits: dict[int, Any] = {}
        self.step = jax.jit(jax.vmap(self.step_one))

    def data_template(self, num_envs: int = 1) -> mjx.Data:
        """The un-batched mjx.Data every env starts from. For impl="warp" it holds the batch's shared
        contact buffer, config.warp.nconmax x num_envs contacts; for "jax" num_envs changes nothing."""
        key = num_envs if self.impl == "warp" else 1
        if key not in self._templates:
            if self.impl == "warp":
                w = self.config.warp
                if int(num_envs) < 1 or int(w.nconmax) < 1 or int(w.njmax) < 1:
                    raise ValueError(f"impl='warp' needs num_envs, config.warp.nconmax and config.warp.njmax "
                                     f">= 1, got {num_envs}, {w.nconmax}, {w.njmax}")
                self._templates[key] = mjx.make_data(self._warp_mj_model, impl="warp",
                                                     naconmax=int(w.nconmax) * int(num_envs), njmax=int(w.njmax))
            else:
                self._templates[key] = mjx.make_data(self.mj_model)
        return self._templates[key]

    def init(self, rng: jax.Array, scene: Scene) -> EnvState:
        """Batched `init_one` (jitted): rng [E] keys, scene [E] -> EnvState [E] before settling."""
        key = int(rng.shape[0]) if self.impl == "warp" else 1  # JAX's template is the same for every E
        if key not in self._inits:
            self._inits[key] = jax.jit(jax.vmap(functools.partial(self.init_one, num_envs=key)))
        return self._inits[key](rng, scene)

    def reset(self, rng: jax.Array, scene: Scene) -> EnvState:
        """Batched reset: rng [E] keys (jax.random.split), scene [E] -> settled EnvState [E].

        Same result as vmap(reset_one) but settles with the compiled `step` program (one compile less).
        """
        state = self.init(rng, scene)
        for _ in range(self.n_settle_ctrl):
            state = self.step(state, state.data.ctrl)
        return state.replace(step=jnp.zeros_like(state.step))

    # ------------------------------------------------------------------ host side: scenes
    def scene_from_params(self, params: Any) -> Scene:
        """Scene (device arrays [E, ...]) from a franka_scene.scene.SceneParams batch (full scene only)."""
        if self.config.scene != "full":
            raise ValueError("scene_from_params needs config.scene == 'full'; use sample_scenes for the "
                             "reference scene")
        names = (batch_model.GEOM_FIELDS + batch_model.BODY_FIELDS + batch_model.DERIVED_GEOM_FIELDS
                 + ("body_invweight0", "dof_invweight0"))
        values = {k: getattr(params, k) for k in names if getattr(params, k, None) is not None}
        fields = batch_model.scene_fields(self.mj_model, self.rows, values)
        qpos = np.asarray(params.qpos, dtype=np.float32)
        E = qpos.shape[0]
        if qpos.shape != (E, self.mj_model.nq):
            raise ValueError(f"SceneParams.qpos: expected [E, nq={self.mj_model.nq}], got {list(qpos.shape)}")
        active = np.asarray(params.active, dtype=bool).reshape(E, -1)
        return Scene(qpos=jnp.asarray(qpos), fields={k: jnp.asarray(v) for k, v in fields.items()},
                     active=jnp.asarray(active))

    def sample_scenes(self, seed: int | np.random.Generator, num_envs: int) -> Scene:
        """Sample `num_envs` scenes on the host (numpy) and put them on the device."""
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        if self.config.scene == "full":
            params = self._scene_lib.sample_scenes(self.mj_model, num_envs, rng, self.scene_config)
            return self.scene_from_params(params)
        from franka_scene import reference

        qpos = reference.sample_qpos(self.mj_model, rng, num_envs).astype(np.float32)
        return Scene(qpos=jnp.asarray(qpos), fields={}, active=jnp.zeros((num_envs, 0), bool))

    def c_model(self, scene: Scene, i: int) -> mujoco.MjModel:
        """MuJoCo C model of env i of a batched `scene`: a copy of the template (same solver options) with
        env i's randomised rows written in (for checking against the C engine, rendering)."""
        fields = {k: np.asarray(v[i]) for k, v in scene.fields.items()}
        return batch_model.apply_fields_to_mjmodel(copy.deepcopy(self.mj_model), self.rows, fields)

    # ------------------------------------------------------------------ device side: pure functions
    def model_for(self, scene: Scene) -> mjx.Model:
        """The closed-over template with one env's randomised rows written in (traceable), in MJX's JAX
        layout whatever config.impl: for mjx.ray and geometry reads (it works with either backend's Data)."""
        return batch_model.merge_fields(self.mjx_model, self.rows, scene.fields)

    def _physics_model_for(self, scene: Scene) -> mjx.Model:
        """model_for on the backend's model (Warp's has its own layouts)."""
        if self.impl != "warp":
            return self.model_for(scene)
        fields = scene.fields
        if "geom_aabb" in fields:  # MuJoCo's [rows, 6] is Warp's [rows, 2, 3]
            fields = {**fields, "geom_aabb": fields["geom_aabb"].reshape(fields["geom_aabb"].shape[:-1] + (2, 3))}
        return batch_model.merge_fields(self._physics_model, self.rows, fields)

    def _physics(self, model: mjx.Model, data: mjx.Data, ctrl: jax.Array) -> mjx.Data:
        """n_substeps physics steps towards the control step's targets ctrl [NU] (config.ctrl_interp)."""
        ctrls = config_lib.substep_ctrl(self.config, data.ctrl, ctrl.astype(data.ctrl.dtype))

        # lax.scan keeps one copy of mjx.step in the program whatever the number of substeps.
        def body(d, c):
            return mjx.step(model, d.replace(ctrl=c)), None

        data, _ = jax.lax.scan(body, data, ctrls)
        return data

    def _diverged(self, data: mjx.Data) -> jax.Array:
        finite = (jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
                  & jnp.all(jnp.isfinite(data.qacc)))
        bounded = ((jnp.max(jnp.abs(data.qvel)) < self.config.nan_qvel_limit)
                   & (jnp.max(jnp.abs(data.qacc)) < self.config.nan_qacc_limit))
        return ~(finite & bounded)

    def init_one(self, rng: jax.Array, scene: Scene, num_envs: int = 1) -> EnvState:
        """One env before settling: scene.qpos, zero velocity, ctrl = home (the arm's held target).

        rng: PRNG key; adds config.init_joint_noise (rad, uniform +-, default 0) to the arm's home pose,
        which is then also the held target. scene: un-batched Scene. num_envs: the size of the vmap this
        runs in (sizes impl="warp"'s shared contact buffer; see `data_template`).
        """
        qpos = scene.qpos
        if qpos.shape != (self.mj_model.nq,):
            raise ValueError(f"scene.qpos must have shape [{self.mj_model.nq}] for one env, got "
                             f"{list(qpos.shape)} (use Env.reset for a batch)")
        noise = float(self.config.get("init_joint_noise", 0.0))
        ctrl = jnp.asarray(self.home_ctrl)
        if noise > 0:
            dq = jax.random.uniform(rng, (7,), minval=-noise, maxval=noise)
            qpos = qpos.at[:7].add(dq)
            ctrl = ctrl.at[:7].set(qpos[:7])
        data0 = self.data_template(num_envs)
        data = data0.replace(qpos=qpos.astype(data0.qpos.dtype), qvel=jnp.zeros_like(data0.qvel), ctrl=ctrl)
        return EnvState(data=data, scene=scene, nan=jnp.zeros((), bool), step=jnp.zeros((), jnp.int32))

    def reset_one(self, rng: jax.Array, scene: Scene, num_envs: int = 1) -> EnvState:
        """One env: `init_one`, then settle: n_settle_ctrl control steps holding home (settle_time s).

        Pure (jit/vmap it yourself); the result is valid: objects at rest on their supports.
        """
        state = self.init_one(rng, scene, num_envs)

        def body(st, _):
            return self.step_one(st, st.data.ctrl), None

        state, _ = jax.lax.scan(body, state, None, length=self.n_settle_ctrl)
        return state.replace(step=jnp.zeros_like(state.step))

    def step_one(self, state: EnvState, ctrl: jax.Array) -> EnvState:
        """One env, one control step: ctrl [8] (joint targets rad, gripper opening m) reached over n_substeps
        physics steps from the previous targets (config.ctrl_interp: ramped, or held from the first)."""
        if ctrl.shape != (NU,):
            raise ValueError(f"step_one: ctrl must have shape [{NU}], got {list(ctrl.shape)} "
                             "(use Env.step for a batch)")
        model = self._physics_model_for(state.scene)
        data = self._physics(model, state.data, ctrl)
        nan = state.nan | self._diverged(data)
        # Data.where keeps Warp's batch-shared buffers whole (for JAX it is a where over every leaf)
        data = data.where(nan, state.data)
        return state.replace(data=data, nan=nan, step=state.step + jnp.where(nan, 0, 1).astype(jnp.int32))
