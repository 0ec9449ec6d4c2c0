"""Slot scene, sampler and cameras: structure, validity after settling, statistics, camera conventions."""
import copy

import mujoco
import numpy as np
import pytest

from franka_scene import assets as A
from franka_scene import cameras as C
from franka_scene import scene as S


@pytest.fixture(scope="module")
def model():
    return S.build_scene_model()


@pytest.fixture(scope="module")
def layout(model):
    return S.scene_layout(model)


@pytest.fixture(scope="module")
def scenes(model):
    return S.sample_scenes(model, 20, np.random.default_rng(123))


def test_model_structure_and_options(model, layout):
    cfg = S.SceneConfig()
    assert model.opt.timestep == cfg.timestep
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert model.opt.iterations == cfg.iterations and model.opt.ls_iterations == cfg.ls_iterations
    for name, value in (("max_contact_points", cfg.max_contact_points), ("max_geom_pairs", cfg.max_geom_pairs)):
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
        assert i >= 0 and model.numeric_data[model.numeric_adr[i]] == value
    assert (model.geom_matid >= 0).all(), "mjx.ray needs a material on every geom"
    # the robot base sits at BASE_POS on the table top
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    assert np.allclose(d.xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "fr3_link0")], S.BASE_POS)
    table = layout.table_geom_id
    assert model.geom_type[table] == mujoco.mjtGeom.mjGEOM_PLANE  # SceneConfig.table_collision = "plane"
    assert np.isclose(d.geom_xpos[table][2], S.TABLE_Z)
    box = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table_body")  # visual only, top flush
    assert np.isclose(d.geom_xpos[box][2] + model.geom_size[box][2], S.TABLE_Z)
    assert model.geom_contype[box] == 0 and model.geom_conaffinity[box] == 0
    # slots: names, types, free joints
    for i in range(S.N_OBJ):
        box, cap = layout.obj_geom_ids[i]
        assert model.geom(box).name == f"obj{i}_box" and model.geom_type[box] == mujoco.mjtGeom.mjGEOM_BOX
        assert model.geom(cap).name == f"obj{i}_cap" and model.geom_type[cap] == mujoco.mjtGeom.mjGEOM_CAPSULE
    for j in range(S.N_CONT):
        assert all(model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX for g in layout.cont_geom_ids[j])
    for s, b in enumerate(layout.slot_body_ids):
        jnt = model.body_jntadr[b]
        assert model.jnt_type[jnt] == mujoco.mjtJoint.mjJNT_FREE and model.jnt_qposadr[jnt] == layout.slot_qpos_adr[s]
    # per-env geometry must not be compiled away as "same frame as the body / inertia"
    assert (model.geom_sameframe[layout.slot_geom_ids] == 0).all()
    assert (model.body_sameframe[layout.slot_body_ids] == 0).all()


def test_geom_pairs_and_exclusions(model, layout):
    counts = S.geom_pair_count(model)
    assert counts["evaluated"] <= counts["total"]
    from mujoco.mjx._src import collision_driver
    pairs = {(g1, g2) for g1, g2, _ in collision_driver.geom_pairs(model)} | \
            {(g2, g1) for g1, g2, _ in collision_driver.geom_pairs(model)}
    cont = set(layout.cont_geom_ids.ravel().tolist())
    obj = set(layout.obj_geom_ids.ravel().tolist())
    arm = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"fr3_link{i}_col") for i in range(8)}
    assert not any(a in cont and b in cont for a, b in pairs), "containers must not collide with each other"
    assert not any(a in arm and b in obj for a, b in pairs), "the arm links never touch objects"
    assert not any(a == layout.floor_geom_id and b not in cont | obj for a, b in pairs)
    # everything that matters is there: objects with the table, each other, containers and the pads
    pad = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "left_pad")
    for g in obj:
        assert (g, layout.table_geom_id) in pairs and (g, pad) in pairs
        assert all((g, c) in pairs for c in cont)
    assert counts["total"] == len(pairs) // 2


