"""Asset library: geometry, mass properties, surface samples and annotations against independent checks."""
import mujoco
import numpy as np
import pytest
import trimesh

from franka_scene import assets as A
from franka_scene import robot as R

ALL_KINDS = A.KIND_NAMES
INSTANCES_PER_KIND = 2


def _instances(kind, n=INSTANCES_PER_KIND, seed=0):
    rng = np.random.default_rng(abs(hash(kind)) % 2 ** 31 + seed)
    return [A.sample(kind, rng) for _ in range(n)]


def _point_mesh_distance(points, mesh, chunk=64):
    """(N,) unsigned distance from points (N, 3) to a triangle mesh (brute force, Ericson's closest point)."""
    tri = mesh.triangles
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    out = []
    for start in range(0, len(points), chunk):
        p = points[start:start + chunk, None, :]
        ab, ac, ap = b - a, c - a, p - a
        d1, d2 = np.sum(ab * ap, -1), np.sum(ac * ap, -1)
        bp = p - b
        d3, d4 = np.sum(ab * bp, -1), np.sum(ac * bp, -1)
        cp = p - c
        d5, d6 = np.sum(ab * cp, -1), np.sum(ac * cp, -1)
        va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
        denom = va + vb + vc
        denom = np.where(np.abs(denom) < 1e-30, 1e-30, denom)
        v, w = vb / denom, vc / denom
        closest = a + v[..., None] * ab + w[..., None] * ac  # interior projection
        # edge and vertex regions
        edge_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        t_ab = np.clip(d1 / np.where(d1 - d3 == 0, 1e-30, d1 - d3), 0, 1)
        edge_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        t_ac = np.clip(d2 / np.where(d2 - d6 == 0, 1e-30, d2 - d6), 0, 1)
        edge_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        t_bc = np.clip((d4 - d3) / np.where((d4 - d3) + (d5 - d6) == 0, 1e-30, (d4 - d3) + (d5 - d6)), 0, 1)
        closest = np.where(edge_ab[..., None], a + t_ab[..., None] * ab, closest)
        closest = np.where(edge_ac[..., None], a + t_ac[..., None] * ac, closest)
        closest = np.where(edge_bc[..., None], b + t_bc[..., None] * (c - b), closest)
        closest = np.where(((d1 <= 0) & (d2 <= 0))[..., None], a, closest)
        closest = np.where(((d3 >= 0) & (d4 <= d3))[..., None], b, closest)
        closest = np.where(((d6 >= 0) & (d5 <= d6))[..., None], c, closest)
        out.append(np.linalg.norm(closest - p, axis=-1).min(-1))
    return np.concatenate(out)


def test_point_mesh_distance_helper():
    box = trimesh.creation.box(extents=[2.0, 2.0, 2.0])
    pts = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 3.0], [2.0, 2.0, 0.0], [0.5, 0.2, 0.1], [3.0, 3.0, 3.0]])
    assert np.allclose(_point_mesh_distance(pts, box), [0.0, 2.0, np.sqrt(2.0), 0.5, np.sqrt(12.0)])


def _mujoco_body(asset):
    """Compile the asset's geoms in MuJoCo (geom density = asset density) and run forward kinematics."""
    spec = mujoco.MjSpec()
    body = spec.worldbody.add_body(name="b", pos=[0, 0, 1])
    body.add_freejoint()
    density = asset.mass / sum(g.volume() for g in asset.geoms if g.used)
    for g in asset.geoms:
        t = mujoco.mjtGeom.mjGEOM_BOX if g.type == "box" else mujoco.mjtGeom.mjGEOM_CAPSULE
        size = g.size if g.type == "box" else [g.size[0], g.size[1], 0]
        if g.type == "capsule" and g.size[1] == 0:
            t, size = mujoco.mjtGeom.mjGEOM_SPHERE, [g.size[0], 0, 0]
        body.add_geom(type=t, size=size, pos=g.pos, quat=g.quat, density=density if g.used else 0.0)
    m = spec.compile()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d


