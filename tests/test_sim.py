"""coil_jax.sim: batched per-env models, reset/step, MJX vs MuJoCo C, stability, NaN isolation.

Every test shares one compiled `step` per scene (batch E = 2, module-scoped fixtures, persistent cache):
reset settles with that same program, the C comparison and stability runs are sequences of it.
"""
import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from coil_jax.sim import Env, batch_model, default_config, reference_config
from coil_jax.sim.config import n_substeps, substep_ctrl

E = 2

# MJX (float32) vs MuJoCo C (float64) over 50 physics steps with a moving joint target.
JOINT_TOL = 1e-3  # rad
OBJECT_TOL = 1e-3  # m


def _slot_adr(env):
    """[S] qpos addresses of the object/container free joints (the reference scene: the cube)."""
    if env.layout is not None:
        return np.asarray(env.layout.slot_qpos_adr)
    return np.array([env.mj_model.jnt_qposadr[env.mj_model.joint("cube_free").id]])


def _slot_dof(env):
    if env.layout is not None:
        return np.asarray(env.layout.slot_dof_adr)
    return np.array([env.mj_model.jnt_dofadr[env.mj_model.joint("cube_free").id]])


def _active(env, scene):
    if env.layout is not None:
        return np.asarray(scene.active)
    return np.ones((scene.qpos.shape[0], 1), bool)


_SETUPS = {}


def _setup(name):
    """(env, scene, settled state) per scene, built once per test session (one compiled step each)."""
    if name not in _SETUPS:
        env = Env(default_config() if name == "full" else reference_config())
        scene = env.sample_scenes(0, E)
        state = env.reset(jax.random.split(jax.random.key(0), E), scene)
        _SETUPS[name] = (env, scene, jax.block_until_ready(state))
    return _SETUPS[name]


@pytest.fixture(scope="module", params=["full", "reference"])
def setup(request):
    return _setup(request.param)


@pytest.fixture(scope="module")
def full_setup():
    return _setup("full")


# ---------------------------------------------------------------- host-side model fields (no compile)

def test_apply_solver_writes_config_and_names_bad_fields():
    from coil_jax.sim.env import apply_solver
    from franka_scene import reference

    cfg = default_config()
    cfg.sim_dt, cfg.solver.iterations, cfg.solver.jacobian, cfg.solver.max_geom_pairs = 0.004, 7, "sparse", 5
    m = apply_solver(reference.build_reference_model(), cfg)
    assert m.opt.timestep == 0.004 and m.opt.iterations == 7
    assert m.opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP  # eulerdamp False
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_NUMERIC, "max_geom_pairs")
    assert m.numeric_data[m.numeric_adr[i]] == 5
    del cfg.solver["jacobian"]  # a config saved before the option existed: MJX's auto
    assert apply_solver(reference.build_reference_model(), cfg).opt.jacobian == mujoco.mjtJacobian.mjJAC_AUTO
    cfg.solver.cone = "round"
    with pytest.raises(ValueError, match=r"config.solver.cone='round' not in"):
        apply_solver(reference.build_reference_model(), cfg)


def test_substep_ctrl_ramps_or_holds():
    """linear: substep i of n gets prev + (i+1)/n (target - prev), ending on the target; hold: the target
    throughout; numpy and jax give the same; a bad name or a saved config without the key behave as named."""
    cfg = default_config()
    n = n_substeps(cfg)
    prev, target = np.linspace(-1, 1, 8), np.linspace(2, 0, 8)
    want = np.stack([prev + (i + 1) / n * (target - prev) for i in range(n)])
    got = substep_ctrl(cfg, prev, target)
    assert isinstance(got, np.ndarray) and got.shape == (n, 8)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(substep_ctrl(cfg, jnp.asarray(prev, jnp.float32),
                                                       jnp.asarray(target, jnp.float32))), want, atol=1e-6)
    cfg.ctrl_interp = "hold"
    np.testing.assert_array_equal(substep_ctrl(cfg, prev, target), np.tile(target, (n, 1)))
    del cfg["ctrl_interp"]  # configs saved before the option held the targets
    np.testing.assert_array_equal(substep_ctrl(cfg, prev, target), np.tile(target, (n, 1)))
    cfg.ctrl_interp = "cubic"
    with pytest.raises(ValueError, match=r"config.ctrl_interp='cubic' not in \('linear', 'hold'\)"):
        substep_ctrl(cfg, prev, target)