def test_scene_counts_and_placement(model, layout, scenes):
    p = scenes
    E = p.num_envs
    assert p.qpos.shape == (E, model.nq) and p.geom_size.shape == (E, S.N_SLOT_GEOMS, 3)
    assert p.surface_points.shape == (E, S.N_SLOT, S.SceneConfig().num_surface_points, 3)
    for e in range(E):
        n_obj, n_cont = p.active[e, :S.N_OBJ].sum(), p.active[e, S.N_OBJ:].sum()
        assert 1 <= n_obj <= 5 and 0 <= n_cont <= 2
        # slots fill in order; inactive slots are marked and parked
        assert p.active[e, :n_obj].all() and p.active[e, S.N_OBJ:S.N_OBJ + n_cont].all()
        assert ((p.asset_kind[e] >= 0) == p.active[e]).all()
        assert p.is_tool[e].sum() <= S.SceneConfig().max_tools
        for s in range(S.N_SLOT):
            pos = p.qpos[e, layout.slot_qpos_adr[s]:layout.slot_qpos_adr[s] + 3]
            if not p.active[e, s]:
                # parked out of reach (SceneConfig.parking = "float") and weightless
                assert pos[2] > S.TABLE_Z + 1.5 and p.body_gravcomp[e, s] == 1.0
                continue
            assert p.body_gravcomp[e, s] == 0.0
            kind = A.KIND_NAMES[p.asset_kind[e, s]]
            assert A.KINDS[kind].split == "train"
            assert A.KINDS[kind].category == ("container" if s >= S.N_OBJ else "object") or \
                (s < S.N_OBJ and A.KINDS[kind].category == "tool")
            assert S.TABLE_X[0] < pos[0] < S.TABLE_X[1] and S.TABLE_Y[0] < pos[1] < S.TABLE_Y[1]
            assert pos[2] > S.TABLE_Z
            sup = p.support[e, s]
            if sup >= 0:
                assert p.active[e, S.N_OBJ + sup]
    # two envs get different geometry
    assert not np.allclose(p.geom_size[0], p.geom_size[1])


def _world_points(p, e, s, layout, qpos):
    a = layout.slot_qpos_adr[s]
    rot = A.quat_to_mat(qpos[a + 3:a + 7])
    return p.surface_points[e, s] @ rot.T + qpos[a:a + 3]


HOLD_TIME = 5.0  # s (1000 physics steps) after settling: resting objects must stay within 2 mm


def test_scenes_settle_without_penetration(model, layout, scenes):
    d = mujoco.MjData(model)
    for e in range(scenes.num_envs):
        rep = S.settle_check(model, d, scenes, e, layout, hold_time=HOLD_TIME)
        assert rep.max_penetration < 1e-3, f"env {e}: penetration {rep.max_penetration:.4f} m"
        assert rep.max_lin_speed < 0.01 and rep.max_ang_speed < 0.1, f"env {e}: still moving {rep}"
        assert rep.max_drift < 2e-3, f"env {e}: drifted {rep.max_drift * 1e3:.2f} mm after settling"
        assert rep.ok
        # everything active stays on the table, objects inside their container's footprint
        for s in np.nonzero(scenes.active[e])[0]:
            pts = _world_points(scenes, e, s, layout, d.qpos)
            assert pts[:, 2].min() > S.TABLE_Z - 1e-3
            assert (pts[:, 0] > S.TABLE_X[0]).all() and (pts[:, 0] < S.TABLE_X[1]).all()
            assert (np.abs(pts[:, 1]) < S.TABLE_Y[1]).all()
            j = scenes.support[e, s]
            if s < S.N_OBJ and j >= 0:
                c = S.N_OBJ + j
                ca = layout.slot_qpos_adr[c]
                rot = A.quat_to_mat(d.qpos[ca + 3:ca + 7])
                local = (pts - d.qpos[ca:ca + 3]) @ rot
                lo = scenes.interior_center[e, c] - scenes.interior_half[e, c]
                hi = scenes.interior_center[e, c] + scenes.interior_half[e, c]
                assert (local[:, :2] > lo[:2] - 2e-3).all() and (local[:, :2] < hi[:2] + 2e-3).all()
                assert local[:, 2].min() > lo[2] - 1e-3