def test_library_contents_and_split():
    objects, tools, conts = A.kinds("object"), A.kinds("tool"), A.kinds("container")
    assert len(objects) >= 10 and len(tools) >= 4 and len(conts) >= 3
    assert set(objects) | set(tools) | set(conts) == set(ALL_KINDS)
    # evaluation needs a brush-like tool, a small carrot-like object, a dustpan and an open container held out
    assert {"brush", "carrot", "dustpan", "bin"} <= set(A.EVAL_KINDS)
    for kind in A.EVAL_KINDS:
        assert kind not in A.kinds(split="train")
        with pytest.raises(ValueError, match="split"):
            A.sample(kind, np.random.default_rng(0), split="train")
    assert A.kinds("tool", "train"), "training needs tools for the tool-use primitive"
    with pytest.raises(KeyError):
        A.sample("unicorn", np.random.default_rng(0))
    assert [A.kind_id(k) for k in ALL_KINDS] == list(range(len(ALL_KINDS)))


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_geom_structure_and_tiny_placeholders(kind):
    for a in _instances(kind):
        types = [g.type for g in a.geoms]
        if a.category == "container":
            assert types == ["box"] * 5
        else:
            assert types == ["box", "capsule"]
        assert any(g.used for g in a.geoms)
        used = [g for g in a.geoms if g.used]
        for g in a.geoms:
            assert np.all(g.size >= 0) and np.isclose(np.linalg.norm(g.quat), 1.0)
            if g.used:
                continue
            # a placeholder's bounding points (box corners / sphere extremes) lie strictly inside a used primitive
            extreme = g.corners() if g.type == "box" else g.pos + g.size[0] * np.vstack([np.eye(3), -np.eye(3)])
            assert np.min([u.sdf(extreme) for u in used], axis=0).max() < 0, f"{kind}: placeholder not hidden"


def _mujoco_signed_distances(asset, pts):
    """[N, U] signed distance of body-frame points to each used primitive, from MuJoCo's compiled geom
    frames and sizes (independent of the asset module's own rotation / sdf code)."""
    m, d = _mujoco_body(asset)
    out = []
    for gi, g in enumerate(asset.geoms):
        if not g.used:
            continue
        rot, pos = d.geom_xmat[gi].reshape(3, 3), d.geom_xpos[gi] - d.xpos[1]
        local = (pts - pos) @ rot
        size = m.geom_size[gi]
        if m.geom_type[gi] == mujoco.mjtGeom.mjGEOM_BOX:
            q = np.abs(local) - size
            dist = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
        else:
            closest = np.clip(local[:, 2], -size[1], size[1])
            dist = np.linalg.norm(local - np.outer(closest, [0, 0, 1]), axis=1) - size[0]
        out.append(dist)
    return np.stack(out, 1)


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_surface_samples_on_the_outer_surface(kind):
    rng = np.random.default_rng(1)
    for a in _instances(kind):
        pts, nrm = a.sample_surface(300, rng)
        assert pts.shape == (300, 3) and nrm.shape == (300, 3)
        # exactly on the union of the primitives (MuJoCo's geoms), never inside one
        dist = _mujoco_signed_distances(a, pts)
        assert np.abs(dist.min(1)).max() < 1e-9
        assert dist.min() > -1e-9
        # and on the tessellated surface up to its chord error (capsules: 64 segments around)
        assert _point_mesh_distance(pts, a.mesh).max() < 5e-4
        sdf = a.sdf(pts)
        assert np.abs(sdf).max() < 5e-4
        # normals: unit, and along the numerical gradient of the exact signed distance
        assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-6)
        h = 1e-5
        grad = np.stack([(a.sdf(pts + h * e) - a.sdf(pts - h * e)) / (2 * h) for e in np.eye(3)], -1)
        assert np.median(np.sum(grad * nrm, -1)) > 0.99
        assert np.mean(np.sum(grad * nrm, -1) > 0.9) > 0.97
        # outer surface only: nothing inside any primitive deeper than the tessellation error
        for g in a.geoms:
            if g.used:
                assert (g.sdf(pts) > -5e-4).all()


