"""The reference scene for benchmarks: the same FR3 arm + gripper with a single cube on a floor plane.

It mirrors MuJoCo Playground's PandaPickCube (`mjx_single_cube.xml` / `mjx_scene.xml`): a 4 cm cube
(friction 1 / 0.03 / 0.003, condim 3, solref 0.01 1) in front of the robot, and the solver settings
timestep 0.005, 5 iterations, 8 line-search iterations, implicitfast, Euler damping off,
`max_contact_points = 12`. The robot is coil-jax's own (franka_scene.robot), so the comparison with the
full scene isolates what the randomised slots cost.

The robot base sits at the world origin (the floor is the support surface, as in Playground).
"""
import warnings

import mujoco
import numpy as np

from franka_scene import robot

CUBE_HALF = 0.02  # m
CUBE_POS = np.array([0.5, 0.0, CUBE_HALF])  # nominal resting position (world)
CUBE_XY_RANGE = 0.1  # +- m around CUBE_POS for sampled initial positions
CUBE_DROP = 0.002  # m above resting height when sampled (reset settles it)
OBJECT_CONTYPE, OBJECT_CONAFFINITY = 8, 1 | 8 | 16

# Playground PandaPickCube solver settings.
TIMESTEP = 0.005
ITERATIONS = 5
LS_ITERATIONS = 8
MAX_CONTACT_POINTS = 12


def build_reference_spec() -> mujoco.MjSpec:
    """MjSpec of the reference scene (robot attached at the origin, floor, body `cube` with a free joint)."""
    spec = mujoco.MjSpec()
    spec.modelname = "coil_reference_cube"
    spec.compiler.autolimits = True
    spec.option.timestep = TIMESTEP
    spec.option.iterations = ITERATIONS
    spec.option.ls_iterations = LS_ITERATIONS
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    spec.add_numeric(name="max_contact_points", data=[MAX_CONTACT_POINTS])
    spec.add_numeric(name="max_geom_pairs", data=[-1])  # declared so a config can set it (-1 = no limit)

    world = spec.worldbody
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2.0, 2.0, 0.05],
                   contype=1, conaffinity=1, rgba=[0.6, 0.6, 0.6, 1.0])
    frame = world.add_frame(pos=[0.0, 0.0, 0.0])
    spec.attach(robot.build_robot_spec(), frame=frame, prefix="")

    cube = world.add_body(name="cube", pos=CUBE_POS.tolist())
    cube.add_freejoint(name="cube_free")
    cube.add_geom(name="cube", type=mujoco.mjtGeom.mjGEOM_BOX, size=[CUBE_HALF] * 3,
                  condim=3, friction=[1.0, 0.03, 0.003], solref=[0.01, 1.0],
                  contype=OBJECT_CONTYPE, conaffinity=OBJECT_CONAFFINITY, rgba=[0.0, 1.0, 0.0, 1.0])
    return spec


def build_reference_model() -> mujoco.MjModel:
    """The compiled reference scene (qpos0 = `home_qpos`)."""
    with warnings.catch_warnings():
        # robot.build_robot_spec() is meant to be attached with an empty prefix (its names stay as is).
        warnings.filterwarnings("ignore", message="Attaching a spec with an empty prefix")
        model = build_reference_spec().compile()
    model.qpos0[:] = home_qpos(model)
    return model


def home_ctrl(mj_model: mujoco.MjModel) -> np.ndarray:
    """[nu] actuator targets holding the home pose with the gripper open."""
    del mj_model  # the actuators are the robot's, in robot.ACTUATOR_NAMES order
    return np.concatenate([robot.HOME_QPOS, [robot.GRIPPER_MAX_OPENING]])


def home_qpos(mj_model: mujoco.MjModel) -> np.ndarray:
    """[nq] robot at HOME_QPOS, gripper open, cube resting at CUBE_POS."""
    q = mj_model.qpos0.copy()
    q[:7] = robot.HOME_QPOS
    q[7:9] = robot.GRIPPER_MAX_OPENING / 2
    adr = mj_model.jnt_qposadr[mj_model.joint("cube_free").id]
    q[adr:adr + 3] = CUBE_POS
    q[adr + 3:adr + 7] = (1.0, 0.0, 0.0, 0.0)
    return q


def sample_qpos(mj_model: mujoco.MjModel, rng: np.random.Generator, num_envs: int) -> np.ndarray:
    """[E, nq] initial qpos: cube at a random xy (+-CUBE_XY_RANGE) and yaw, CUBE_DROP above the floor."""
    q = np.tile(home_qpos(mj_model), (num_envs, 1))
    adr = mj_model.jnt_qposadr[mj_model.joint("cube_free").id]
    q[:, adr:adr + 2] += rng.uniform(-CUBE_XY_RANGE, CUBE_XY_RANGE, size=(num_envs, 2))
    q[:, adr + 2] = CUBE_HALF + CUBE_DROP
    yaw = rng.uniform(-np.pi, np.pi, size=num_envs)
    q[:, adr + 3:adr + 7] = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=-1)
    return q