def test_sampling_statistics(model):
    cfg = S.SceneConfig(num_surface_points=4)
    p = S.sample_scenes(model, 200, np.random.default_rng(7), cfg)
    n_cont = p.active[:, S.N_OBJ:].sum(1)
    n_obj = p.active[:, :S.N_OBJ].sum(1)
    # uniform counts: each value appears with frequency near 1/3 (containers) and 1/5 (objects)
    for k in range(3):
        assert abs(np.mean(n_cont == k) - 1 / 3) < 0.09
    for k in range(1, 6):
        assert abs(np.mean(n_obj == k) - 1 / 5) < 0.08
    # objects in scenes with containers: inside one with p = 0.4 (binomial sd ~0.025 for ~400 objects)
    with_cont = n_cont > 0
    sup = p.support[with_cont][:, :S.N_OBJ]
    act = p.active[with_cont][:, :S.N_OBJ]
    frac = np.mean(sup[act] >= 0)
    assert abs(frac - 0.4) < 0.07, frac
    assert (p.support[~with_cont][:, :S.N_OBJ][p.active[~with_cont][:, :S.N_OBJ]] == -1).all()
    # the held-out split only draws evaluation kinds
    ev = S.sample_scenes(model, 10, np.random.default_rng(8), S.SceneConfig(split="eval", num_surface_points=4))
    kinds = {A.KIND_NAMES[k] for k in ev.asset_kind[ev.active]}
    assert kinds <= set(A.EVAL_KINDS) and "carrot" in kinds


@pytest.mark.filterwarnings("ignore:Attaching a spec with an empty prefix")
def test_sampler_pool_equals_sampling_in_process(model):
    """SceneSamplerPool (spawned workers, contiguous runs of SURFACE_BLOCK-env blocks) gives every field of
    sample_scenes' SceneParams exactly; 2.5 blocks over 2 workers gives chunks of 2 blocks and half a block."""
    E = 5 * S.SURFACE_BLOCK // 2
    ref = S.sample_scenes(model, E, np.random.default_rng(11))
    pool = S.SceneSamplerPool(S.SceneConfig(), 2)
    try:
        got = pool.sample(E, np.random.default_rng(11))
    finally:
        pool.close()
    assert got.seed.shape == (E,) and len(set(got.seed.tolist())) == E
    for f in S.fields(S.SceneParams):
        np.testing.assert_array_equal(getattr(got, f.name), getattr(ref, f.name), err_msg=f.name)
    # and the scenes are each env's own: the last block alone, from its seeds, gives the same rows
    tail = S.sample_scenes_from_seeds(model, ref.seed[2 * S.SURFACE_BLOCK:])
    np.testing.assert_array_equal(tail.surface_points, ref.surface_points[2 * S.SURFACE_BLOCK:])
    with pytest.raises(ValueError, match="seeds must be a non-empty 1-D"):
        S.sample_scenes_from_seeds(model, np.zeros((2, 2), np.int64))


def test_apply_scene_writes_fields_consistently(model, layout, scenes):
    m = S.build_scene_model()
    d = mujoco.MjData(m)
    e = 3
    S.apply_scene(m, d, scenes, e, layout)
    g, b = layout.slot_geom_ids, layout.slot_body_ids
    assert np.allclose(m.geom_size[g], scenes.geom_size[e]) and np.allclose(m.body_mass[b], scenes.body_mass[e])
    assert np.allclose(d.qpos, scenes.qpos[e])
    # rbound / aabb / invweight agree with what MuJoCo's compiler derives for the same geometry and masses
    spec = S.build_scene_spec()
    for k, gid in enumerate(g):
        gs = spec.geom(m.geom(gid).name)
        gs.size, gs.pos, gs.quat = scenes.geom_size[e, k], scenes.geom_pos[e, k], scenes.geom_quat[e, k]
    for k, bid in enumerate(b):
        bs = spec.body(m.body(bid).name)
        bs.mass, bs.inertia = scenes.body_mass[e, k], scenes.body_inertia[e, k]
        bs.ipos, bs.iquat = scenes.body_ipos[e, k], scenes.body_iquat[e, k]
        a = layout.slot_qpos_adr[k]
        bs.pos, bs.quat = scenes.qpos[e, a:a + 3], scenes.qpos[e, a + 3:a + 7]
    ref = spec.compile()
    assert np.allclose(ref.geom_rbound[g], scenes.geom_rbound[e], atol=1e-9)
    assert np.allclose(ref.geom_aabb[g], scenes.geom_aabb[e], atol=1e-9)
    assert np.allclose(ref.body_invweight0[b], scenes.body_invweight0[e], rtol=1e-6)
    dofs = layout.slot_dof_adr[:, None] + np.arange(6)
    assert np.allclose(ref.dof_invweight0[dofs], scenes.dof_invweight0[e], rtol=1e-6)