@pytest.mark.parametrize("kind", ["apple", "banana", "mug", "hammer", "open_box", "rack"])
def test_surface_samples_are_area_uniform(kind):
    """The analytic sampler's spatial distribution matches trimesh's area-weighted sampling of the
    tessellated surface (outer part): fractions of points per primitive and octant agree."""
    a = _instances(kind, n=1)[0]
    n = 6000
    ours, _ = a.sample_surface(n, np.random.default_rng(2))
    ref, _ = trimesh.sample.sample_surface(a.mesh, 3 * n, seed=np.random.default_rng(3))
    dist = _mujoco_signed_distances(a, ref)
    ref = ref[dist.min(1) > -1e-4][:n]  # trimesh samples inside another primitive are not on the outer surface
    assert len(ref) > 0.8 * n

    def bins(p):
        owner = np.abs(_mujoco_signed_distances(a, p)).argmin(1)
        octant = (p[:, 0] > a.com[0]) * 4 + (p[:, 1] > a.com[1]) * 2 + (p[:, 2] > a.com[2])
        return np.bincount(owner * 8 + octant, minlength=8 * len(dist[0])) / len(p)

    diff = np.abs(bins(ours) - bins(ref))
    assert diff.max() < 0.03, diff


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_bounding_box_mjcf_vs_trimesh(kind):
    for a in _instances(kind):
        assert np.abs(a.mesh.bounds - a.bounds).max() < 1e-6
        m, d = _mujoco_body(a)
        # bounds from MuJoCo's own geom frames: box corners / capsule end caps
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for gi, g in enumerate(a.geoms):
            if not g.used:
                continue
            rot, pos = d.geom_xmat[gi].reshape(3, 3), d.geom_xpos[gi] - d.xpos[1]
            if m.geom_type[gi] == mujoco.mjtGeom.mjGEOM_BOX:
                s = m.geom_size[gi]
                local = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * s
                pts = local @ rot.T + pos
                lo, hi = np.minimum(lo, pts.min(0)), np.maximum(hi, pts.max(0))
            else:
                r, hl = m.geom_size[gi][0], m.geom_size[gi][1]
                ends = np.array([[0, 0, -hl], [0, 0, hl]]) @ rot.T + pos
                lo, hi = np.minimum(lo, ends.min(0) - r), np.maximum(hi, ends.max(0) + r)
        assert np.abs(np.stack([lo, hi]) - a.mesh.bounds).max() < 1e-6


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_mass_properties_match_trimesh_and_mujoco(kind):
    for a in _instances(kind):
        mesh = a.mesh
        density = a.mass / mesh.volume
        assert np.abs(mesh.center_mass - a.com).max() < 5e-4
        i_tm = mesh.moment_inertia * density
        rot = A.quat_to_mat(a.iquat)
        i_ours = rot @ np.diag(a.inertia) @ rot.T
        assert np.allclose(i_ours, a.inertia_tensor, atol=1e-12)
        # tessellated capsules lose < 1% volume; inertia agrees within 2% of its largest entry
        assert np.abs(i_tm - i_ours).max() < 0.02 * np.abs(i_ours).max()
        # MuJoCo's own inference from the analytic geoms (density = our mass / volume) agrees exactly
        m, _ = _mujoco_body(a)
        assert np.isclose(m.body_mass[1], a.mass, rtol=1e-6)
        assert np.allclose(m.body_ipos[1], a.com, atol=1e-7)
        assert np.allclose(np.sort(m.body_inertia[1]), np.sort(a.inertia), rtol=1e-4, atol=1e-10)
        assert a.mass >= 0.02 and a.mass <= 0.6
        assert 0.6 <= a.friction[0] <= 1.2


@pytest.mark.parametrize("kind", [k for k in ALL_KINDS if A.KINDS[k].category != "container"])
def test_grasp_region_fits_the_gripper(kind):
    assert A.GRIPPER_STROKE == R.GRIPPER_MAX_OPENING
    for a in _instances(kind, n=5):
        g = a.grasp
        assert np.isclose(np.linalg.norm(g.axis), 1) and np.isclose(np.linalg.norm(g.close_dir), 1)
        assert abs(g.axis @ g.close_dir) < 1e-9
        for t in (-1.0, 0.0, 1.0):
            c = g.center + t * g.half_length * g.axis
            assert a.sdf(c[None])[0] < 0, f"{kind}: grasp point outside the object"
            # measured width: the cross-section through c orthogonal to the grasp axis, along close_dir
            segments = trimesh.intersections.mesh_plane(a.mesh, plane_normal=g.axis, plane_origin=c)
            assert len(segments) > 0
            # densify the section outline, keep the part near the finger line (pads are ~22 mm wide)
            t_seg = np.linspace(0.0, 1.0, 50)[None, :, None]
            v = (segments[:, :1] + t_seg * (segments[:, 1:] - segments[:, :1])).reshape(-1, 3) - c
            side = np.cross(g.axis, g.close_dir)
            near = np.abs(v @ side) < 0.011
            proj = v[near] @ g.close_dir
            width = proj.max() - proj.min()
            assert width <= A.GRIPPER_STROKE - A.GRASP_MARGIN, f"{kind}: {width:.3f} m too wide"
            assert width <= g.width + 1e-3