def test_rbound_aabb_match_mujoco_compiler():
    xml = """<mujoco><worldbody><body><freejoint/>
      <geom type="box" size=".03 .02 .05"/><geom type="capsule" size=".02 .04"/>
      <geom type="sphere" size=".03"/><geom type="cylinder" size=".02 .06"/>
      <geom type="ellipsoid" size=".01 .02 .04"/></body></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    rbound, aabb = batch_model.rbound_aabb(m.geom_type, m.geom_size)
    np.testing.assert_allclose(rbound, m.geom_rbound, rtol=1e-6)
    np.testing.assert_allclose(aabb, m.geom_aabb, rtol=1e-6, atol=1e-12)


def test_scene_fields_derive_like_mujoco():
    """Derived fields (subtree mass, invweight0 from mj_setConst, rbound) follow the sampled masses/sizes."""
    env = Env(default_config())
    params = env._scene_lib.sample_scenes(env.mj_model, E, np.random.default_rng(3), env.scene_config)
    values = {k: getattr(params, k) for k in batch_model.GEOM_FIELDS + batch_model.BODY_FIELDS}
    ours = batch_model.scene_fields(env.mj_model, env.rows, values)  # computes everything itself
    np.testing.assert_allclose(ours["geom_rbound"], params.geom_rbound, rtol=1e-5)
    np.testing.assert_allclose(ours["geom_aabb"], params.geom_aabb, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(ours["body_invweight0"], params.body_invweight0, rtol=1e-4)
    np.testing.assert_allclose(ours["dof_invweight0"], params.dof_invweight0.reshape(E, -1), rtol=1e-4)
    for i in range(E):
        m = batch_model.apply_fields_to_mjmodel(copy.deepcopy(env.mj_model), env.rows, ours, i)
        d = mujoco.MjData(m)
        mujoco.mj_setConst(m, d)
        np.testing.assert_allclose(ours["body_subtreemass"][i], m.body_subtreemass[env.rows.subtree], rtol=1e-5)
    with pytest.raises(ValueError, match="geom_size: expected shape"):
        batch_model.scene_fields(env.mj_model, env.rows, {**values, "geom_size": values["geom_size"][:, :3]})


def test_batched_model_equals_merged_template():
    """batched_model's (model, in_axes) vmap gives the same per-env model as merging into the template."""
    env = Env(reference_config())
    full = Env(default_config())
    scene = full.sample_scenes(1, E)
    model, in_axes = batch_model.batched_model(full.mjx_model, full.rows, scene.fields)
    assert in_axes.geom_size == 0 and in_axes.body_mass == 0 and in_axes.dof_damping is None
    assert len(jax.tree_util.tree_leaves(in_axes)) == len(scene.fields)  # only the randomised fields map
    assert model.geom_size.shape == (E, full.mj_model.ngeom, 3)
    merged = jax.vmap(full.model_for)(scene)
    per_env = jax.vmap(lambda m: m.geom_size, in_axes=(in_axes,))(model)
    np.testing.assert_array_equal(np.asarray(per_env), np.asarray(merged.geom_size))
    for k in scene.fields:
        np.testing.assert_array_equal(np.asarray(getattr(model, k)), np.asarray(getattr(merged, k)))
    # robot rows keep the template's values; slot rows differ between envs
    robot_geoms = np.setdiff1d(np.arange(full.mj_model.ngeom), full.rows.geom)
    np.testing.assert_array_equal(
        np.asarray(model.geom_size)[:, robot_geoms],
        np.broadcast_to(full.mj_model.geom_size[robot_geoms].astype(np.float32), (E, len(robot_geoms), 3)))
    assert not np.allclose(np.asarray(model.geom_size)[0, full.rows.geom], np.asarray(model.geom_size)[1, full.rows.geom])
    assert env.rows.geom.size == 0  # the reference scene randomises only the cube's initial pose


# ---------------------------------------------------------------- reset / step (one compiled step per scene)

def test_reset_shapes_and_distinct_scenes(setup):
    env, scene, state = setup
    nq, nv = env.mj_model.nq, env.mj_model.nv
    assert state.data.qpos.shape == (E, nq) and state.data.qvel.shape == (E, nv)
    assert state.data.ctrl.shape == (E, 8)
    assert state.nan.shape == (E,) and not bool(state.nan.any())
    assert np.all(np.asarray(state.step) == 0)
    assert np.isfinite(np.asarray(state.data.qpos)).all() and np.isfinite(np.asarray(state.data.qvel)).all()
    adr = _slot_adr(env)
    pos = np.stack([np.asarray(state.data.qpos)[:, a:a + 3] for a in adr], axis=1)  # [E, S, 3]
    assert not np.allclose(pos[0], pos[1], atol=1e-3), "both envs start from the same placement"
    if env.layout is not None:
        g = np.asarray(scene.fields["geom_size"])
        assert not np.allclose(g[0], g[1]), "both envs got the same geometry"