# ---------------------------------------------------------------------------------------------- cameras

def test_camera_intrinsics_and_roundtrip():
    for w, h in ((96, 54), (128, 72), (160, 90)):
        cams = C.make_cameras(w, h)
        assert len(cams) == 2
        k = C.intrinsics(cams[0])
        assert np.isclose(k[0, 0], 530.0 * w / 1280) and np.isclose(k[1, 1], k[0, 0])
        assert np.allclose(k[:2, 2], [w / 2, h / 2])
    with pytest.raises(ValueError):
        C.make_cameras(100, 100)
    rng = np.random.default_rng(0)
    for cam in C.make_cameras():
        t = C.extrinsics(cam)
        assert np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3)) and np.isclose(np.linalg.det(t[:3, :3]), 1)
        pts = rng.uniform([0.3, -0.3, 0.0], [0.7, 0.3, 0.2], (100, 3))
        uv, depth = C.project(pts, cam)
        assert (depth > 0).all()
        assert np.allclose(C.backproject(uv, depth, cam), pts, atol=1e-9)
        # the workspace is in view; a point on the optical axis projects to the principal point
        centre_uv, _ = C.project(C.CAMERA_TARGET, cam)
        assert np.allclose(centre_uv, cam.K[:2, 2])
        assert ((uv >= 0) & (uv < [cam.width, cam.height])).all()
    left, right = C.make_cameras()
    assert left.T_base_cam[1, 3] > 0 > right.T_base_cam[1, 3]


def test_mujoco_camera_convention_and_rays(model, layout, scenes):
    d = mujoco.MjData(model)
    S.apply_scene(model, d, scenes, 0, layout)
    for cam in C.make_cameras():
        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam.name)
        xmat = d.cam_xmat[cid].reshape(3, 3)
        r = cam.T_base_cam[:3, :3]
        # MuJoCo camera: x right, y up, looks along -z  <->  OpenCV: x right, y down, z forward
        assert np.allclose(xmat[:, 0], r[:, 0], atol=1e-9)
        assert np.allclose(xmat[:, 1], -r[:, 1], atol=1e-9)
        assert np.allclose(xmat[:, 2], -r[:, 2], atol=1e-9)
        assert np.allclose(d.cam_xpos[cid], cam.T_base_cam[:3, 3] + S.BASE_POS)
        assert np.isclose(model.cam_fovy[cid], np.degrees(2 * np.arctan(cam.height / 2 / cam.K[1, 1])))
        origins, dirs = C.pixel_rays(cam, S.BASE_POS)
        assert origins.shape == (cam.width * cam.height, 3) and np.allclose(np.linalg.norm(dirs, axis=1), 1)
        factor = C.ray_depth_factor(cam)
        uv_centres = C.pixel_uv(cam)
        geomid = np.zeros(1, np.int32)
        hits = 0
        for i in range(0, len(dirs), 7):
            dist = mujoco.mj_ray(model, d, origins[i], dirs[i], None, 1, -1, geomid)
            if dist < 0:
                continue
            hits += 1
            hit = origins[i] + dist * dirs[i] - S.BASE_POS
            uv, depth = C.project(hit, cam)
            assert np.allclose(uv, uv_centres[i], atol=1e-6)
            assert np.isclose(depth, dist * factor[i])
        # the wide Zed view (68 deg vertically) also sees above the table edge; most rays hit the scene
        assert hits > 0.5 * len(range(0, len(dirs), 7))


def test_robot_kinematics_in_scene_match_dh(model, layout, scenes):
    """The attached robot keeps the DH kinematics: qpos0 of its joints must stay 0 (MuJoCo measures hinge
    angles from qpos0), whatever the scene writes for the slots' default poses."""
    from franka_scene import kinematics, robot

    assert np.all(model.qpos0[layout.robot_qpos_adr] == 0.0)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(3)
    for e in range(3):
        S.apply_scene(model, data, scenes, e, layout)
        q = rng.uniform(robot.Q_MIN, robot.Q_MAX)
        data.qpos[layout.robot_qpos_adr[:7]] = q
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(data.site("tcp").xpos, kinematics.fk_tcp(q)[:3, 3], atol=1e-6)


