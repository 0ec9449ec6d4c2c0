"""Environment configuration (ml_collections).

`default_config()` is the full randomised scene; `reference_config()` is the benchmark's reference scene
(the same arm with one cube, MuJoCo Playground PandaPickCube solver settings). Both use the Playground
solver settings (timestep 0.005, 5 Newton iterations, 8 line-search iterations, implicitfast, Euler
damping off), so the two scenes differ only in their geometry when benchmarked.
"""
import jax.numpy as jnp
import ml_collections
import numpy as np

# Integrator / solver / cone names accepted in the config, mapped to mujoco enums in `apply_solver`.
INTEGRATORS = ("euler", "implicitfast", "rk4")
SOLVERS = ("newton", "cg")
CONES = ("pyramidal", "elliptic")
JACOBIANS = ("auto", "dense", "sparse")
CTRL_INTERPS = ("linear", "hold")  # targets across a control step's substeps (default_config's ctrl_interp)
LEGACY_CTRL_INTERP = "hold"  # what a config, dataset or checkpoint saved before ctrl_interp existed ran
IMPLS = ("jax", "warp")  # MJX's backends that run on the device: its JAX code, or MuJoCo Warp's kernels


def default_config() -> ml_collections.ConfigDict:
    """Config of the full randomised scene (franka_scene.scene with N_OBJ object and N_CONT container slots)."""
    c = ml_collections.ConfigDict()
    c.scene = "full"  # "full" (franka_scene.scene) or "reference" (franka_scene.reference)
    c.ctrl_dt = 0.05  # s per env.step (control rate 20 Hz)
    c.sim_dt = 0.005  # s per physics step; substeps = ctrl_dt / sim_dt (must divide exactly)
    # How a control step's targets reach the substeps (CTRL_INTERPS). "linear" ramps from the previous
    # targets to the new ones across the substeps, like the Franka's 1 kHz controller interpolating a 20 Hz
    # command: a held step of up to QD_MAX * ctrl_dt (0.13 rad) at kp 4,500 asks for ~590 N.m, far past the
    # 87 N.m limit, and a torque-clamped actuator is integrated differently by MJX's JAX code (it keeps
    # the damping derivative) than by MuJoCo C and Warp (docs/RESULTS.md, section 5, bench-collect). "hold": the step's
    # targets from its first substep on (configs saved before this option existed).
    c.ctrl_interp = "linear"
    # Passed to franka_scene.scene.build_scene_model(scene_config) when scene == "full"; None = its defaults.
    c.scene_config = ml_collections.ConfigDict()  # fields of franka_scene.scene.SceneConfig to override

    # MJX implementation. "jax": MJX's JAX backend (CPU, GPU; the default, what the tests and the collector
    # run). "warp": MuJoCo Warp's kernels through MJX (NVIDIA GPUs; also the CPU, slowly, for checking);
    # needs `pip install 'coil-jax[warp]'` (warp-lang). Warp keeps only the contacts and constraint rows
    # that exist, in buffers sized by c.warp; JAX allocates every candidate's (max_contact_points below).
    c.impl = "jax"
    c.warp = ml_collections.ConfigDict()
    c.warp.nconmax = 64  # contacts per env: Warp's contact buffer holds nconmax x batch size
    c.warp.njmax = 400  # constraint rows per env

    c.solver = ml_collections.ConfigDict()
    c.solver.integrator = "implicitfast"
    c.solver.solver = "newton"
    c.solver.cone = "pyramidal"
    # mass matrix / constraint Jacobian layout; MJX's "auto" is dense below nv = 60 (except on TPU)
    c.solver.jacobian = "auto"
    c.solver.iterations = 5
    c.solver.ls_iterations = 8
    c.solver.tolerance = 1e-8
    c.solver.ls_tolerance = 0.01
    c.solver.impratio = 1.0
    c.solver.eulerdamp = False  # Playground disables it: implicitfast already integrates joint damping
    # MJX-only limits, the model's <custom> numerics (-1 = unlimited, None = keep the scene's own value:
    # franka_scene.scene.SceneConfig's for the full scene, 12 / unlimited for the reference). MJX evaluates
    # every candidate pair every step; max_geom_pairs keeps the nearest pairs per collision function and
    # max_contact_points the deepest contacts per condim, so together they set MJX's cost.
    # Full-scene values from the H100 sweep at E = 4096 (benchmarks/bench_sim.py --variant): 64 / 40 ran
    # at 0.18x the reference, 32 / 16 at 0.31x with the same resting-object drift and no NaN; 24 / 12 let
    # resting objects slide (41 mm). nefc (set by max_contact_points) dominates. With the parked slots
    # floating out of the way (franka_scene.scene.SceneConfig.parking) the nearest 8 pairs per collision
    # function cover every real contact of a 5-object scene, so 16 -> 8 (docs/RESULTS.md, bench-sim).
    c.solver.max_contact_points = 32
    c.solver.max_geom_pairs = 8

    # reset: hold the arm at home and run physics for this long (on device) so objects come to rest.
    c.settle_time = 0.6  # s
    c.init_joint_noise = 0.0  # rad, uniform +- noise on the arm's home pose at reset (drawn from reset's rng)

    # NaN / divergence guard, checked after every control step per env.
    c.nan_qvel_limit = 1e3  # |qvel| above this (rad/s or m/s) counts as divergence
    c.nan_qacc_limit = 1e7  # |qacc| above this counts as divergence
    return c


def reference_config() -> ml_collections.ConfigDict:
    """The reference scene: arm + one cube on the table, Playground PandaPickCube settings."""
    c = default_config()
    c.scene = "reference"
    c.solver.max_contact_points = 12  # PandaPickCube's <numeric name="max_contact_points" data="12"/>
    c.solver.max_geom_pairs = -1
    return c


def n_substeps(config: ml_collections.ConfigDict) -> int:
    """Physics steps per control step; raises if ctrl_dt is not a whole multiple of sim_dt."""
    n = round(config.ctrl_dt / config.sim_dt)
    if n < 1 or abs(n * config.sim_dt - config.ctrl_dt) > 1e-9:
        raise ValueError(f"config.ctrl_dt={config.ctrl_dt} must be a positive whole multiple of "
                         f"config.sim_dt={config.sim_dt}")
    return n


def substep_ctrl(config: ml_collections.ConfigDict, prev, target):
    """Actuator targets of each physics substep of one control step -> [n_substeps, *target.shape].

    prev: the targets held before the step (data.ctrl); target: the step's new targets. "linear" reaches
    `target` at the last substep; "hold" applies it from the first. numpy in, numpy out (the MuJoCo C
    replays); jax arrays give jax arrays (the MJX step), so both engines share this one rule.
    """
    interp = config.get("ctrl_interp", LEGACY_CTRL_INTERP)
    if interp not in CTRL_INTERPS:
        raise ValueError(f"config.ctrl_interp={interp!r} not in {CTRL_INTERPS}")
    xp = np if isinstance(target, np.ndarray) and isinstance(prev, np.ndarray) else jnp
    n = n_substeps(config)
    if interp == "hold":
        return xp.broadcast_to(target, (n,) + tuple(target.shape))
    frac = xp.arange(1, n + 1, dtype=target.dtype) / n
    return prev + frac.reshape((n,) + (1,) * target.ndim) * (target - prev)


def n_settle_steps(config: ml_collections.ConfigDict) -> int:
    """Physics steps run by reset to settle the scene (settle_time / sim_dt, rounded)."""
    return max(0, round(config.settle_time / config.sim_dt))