def test_reset_is_settled(setup):
    """After reset: no penetration deeper than 1 mm (checked by MuJoCo C), every active object at rest."""
    env, scene, state = setup
    qvel = np.asarray(state.data.qvel)
    active = _active(env, scene)
    for i in range(E):
        m = env.c_model(scene, i)
        d = mujoco.MjData(m)
        d.qpos[:] = np.asarray(state.data.qpos[i])
        mujoco.mj_forward(m, d)
        dist = np.array([d.contact[k].dist for k in range(d.ncon)])
        assert d.ncon > 0 and dist.min() > -1e-3, f"env {i}: penetration {-dist.min():.4f} m"
        for s, dof in enumerate(_slot_dof(env)):
            if active[i, s]:
                v = qvel[i, dof:dof + 6]
                assert np.linalg.norm(v[:3]) < 0.01 and np.linalg.norm(v[3:]) < 0.1, (i, s, v)


def test_step_advances(setup):
    env, scene, state = setup
    ctrl = jnp.tile(jnp.asarray(env.home_ctrl), (E, 1)).at[:, 0].add(0.2)
    s2 = env.step(env.step(state, ctrl), ctrl)
    assert np.all(np.asarray(s2.step) == 2) and not bool(s2.nan.any())
    assert s2.data.qpos.shape == state.data.qpos.shape
    np.testing.assert_allclose(np.asarray(s2.data.time - state.data.time), 2 * env.config.ctrl_dt, rtol=1e-4)
    assert np.all(np.asarray(s2.data.qpos[:, 0] - state.data.qpos[:, 0]) > 0.02), "joint 1 did not follow its target"
    with pytest.raises(ValueError, match="ctrl must have shape"):
        env.step_one(jax.tree_util.tree_map(lambda x: x[0], state), jnp.zeros(7))


def test_mjx_matches_mujoco_c(setup):
    """50 physics steps (5 control steps) with a moving arm target: MJX vs C within JOINT_TOL / OBJECT_TOL.

    The target ramps 0.01 rad per control step, so no actuator reaches its forcerange: when a position
    actuator saturates, MuJoCo C drops its kv term from the implicitfast derivative and MJX
    (derivative.deriv_smooth_vel) does not, so the engines legitimately differ there.
    """
    env, scene, state = setup
    n_ctrl = 5
    base = np.asarray(env.home_ctrl)
    ctrls = []
    for k in range(n_ctrl):
        c = base.copy()
        c[[0, 1, 3]] += np.array([0.01, 0.01, -0.01]) * (k + 1)
        ctrls.append(c)
    mjx_q = []
    st = state
    for c in ctrls:
        st = env.step(st, jnp.tile(jnp.asarray(c, jnp.float32), (E, 1)))
        mjx_q.append(np.asarray(st.data.qpos))
    adr = _slot_adr(env)
    for i in range(E):
        m = env.c_model(scene, i)
        d = mujoco.MjData(m)
        d.qpos[:] = np.asarray(state.data.qpos[i])
        d.qvel[:] = np.asarray(state.data.qvel[i])
        d.qacc_warmstart[:] = np.asarray(state.data.qacc_warmstart[i])
        d.time = float(state.data.time[i])
        d.ctrl[:] = np.asarray(state.data.ctrl[i])
        for k, c in enumerate(ctrls):
            for cs in substep_ctrl(env.config, d.ctrl.copy(), c.astype(np.float64)):
                d.ctrl[:] = cs
                mujoco.mj_step(m, d)
            q_mjx = mjx_q[k][i]
            joint_err = np.abs(q_mjx[:7] - d.qpos[:7]).max()
            obj_err = max(np.abs(q_mjx[a:a + 3] - d.qpos[a:a + 3]).max() for a in adr)
            assert joint_err < JOINT_TOL, f"env {i} ctrl step {k}: joint error {joint_err:.2e} rad"
            assert obj_err < OBJECT_TOL, f"env {i} ctrl step {k}: object error {obj_err:.2e} m"
        assert np.abs(d.qpos[0] - state.data.qpos[i, 0]) > 0.03  # the arm really moved


def test_resample_scenes_without_recompiling(setup):
    env, _, state = setup
    n_before = env.step._cache_size()
    scene2 = env.sample_scenes(7, E)
    st2 = env.reset(jax.random.split(jax.random.key(1), E), scene2)
    assert env.step._cache_size() == n_before
    assert not np.allclose(np.asarray(st2.data.qpos), np.asarray(state.data.qpos))
    assert not bool(st2.nan.any())