def _round_object_in_container(model, layout):
    """(params, env) of an apple / orange inside a container, as far off the container's centre as found."""
    cfg = S.SceneConfig(num_containers=(1, 1), num_objects=(1, 1), p_in_container=1.0, num_surface_points=4)
    p = S.sample_scenes(model, 60, np.random.default_rng(11), cfg)
    best, best_off = None, -1.0
    for e in range(p.num_envs):
        kind = A.KIND_NAMES[p.asset_kind[e, 0]]
        if kind in ("apple", "orange") and p.support[e, 0] == 0:
            a, c = layout.slot_qpos_adr[0], layout.slot_qpos_adr[S.N_OBJ]
            off = np.linalg.norm(p.qpos[e, a:a + 2] - p.qpos[e, c:c + 2])
            if off > best_off:
                best, best_off = e, off
    assert best is not None, "no round object inside a container among 60 scenes"
    return p, best


def test_round_objects_in_containers_stay_put(model, layout):
    """A round object in a container whose floor its weight tilts slightly (soft contacts) must not roll.

    Negative control: the same scene with a perfect sphere (the flat foot hidden the way unused primitives
    are) rolls off by more than the 2 mm the settle check allows, so the check detects this failure."""
    d = mujoco.MjData(model)
    p, e = _round_object_in_container(model, layout)
    rep = S.settle_check(model, d, p, e, layout, hold_time=HOLD_TIME)
    assert rep.ok and rep.max_drift < 2e-3, rep
    sphere = p.index(e)
    sphere.geom_size[0, 0] = A.TINY
    sphere.geom_pos[0, 0] = 0.0
    sphere.geom_rbound[0, 0] = np.sqrt(3) * A.TINY
    sphere.geom_aabb[0, 0, 3:] = A.TINY
    # a solid sphere's mass properties: COM at its centre, 2/5 m r^2
    r = sphere.geom_size[0, 1, 0]
    sphere.body_ipos[0, 0] = 0.0
    sphere.body_inertia[0, 0] = 0.4 * sphere.body_mass[0, 0] * r * r
    sphere.body_iquat[0, 0] = [1.0, 0.0, 0.0, 0.0]
    S._fill_invweight(model, layout, sphere)
    bad = S.settle_check(model, d, sphere, 0, layout, hold_time=HOLD_TIME)
    assert bad.max_drift > 2e-3 and not bad.ok, bad


def test_invweight_matches_mj_setconst(model, layout, scenes):
    """The closed-form body/dof invweight0 equal MuJoCo's mj_setConst for the same masses and poses."""
    import copy

    m = copy.copy(model)
    d = mujoco.MjData(m)
    dofs = layout.slot_dof_adr[:, None] + np.arange(6)
    for e in range(4):
        S._write_model_fields(m, scenes, e, layout, with_invweight=False)
        adr = layout.slot_qpos_adr[:, None] + np.arange(7)
        m.qpos0[adr] = scenes.qpos[e][adr]
        mujoco.mj_setConst(m, d)
        np.testing.assert_allclose(scenes.body_invweight0[e], m.body_invweight0[layout.slot_body_ids], rtol=1e-9)
        np.testing.assert_allclose(scenes.dof_invweight0[e], m.dof_invweight0[dofs], rtol=1e-9)
    # general case: an off-COM inertial frame, a rotated body and joint armature
    rng = np.random.default_rng(0)
    for _ in range(3):
        spec = mujoco.MjSpec()
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        body = spec.worldbody.add_body(pos=[0, 0, 1], quat=quat)
        j = body.add_freejoint()
        j.armature = float(rng.uniform(0, 0.01))
        iquat = rng.normal(size=4)
        iquat /= np.linalg.norm(iquat)
        mass, inertia, ipos = rng.uniform(0.05, 0.5), rng.uniform(1e-4, 1e-3, 3), rng.uniform(-0.05, 0.05, 3)
        inertia = np.sort(inertia)
        inertia[2] = min(inertia[2], inertia[0] + inertia[1] - 1e-6)  # triangle inequality
        body.explicitinertial = True
        body.mass, body.inertia, body.ipos, body.iquat = mass, inertia, ipos, iquat
        body.add_geom(size=[0.01, 0, 0])
        ref = spec.compile()
        mujoco.mj_setConst(ref, mujoco.MjData(ref))
        bw, dw = S.free_body_invweight0(mass, ref.body_inertia[1], ref.body_ipos[1], ref.body_iquat[1], quat,
                                        np.full(6, j.armature))
        np.testing.assert_allclose(bw, ref.body_invweight0[1], rtol=1e-9)
        np.testing.assert_allclose(dw, ref.dof_invweight0, rtol=1e-9)