@pytest.mark.parametrize("kind", A.kinds("tool"))
def test_tool_annotations_on_the_geometry(kind):
    for a in _instances(kind, n=5):
        t = a.tool
        assert t.points.shape == t.directions.shape and t.points.shape[1] == 3 and len(t.primitives) == len(t.points)
        assert np.allclose(np.linalg.norm(t.directions, axis=1), 1.0)
        dist = _point_mesh_distance(t.points, a.mesh)
        assert dist.max() < 2e-3, f"{kind}: functional point {dist.max():.4f} m off the surface"
        # functional points are on the head, away from the handle's grasp segment
        g = a.grasp
        seg = g.center + np.outer(np.linspace(-1, 1, 21) * g.half_length, g.axis)
        gap = np.linalg.norm(t.points[:, None] - seg[None], axis=-1).min()
        assert gap > 0.04
        # the handle is along body x and the head is at +x
        assert np.allclose(np.abs(g.axis), [1, 0, 0]) and (t.points[:, 0] > g.center[0]).all()
        # moving along the functional direction leaves the tool: the direction points out of the surface
        assert (a.sdf(t.points + 0.003 * t.directions) > a.sdf(t.points) - 1e-9).all()


@pytest.mark.parametrize("kind", A.kinds("container"))
def test_container_interior_is_free_and_bounded(kind):
    rng = np.random.default_rng(3)
    for a in _instances(kind):
        it = a.interior
        pts = it.center + (rng.uniform(-1, 1, (2000, 3)) * 0.98) * it.half
        assert (a.sdf(pts) > 0).all(), "interior overlaps a wall"
        # the interior sits on the bottom plate and inside the outer footprint
        assert np.isclose(it.center[2] - it.half[2], 2 * A.WALL_HALF)
        assert (np.abs(it.center[:2]) + it.half[:2] <= a.bounds[1, :2] + 1e-9).all()
        assert a.bounds[0, 2] == pytest.approx(0.0, abs=1e-12)
    if kind == "dustpan":
        assert np.allclose(_instances(kind)[0].interior.opening_dir, [1, 0, 0])


@pytest.mark.parametrize("kind", ALL_KINDS)
def test_rest_heights_match_the_mesh(kind):
    for a in _instances(kind):
        for q, h in zip(a.rest_quats, a.rest_heights):
            lowest = (a.mesh.vertices @ A.quat_to_mat(q).T)[:, 2].min()
            assert h == pytest.approx(-lowest, abs=1e-6)


def test_instances_are_randomised():
    rng = np.random.default_rng(5)
    for kind in ALL_KINDS:
        a, b = A.sample(kind, rng), A.sample(kind, rng)
        assert not np.allclose(a.geoms[0].size, b.geoms[0].size) or not np.allclose(a.geoms[1].size, b.geoms[1].size)
        assert a.mass != b.mass


def test_quaternion_helpers_roundtrip():
    rng = np.random.default_rng(7)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        r = A.quat_to_mat(q)
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.allclose(A.mat_to_quat(r), q, atol=1e-9)
        # compare with MuJoCo's conversion
        m = np.zeros(9)
        mujoco.mju_quat2Mat(m, q)
        assert np.allclose(m.reshape(3, 3), r, atol=1e-12)
        q2 = rng.normal(size=4)
        q2 /= np.linalg.norm(q2)
        out = np.zeros(4)
        mujoco.mju_mulQuat(out, q, q2)
        assert np.allclose(A.quat_mul(q, q2), out, atol=1e-12)