def test_resting_objects_stay_put(full_setup):
    """1000 physics steps of a settled scene: every active object within 2 mm of where it settled, the
    parked (weightless, untouched) slots within 0.1 mm of their parking spot, no NaN."""
    env, scene, state = full_setup
    ctrl = jnp.asarray(state.data.ctrl)
    st = state
    for _ in range(1000 // env.n_substeps):
        st = env.step(st, ctrl)
    assert not bool(st.nan.any())
    active = np.asarray(scene.active)
    q0, q1 = np.asarray(state.data.qpos), np.asarray(st.data.qpos)
    for i in range(E):
        for s, a in enumerate(env.layout.slot_qpos_adr):
            drift = np.linalg.norm(q1[i, a:a + 3] - q0[i, a:a + 3])
            if active[i, s]:
                assert drift < 2e-3, f"env {i} slot {s} drifted {drift * 1e3:.2f} mm"
            else:
                assert drift < 1e-4 and q1[i, a + 2] > 1.5, f"env {i} parked slot {s} moved {drift * 1e3:.3f} mm"


def test_nan_in_one_env_is_flagged_and_isolated(full_setup):
    env, _, state = full_setup
    ctrl = jnp.tile(jnp.asarray(env.home_ctrl), (E, 1)).at[:, 1].add(0.1)
    clean = env.step(state, ctrl)
    bad_ctrl = ctrl.at[0, 2].set(jnp.nan)
    bad = env.step(state, bad_ctrl)
    assert bool(bad.nan[0]) and not bool(bad.nan[1])
    # env 0 frozen at its last good state, env 1 bit-identical to the clean run
    for leaf_old, leaf_bad, leaf_clean in zip(jax.tree_util.tree_leaves(state.data),
                                              jax.tree_util.tree_leaves(bad.data),
                                              jax.tree_util.tree_leaves(clean.data)):
        np.testing.assert_array_equal(np.asarray(leaf_bad[0]), np.asarray(leaf_old[0]))
        np.testing.assert_array_equal(np.asarray(leaf_bad[1]), np.asarray(leaf_clean[1]))
    assert int(bad.step[0]) == 0 and int(bad.step[1]) == 1
    # sticky: a clean control afterwards keeps env 0 flagged and frozen, env 1 keeps matching
    bad2, clean2 = env.step(bad, ctrl), env.step(clean, ctrl)
    assert bool(bad2.nan[0]) and not bool(bad2.nan[1])
    np.testing.assert_array_equal(np.asarray(bad2.data.qpos[0]), np.asarray(state.data.qpos[0]))
    np.testing.assert_array_equal(np.asarray(bad2.data.qpos[1]), np.asarray(clean2.data.qpos[1]))


def test_impl_is_checked():
    cfg = reference_config()
    cfg.impl = "bullet"
    with pytest.raises(ValueError, match=r"config.impl='bullet' not in \('jax', 'warp'\)"):
        Env(cfg)


def test_warp_matches_jax(full_setup):
    """impl="warp" (MuJoCo Warp's kernels, here on the CPU) on the same E distinct scenes as the JAX env,
    each reset by its own backend: 5 control steps of a moving arm agree within JOINT_TOL / OBJECT_TOL; the
    batch-shared contact buffer is sized nconmax x E and holds every contact (none dropped)."""
    pytest.importorskip("warp", reason="MuJoCo Warp needs warp-lang: pip install 'coil-jax[warp]'")
    env, scene, state = full_setup
    cfg = default_config()
    cfg.impl = "warp"
    wenv = Env(cfg)
    wstate = wenv.reset(jax.random.split(jax.random.key(0), E), scene)
    assert wstate.data._impl.contact__dist.shape[-1] == cfg.warp.nconmax * E
    adr = _slot_adr(env)
    q0 = np.asarray(wstate.data.qpos)
    for k in range(5):
        ctrl = jnp.tile(jnp.asarray(env.home_ctrl), (E, 1)).at[:, [0, 1, 3]].add(0.01 * (k + 1))
        state, wstate = env.step(state, ctrl), wenv.step(wstate, ctrl)
        q, wq = np.asarray(state.data.qpos), np.asarray(wstate.data.qpos)
        assert np.abs(q[:, :7] - wq[:, :7]).max() < JOINT_TOL, f"ctrl step {k}"
        obj = max(np.abs(q[:, a:a + 3] - wq[:, a:a + 3]).max() for a in adr)
        assert obj < OBJECT_TOL, f"ctrl step {k}: object error {obj:.2e} m"
    assert not bool(wstate.nan.any()) and np.all(np.asarray(wstate.step) == 5)
    assert int(np.asarray(wstate.data._impl.nacon).max()) < cfg.warp.nconmax * E
    assert np.all(np.asarray(wstate.data.qpos[:, 0]) - q0[:, 0] > 0.03)  # the arm really moved