def test_rectangle_overlap_matches_corner_projection():
    """The closed-form separating-axis test against projecting the four corners on each candidate axis."""
    def corners(c, h, yaw):
        rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        return np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * h @ rot.T + c

    rng = np.random.default_rng(0)
    hits = 0
    for _ in range(3000):
        a = (rng.uniform(-0.2, 0.2, 2), rng.uniform(0.01, 0.1, 2), rng.uniform(-4, 4))
        b = (rng.uniform(-0.2, 0.2, 2), rng.uniform(0.01, 0.1, 2), rng.uniform(-4, 4))
        gap = rng.uniform(0, 0.02)
        ca, cb = corners(a[0], a[1] + gap / 2, a[2]), corners(b[0], b[1] + gap / 2, b[2])
        separated = False
        for yaw in (a[2], b[2]):
            for axis in (np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])):
                pa, pb = ca @ axis, cb @ axis
                separated |= pa.max() < pb.min() or pb.max() < pa.min()
        assert S._rects_overlap(a, b, gap) == (not separated)
        hits += not separated
    assert 300 < hits < 2700  # both outcomes exercised


@pytest.mark.filterwarnings("ignore:Attaching a spec with an empty prefix")
def test_condim3_pads_hold_half_kilogram_box_in_scene(model, layout):
    """The scene's pads (condim 3, see build_scene_spec) hold a 0.5 kg box 4 cm wide as well as the robot's
    own condim-4 pads do in the same scene (tests/test_robot.py's grasp check): < 3 mm drop in 1 s."""
    from franka_scene import kinematics, robot

    pads = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in S.PAD_GEOMS]
    assert all(model.geom_condim[g] == S.SceneConfig().pad_condim for g in pads)
    p = S.sample_scenes(model, 1, np.random.default_rng(0), S.SceneConfig(num_containers=(0, 0),
                                                                          num_surface_points=4))
    width, mass = 0.04, 0.5
    half = np.array([0.015, width / 2, 0.025])
    box, cap = 0, 1  # slot 0's geoms in the SceneParams geom axis
    p.geom_size[0, box], p.geom_pos[0, box], p.geom_quat[0, box] = half, 0.0, [1, 0, 0, 0]
    p.geom_size[0, cap], p.geom_pos[0, cap] = [A.TINY, A.SPHERE_HALF_LENGTH, 0], 0.0
    p.geom_friction[0, :2] = [1.0, 0.01, 0.001]
    p.geom_rbound[0, :2], p.geom_aabb[0, :2] = S._slot_geom_bounds(p.geom_size[0])[0][:2], \
        S._slot_geom_bounds(p.geom_size[0])[1][:2]
    p.body_mass[0, 0] = mass
    p.body_inertia[0, 0] = mass / 3 * (np.sum(half ** 2) - half ** 2)
    p.body_ipos[0, 0], p.body_iquat[0, 0] = 0.0, [1, 0, 0, 0]
    tcp = kinematics.fk_tcp(robot.HOME_QPOS)
    a = layout.slot_qpos_adr[0]
    # the box's y along the closing direction: the TCP's y axis at home is the base's (up to sign)
    assert abs(abs(tcp[1, 1]) - 1) < 1e-6
    p.qpos[0, a:a + 7] = [*(tcp[:3, 3] + S.BASE_POS), 1, 0, 0, 0]
    p.qpos[0, layout.robot_qpos_adr[7:]] = width / 2
    S._fill_invweight(model, layout, p)
    tcp_z = tcp[2, 3] + S.BASE_POS[2]
    result = {}
    for condim in (3, 4):  # the scene's pads vs the robot's own condim
        m = copy.deepcopy(model)
        m.geom_condim[pads] = condim
        d = mujoco.MjData(m)
        S.apply_scene(m, d, p, 0, layout)
        d.ctrl[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "act_gripper")] = 0.0  # close
        z = []
        for _ in range(int(1.0 / m.opt.timestep)):
            mujoco.mj_step(m, d)
            z.append(d.qpos[a + 2])
        assert np.all(np.isfinite(d.qpos))
        result[condim] = (tcp_z - z[-1], z[len(z) // 2] - z[-1])
    (drop3, creep3), (drop4, creep4) = result[3], result[4]
    assert drop3 < 3e-3, result
    # the scene's pyramidal cone (impratio 1) creeps ~1 mm / 0.5 s with either condim (the robot test's
    # elliptic cone, impratio 10, creeps < 0.5 mm): condim 3 must not make it worse
    assert creep3 < 1.5e-3 and creep3 <= creep4 + 1e-4 and drop3 <= drop4 + 1e-4, result


def _held_capsule_rotation(cfg: S.SceneConfig, torque: float, seconds: float = 0.5) -> float:
    """A 0.3 kg horizontal capsule (a tool handle, 14 mm radius, along the pads' width) squeezed by the
    closed gripper at home, then a torque about the closing axis for `seconds` (MuJoCo C): the rotation it
    causes (deg)."""
    from franka_scene import kinematics, robot

    model = S.build_scene_model(cfg)
    layout = S.scene_layout(model)
    p = S.sample_scenes(model, 1, np.random.default_rng(0), S.SceneConfig(
        num_containers=(0, 0), num_objects=(1, 1), num_surface_points=4))
    r, hl, mass = 0.014, 0.05, 0.3
    box, cap = 0, 1  # slot 0's geoms in the SceneParams geom axis
    p.geom_size[0, box], p.geom_pos[0, box] = A.TINY, 0.0
    p.geom_size[0, cap], p.geom_pos[0, cap], p.geom_quat[0, cap] = [r, hl, 0], 0.0, A.Q_Z_TO_X
    p.geom_friction[0, :2] = [1.0, 0.005, 0.0001]
    rb, ab = S._slot_geom_bounds(p.geom_size[0])
    p.geom_rbound[0, :2], p.geom_aabb[0, :2] = rb[:2], ab[:2]
    p.body_mass[0, 0] = mass
    p.body_inertia[0, 0] = [mass * r * r / 2] + [mass * (3 * r * r + 4 * hl * hl) / 12] * 2
    p.body_ipos[0, 0], p.body_iquat[0, 0] = 0.0, [1, 0, 0, 0]
    tcp = kinematics.fk_tcp(robot.HOME_QPOS)
    assert abs(abs(tcp[1, 1]) - 1) < 1e-6  # the closing direction (TCP y) is the base's y at home
    a = layout.slot_qpos_adr[0]
    p.qpos[0, a:a + 7] = [*(tcp[:3, 3] + S.BASE_POS), 1, 0, 0, 0]
    p.qpos[0, layout.robot_qpos_adr[7:]] = r
    S._fill_invweight(model, layout, p)
    d = mujoco.MjData(model)
    S.apply_scene(model, d, p, 0, layout)
    d.ctrl[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, "act_gripper")] = 0.0  # close
    body = layout.slot_body_ids[0]
    for _ in range(int(0.3 / model.opt.timestep)):  # squeeze
        mujoco.mj_step(model, d)
    q0 = d.xquat[body].copy()
    d.xfrc_applied[body, 3:] = [0.0, torque, 0.0]
    for _ in range(int(seconds / model.opt.timestep)):
        mujoco.mj_step(model, d)
    assert np.all(np.isfinite(d.qpos))
    return float(np.degrees(2 * np.arccos(min(1.0, abs(float(q0 @ d.xquat[body]))))))


def test_condim4_pads_resist_twisting_a_held_tool():
    """The default condim-4 pads (torsional friction) let a held handle turn about the closing axis under a
    0.1 N m torque less than condim-3 pads do (measured 9.7 vs 22.7 degrees in 0.5 s)."""
    assert S.SceneConfig().pad_condim == 4
    cond4 = _held_capsule_rotation(S.SceneConfig(), 0.1)
    cond3 = _held_capsule_rotation(S.SceneConfig(pad_condim=3), 0.1)
    assert cond4 < 0.7 * cond3, (cond4, cond3)
    with pytest.raises(ValueError, match="parking"):
        S.build_scene_model(S.SceneConfig(parking="shelf"))
    with pytest.raises(ValueError, match="table_collision"):
        S.build_scene_model(S.SceneConfig(table_collision="mesh"))
