"""Procedural asset library: manipulable objects, tools and containers built from MJX-friendly primitives.

Every manipulable object and tool is exactly two collision primitives, in this order:

* geom 0: a box (`size` = half extents),
* geom 1: a capsule (`size` = (radius, half_length, 0)); a sphere is a capsule of half length
  SPHERE_HALF_LENGTH (0.1 mm, not 0: MuJoCo's compiler rejects 0).

A kind that needs only one of them shrinks the other to a tiny geom (`TINY` half size / radius) at the
body origin, which always lies well inside the used primitive, so it never touches anything and carries
no mass. Containers are five boxes: w0 = bottom plate, w1 = +x wall, w2 = -x wall, w3 = +y wall,
w4 = -y wall; an open side (dustpan front, rack ends) is a tiny box inside the bottom plate.
MJX's JAX backend lacks ellipsoid-box and cylinder-box collisions, hence boxes and capsules only.

Body frame conventions: for objects and tools, the identity orientation with body z up is a stable
resting pose on a table (all resting primitives share the same lowest z); tools have their handle along
the body x axis with the functional head at +x. Containers have their origin at the centre of the
underside of the bottom plate.

Mass properties are computed analytically from the primitives (solid, uniform density) and summed, the
same convention MuJoCo uses when it infers inertia from geoms; the few primitives that overlap (a tool
handle entering its head) overlap by a few millimetres only. Tests check them against trimesh's mass
properties of the tessellated surface. The inertia is given as principal moments `inertia` in the
principal frame `iquat` (MuJoCo's body_inertia / body_iquat), plus the full tensor about the COM.

Surface points are sampled from the trimesh surface (triangles area-weighted) and points lying inside or
on another primitive are rejected, so every sample lies on the outer surface of the union.
"""
from dataclasses import dataclass, field

import numpy as np
import trimesh

TINY = 1e-3  # m, half size / radius of an unused primitive
# m, half length of a "sphere" capsule: MuJoCo's compiler rejects capsules of zero half length and
# segment-segment distance code divides by the segment length, so spheres keep a 0.1 mm segment
SPHERE_HALF_LENGTH = 1e-4
CAPSULE_COUNT = (64, 32)  # trimesh capsule tessellation (multiples of 4 keep the bounding box exact)
GRIPPER_STROKE = 0.085  # m, kept equal to franka_scene.robot.GRIPPER_MAX_OPENING (independent copy)
GRASP_MARGIN = 0.01  # m, a grasp width must leave this much of the stroke free
WALL_HALF = 0.004  # m, container wall / plate half thickness

_C45 = float(np.cos(np.pi / 4))
Q_ID = np.array([1.0, 0.0, 0.0, 0.0])
Q_Z_TO_X = np.array([_C45, 0.0, _C45, 0.0])  # rotation about y by +90 deg: local z -> body x
Q_Z_TO_Y = np.array([_C45, -_C45, 0.0, 0.0])  # rotation about x by -90 deg: local z -> body y


# ----------------------------------------------------------------------------------------------
# small rotation helpers (wxyz quaternions)

def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """(4,) wxyz quaternion -> (3, 3) rotation matrix."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def mat_to_quat(r: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix -> (4,) wxyz quaternion with w >= 0."""
    r = np.asarray(r, dtype=float)
    t = np.trace(r)
    if t > 0:
        s = 2.0 * np.sqrt(1.0 + t)
        q = np.array([0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = np.empty(4)
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (4,) wxyz quaternions (rotation b first, then a)."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


def axis_angle_quat(axis, angle: float) -> np.ndarray:
    """(4,) wxyz quaternion of a rotation by `angle` rad about `axis` (3,)."""
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


# ----------------------------------------------------------------------------------------------
# primitives

@dataclass(frozen=True)
class Geom:
    """One collision primitive in the body frame.

    type: "box" or "capsule"; size (3,): MuJoCo size (box: half extents; capsule: radius, half length
    along the geom's local z, 0); pos (3,), quat (4,) wxyz in the body frame; rgba (4,);
    used: False for a tiny placeholder (no mass, no surface).
    """
    type: str
    size: np.ndarray
    pos: np.ndarray
    quat: np.ndarray
    rgba: np.ndarray
    used: bool = True

    def rot(self) -> np.ndarray:
        return quat_to_mat(self.quat)

    def volume(self) -> float:
        if self.type == "box":
            return float(8.0 * np.prod(self.size))
        r, h = self.size[0], self.size[1]
        return float(np.pi * r * r * 2 * h + 4.0 / 3.0 * np.pi * r ** 3)

    def local_inertia(self, mass: float) -> np.ndarray:
        """(3, 3) inertia about the geom centre in the geom frame for a solid of `mass` kg."""
        if self.type == "box":
            a, b, c = self.size
            return mass / 3.0 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
        r, h = self.size[0], self.size[1]
        vc, vs = np.pi * r * r * 2 * h, 4.0 / 3.0 * np.pi * r ** 3
        mc, ms = mass * vc / (vc + vs), mass * vs / (vc + vs)
        length = 2 * h
        # cylinder + two hemispheres shifted by the parallel-axis theorem
        i_perp = mc * (length ** 2 / 12 + r * r / 4) + ms * (2 * r * r / 5 + length ** 2 / 4 + 3 * length * r / 8)
        i_axis = mc * r * r / 2 + ms * 2 * r * r / 5
        return np.diag([i_perp, i_perp, i_axis])

    def corners(self) -> np.ndarray:
        """Points whose convex hull bounds the primitive: box corners (8, 3) or capsule end centres (2, 3)."""
        if self.type == "box":
            signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
            local = signs * self.size
        else:
            local = np.array([[0.0, 0.0, -self.size[1]], [0.0, 0.0, self.size[1]]])
        return local @ self.rot().T + self.pos

    def aabb(self, rot: np.ndarray | None = None) -> np.ndarray:
        """(2, 3) axis-aligned bounds after rotating the body by `rot` (3, 3) (identity if None)."""
        rot = np.eye(3) if rot is None else rot
        pts = self.corners() @ rot.T
        pad = self.size[0] if self.type == "capsule" else 0.0
        return np.stack([pts.min(0) - pad, pts.max(0) + pad])

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """(N,) signed distance of body-frame points (N, 3) to the exact primitive (negative inside)."""
        local = (np.asarray(points) - self.pos) @ self.rot()
        if self.type == "box":
            q = np.abs(local) - self.size
            outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
            return outside + np.minimum(q.max(-1), 0.0)
        r, h = self.size[0], self.size[1]
        z = np.clip(local[:, 2], -h, h)
        return np.linalg.norm(local - np.stack([0 * z, 0 * z, z], -1), axis=-1) - r

    def mesh(self) -> trimesh.Trimesh:
        """The primitive's surface as a trimesh in the body frame."""
        if self.type == "box":
            m = trimesh.creation.box(extents=2 * np.asarray(self.size))
        else:
            m = trimesh.creation.capsule(height=2 * self.size[1], radius=self.size[0], count=list(CAPSULE_COUNT))
        tf = np.eye(4)
        tf[:3, :3] = self.rot()
        tf[:3, 3] = self.pos
        m.apply_transform(tf)
        return m


def _box(half, pos=(0, 0, 0), rgba=(0.5, 0.5, 0.5, 1.0)) -> Geom:
    return Geom("box", np.array(half, float), np.array(pos, float), Q_ID.copy(), np.array(rgba, float))


def _capsule(radius, half_length, pos=(0, 0, 0), quat=Q_ID, rgba=(0.5, 0.5, 0.5, 1.0)) -> Geom:
    return Geom("capsule", np.array([radius, half_length, 0.0]), np.array(pos, float),
                np.array(quat, float), np.array(rgba, float))


def _tiny(kind: str) -> Geom:
    size = [TINY, TINY, TINY] if kind == "box" else [TINY, SPHERE_HALF_LENGTH, 0.0]
    return Geom(kind, np.array(size), np.zeros(3), Q_ID.copy(), np.array([0.0, 0.0, 0.0, 0.0]), used=False)


# ----------------------------------------------------------------------------------------------
# annotations and the instance

@dataclass(frozen=True)
class GraspRegion:
    """Where the fingers may close, in the body frame (identity resting pose).

    center (3,); axis (3,) unit: the grasp centre may slide along center +- half_length * axis;
    close_dir (3,) unit, orthogonal to axis: the finger closing direction; width: the object's extent
    along close_dir there (must fit the 85 mm stroke with GRASP_MARGIN to spare).
    """
    center: np.ndarray
    axis: np.ndarray
    half_length: float
    close_dir: np.ndarray
    width: float


@dataclass(frozen=True)
class ToolAnnotation:
    """Functional points (F, 3) and unit directions (F, 3) in the body frame, with a primitive name each
    ("sweep", "push", "poke", "hook", "cut"): moving the tool along the direction applies the function."""
    points: np.ndarray
    directions: np.ndarray
    primitives: tuple


@dataclass(frozen=True)
class ContainerInterior:
    """The free volume inside a container, body frame: an axis-aligned box (centre (3,), half (3,))
    above the bottom plate, and opening_dir (3,): the open side's outward normal (zeros if none)."""
    center: np.ndarray
    half: np.ndarray
    opening_dir: np.ndarray


@dataclass
class AssetInstance:
    """One sampled asset. All vectors in its body frame.

    geoms: objects/tools (box, capsule); containers (w0..w4), see module doc.
    mass (kg); com (3,); inertia (3,) principal moments about the COM in the frame iquat (4,);
    inertia_tensor (3, 3) about the COM in the body frame; friction (3,) (sliding, torsional, rolling);
    mesh: trimesh surface (concatenated primitives, built lazily); bounds (2, 3) min/max;
    rest_quats (R, 4): stable resting orientations (rotation body -> support frame, before a yaw),
    rest_heights (R,): height of the body origin above the support in each;
    grasp / tool / interior: annotations (None where not applicable).
    """
    kind: str
    category: str
    geoms: tuple
    mass: float
    com: np.ndarray
    inertia: np.ndarray
    iquat: np.ndarray
    inertia_tensor: np.ndarray
    friction: np.ndarray
    bounds: np.ndarray
    rest_quats: np.ndarray
    rest_heights: np.ndarray
    grasp: GraspRegion | None = None
    tool: ToolAnnotation | None = None
    interior: ContainerInterior | None = None
    _mesh: trimesh.Trimesh | None = field(default=None, repr=False)
    _face_geom: np.ndarray | None = field(default=None, repr=False)

    @property
    def mesh(self) -> trimesh.Trimesh:
        """The surface as a trimesh (the used primitives concatenated), built on first use."""
        if self._mesh is None:
            meshes = [g.mesh() for g in self.geoms if g.used]
            self._face_geom = np.concatenate([np.full(len(m.faces), i) for i, m in enumerate(meshes)])
            self._mesh = trimesh.util.concatenate(meshes)
        return self._mesh

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """(N,) signed distance of body-frame points (N, 3) to the union of the used primitives."""
        return np.min([g.sdf(points) for g in self.geoms if g.used], axis=0)

    def sample_surface(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """n points (n, 3) on the outer surface and their unit outward normals (n, 3), body frame."""
        if n <= 0:
            raise ValueError(f"sample_surface: n must be positive, got {n}")
        used = [g for g in self.geoms if g.used]
        pts_out, nrm_out, have = [], [], 0
        for _ in range(50):
            pts, face = trimesh.sample.sample_surface(self.mesh, 2 * n + 16, seed=rng)
            owner = self._face_geom[face]  # set by self.mesh
            keep = np.ones(len(pts), bool)
            for gi, g in enumerate(used):
                # reject points inside (or on) a primitive other than the one they were sampled on
                keep &= (owner == gi) | (g.sdf(pts) > 1e-7)
            pts_out.append(pts[keep])
            nrm_out.append(self.mesh.face_normals[face[keep]])
            have += int(keep.sum())
            if have >= n:
                break
        pts, nrm = np.concatenate(pts_out)[:n], np.concatenate(nrm_out)[:n]
        if len(pts) < n:
            raise RuntimeError(f"sample_surface({self.kind}): only {len(pts)} of {n} points on the outer surface")
        return pts, nrm

    def footprint(self, rest_index: int) -> tuple[np.ndarray, np.ndarray]:
        """Support-plane rectangle in resting pose `rest_index` before yaw: centre (2,), half extents (2,)."""
        rot = quat_to_mat(self.rest_quats[rest_index])
        boxes = np.stack([g.aabb(rot) for g in self.geoms if g.used])
        lo, hi = boxes[:, 0].min(0), boxes[:, 1].max(0)
        return (lo[:2] + hi[:2]) / 2, (hi[:2] - lo[:2]) / 2


def _finish(kind: str, category: str, geoms: list, mass: float, friction: np.ndarray,
            rest_quats, grasp=None, tool=None, interior=None) -> AssetInstance:
    """Mass properties, mesh, bounds and resting heights of a list of primitives."""
    used = [g for g in geoms if g.used]
    vols = np.array([g.volume() for g in used])
    masses = mass * vols / vols.sum()
    com = (masses[:, None] * np.stack([g.pos for g in used])).sum(0) / mass
    tensor = np.zeros((3, 3))
    for g, m in zip(used, masses):
        r = g.rot()
        d = g.pos - com
        tensor += r @ g.local_inertia(m) @ r.T + m * (d @ d * np.eye(3) - np.outer(d, d))
    moments, axes = np.linalg.eigh(tensor)
    if np.linalg.det(axes) < 0:
        axes[:, 0] = -axes[:, 0]
    boxes = np.stack([g.aabb() for g in used])
    bounds = np.stack([boxes[:, 0].min(0), boxes[:, 1].max(0)])
    rest_quats = np.array(rest_quats, float).reshape(-1, 4)
    heights = []
    for q in rest_quats:
        rot = quat_to_mat(q)
        heights.append(-min(g.aabb(rot)[0, 2] for g in used))
    return AssetInstance(
        kind=kind, category=category, geoms=tuple(geoms), mass=float(mass), com=com, inertia=moments,
        iquat=mat_to_quat(axes), inertia_tensor=tensor, friction=friction, bounds=bounds,
        rest_quats=rest_quats, rest_heights=np.array(heights), grasp=grasp, tool=tool, interior=interior)


def _grasp(center, axis, half_length, close_dir, width) -> GraspRegion:
    return GraspRegion(np.array(center, float), np.array(axis, float), float(half_length),
                       np.array(close_dir, float), float(width))


def _colour(rng, base, jitter=0.08) -> tuple:
    c = np.clip(np.array(base, float) + rng.uniform(-jitter, jitter, 3), 0.0, 1.0)
    return (*c, 1.0)


# ----------------------------------------------------------------------------------------------
# kinds. Each builder returns (geoms, mass range, rest quats, grasp, tool or interior annotation).

X, Y, Z = np.eye(3)
Q_ROLL90 = axis_angle_quat(X, np.pi / 2)
Q_PITCH90 = axis_angle_quat(Y, np.pi / 2)


def _sphere_object(rng, r_range, base_rgba, stem=False):
    r = rng.uniform(*r_range)
    rgba = _colour(rng, base_rgba)
    cap = _capsule(r, SPHERE_HALF_LENGTH, rgba=rgba)
    if stem:
        hz = rng.uniform(0.006, 0.01)
        box = _box([0.0025, 0.0025, hz], [0, 0, r + hz - 0.002], rgba=_colour(rng, (0.35, 0.22, 0.1)))
    else:
        box = _tiny("box")
    return [box, cap], [Q_ID], _grasp([0, 0, 0], Z, 0.0, Y, 2 * r)


def _lying_capsule(rng, r_range, hl_range, base_rgba, end=None):
    """A capsule along x; `end` = (hx range, y/z fraction of r, side +1/-1, colour) adds an end box."""
    r, hl = rng.uniform(*r_range), rng.uniform(*hl_range)
    cap = _capsule(r, hl, quat=Q_Z_TO_X, rgba=_colour(rng, base_rgba))
    if end is None:
        box = _tiny("box")
    else:
        hx_range, frac, side, col = end
        hx = rng.uniform(*hx_range)
        box = _box([hx, frac * r, frac * r], [side * (hl + r + hx - 0.004), 0, 0], rgba=_colour(rng, col))
    return [box, cap], [Q_ID], _grasp([0, 0, 0], X, 0.6 * hl, Y, 2 * r)


def _box_object(rng, lo, hi, base_rgba, rest=(Q_ID,)):
    half = rng.uniform(lo, hi)
    box = _box(half, rgba=_colour(rng, base_rgba))
    close = Y if half[1] <= half[0] else X
    axis = X if half[1] <= half[0] else Y
    slide = max(0.0, half[int(np.argmax(axis))] - 0.02)
    return [box, _tiny("capsule")], list(rest), _grasp([0, 0, 0], axis, slide, close, 2 * min(half[0], half[1]))


def _apple(rng):
    return _sphere_object(rng, (0.030, 0.037), (0.75, 0.1, 0.1), stem=True), (0.12, 0.22)


def _orange(rng):
    return _sphere_object(rng, (0.028, 0.036), (0.95, 0.55, 0.05)), (0.08, 0.2)


def _lemon(rng):
    return _lying_capsule(rng, (0.02, 0.026), (0.01, 0.02), (0.95, 0.88, 0.15)), (0.06, 0.12)


def _banana(rng):
    return _lying_capsule(rng, (0.016, 0.02), (0.05, 0.07), (0.95, 0.85, 0.25),
                          end=((0.008, 0.012), 0.4, 1, (0.4, 0.3, 0.1))), (0.1, 0.2)


def _bottle(rng):
    return _lying_capsule(rng, (0.026, 0.034), (0.05, 0.075), (0.2, 0.5, 0.8),
                          end=((0.02, 0.03), 0.4, 1, (0.9, 0.9, 0.9))), (0.1, 0.4)


def _can(rng):
    return _lying_capsule(rng, (0.028, 0.034), (0.025, 0.04), (0.75, 0.75, 0.78)), (0.1, 0.35)


def _marker(rng):
    return _lying_capsule(rng, (0.007, 0.01), (0.045, 0.065), (0.1, 0.1, 0.7),
                          end=((0.012, 0.018), 0.8, 1, (0.1, 0.1, 0.1))), (0.02, 0.04)


def _carrot(rng):
    return _lying_capsule(rng, (0.013, 0.017), (0.04, 0.055), (0.95, 0.45, 0.05),
                          end=((0.015, 0.02), 0.6, -1, (0.2, 0.6, 0.15))), (0.04, 0.1)


def _brick(rng):
    return _box_object(rng, [0.015, 0.015, 0.012], [0.03, 0.03, 0.025], (0.8, 0.2, 0.15),
                       rest=(Q_ID, Q_ROLL90, Q_PITCH90)), (0.03, 0.15)


def _cube(rng):
    h = rng.uniform(0.02, 0.03)
    half = h * rng.uniform(0.95, 1.05, 3)
    box = _box(half, rgba=_colour(rng, (0.2, 0.6, 0.3), 0.2))
    return ([box, _tiny("capsule")], [Q_ID], _grasp([0, 0, 0], X, 0.0, Y, 2 * half[1])), (0.03, 0.15)


def _cereal_box(rng):
    return _box_object(rng, [0.06, 0.03, 0.018], [0.09, 0.037, 0.028], (0.9, 0.75, 0.3),
                       rest=(Q_ID, Q_ROLL90)), (0.15, 0.45)


def _sponge(rng):
    return _box_object(rng, [0.035, 0.025, 0.01], [0.05, 0.035, 0.02], (0.95, 0.85, 0.2)), (0.02, 0.05)


def _mug(rng):
    hx, hy, hz = rng.uniform(0.03, 0.036), rng.uniform(0.03, 0.036), rng.uniform(0.04, 0.05)
    rgba = _colour(rng, (0.9, 0.9, 0.85))
    r = rng.uniform(0.006, 0.009)
    body = _box([hx, hy, hz], rgba=rgba)
    handle = _capsule(r, 0.6 * hz, pos=[hx + r - 0.002, 0, 0], rgba=rgba)
    return ([body, handle], [Q_ID], _grasp([0, 0, 0], Z, 0.3 * hz, Y, 2 * hy)), (0.15, 0.35)


def _tool(rng, r_range, hl_range, head_half_lo, head_half_hi, head_y_shift=False, handle_rgba=(0.45, 0.3, 0.15),
          head_rgba=(0.6, 0.6, 0.65), overlap=0.006):
    """Handle capsule along x centred at the origin, head box at +x with its bottom level with the handle's."""
    r, hl = rng.uniform(*r_range), rng.uniform(*hl_range)
    hh = rng.uniform(head_half_lo, head_half_hi)
    xh = hl + r + hh[0] - overlap
    yh = hh[1] - r if head_y_shift else 0.0
    zh = -r + hh[2]
    head = _box(hh, [xh, yh, zh], rgba=_colour(rng, head_rgba))
    handle = _capsule(r, hl, quat=Q_Z_TO_X, rgba=_colour(rng, handle_rgba))
    grasp = _grasp([-0.2 * hl, 0, 0], X, 0.6 * hl, Y, 2 * r)
    return [head, handle], grasp, (xh, yh, zh), hh


def _spatula(rng):
    geoms, grasp, (xh, yh, zh), hh = _tool(rng, (0.009, 0.012), (0.05, 0.07), [0.035, 0.03, 0.0025],
                                            [0.05, 0.04, 0.003], overlap=0.01)
    tool = ToolAnnotation(np.array([[xh + hh[0], 0, zh]]), np.array([X]), ("push",))
    return (geoms, [Q_ID], grasp, tool), (0.05, 0.15)


def _hammer(rng):
    geoms, grasp, (xh, yh, zh), hh = _tool(rng, (0.01, 0.013), (0.06, 0.08), [0.012, 0.035, 0.013],
                                            [0.016, 0.05, 0.016])
    tool = ToolAnnotation(np.array([[xh, hh[1], zh], [xh, -hh[1], zh]]), np.array([Y, -Y]), ("poke", "poke"))
    return (geoms, [Q_ID], grasp, tool), (0.2, 0.5)


def _knife(rng):
    geoms, grasp, (xh, yh, zh), hh = _tool(rng, (0.009, 0.011), (0.04, 0.055), [0.05, 0.01, 0.0015],
                                            [0.07, 0.016, 0.002], head_rgba=(0.8, 0.8, 0.85), overlap=0.008)
    tool = ToolAnnotation(np.array([[xh + hh[0], 0, zh], [xh, -hh[1], zh]]), np.array([X, -Y]), ("poke", "cut"))
    return (geoms, [Q_ID], grasp, tool), (0.05, 0.15)


def _hook(rng):
    geoms, grasp, (xh, yh, zh), hh = _tool(rng, (0.008, 0.011), (0.07, 0.09), [0.008, 0.025, 0.01],
                                            [0.01, 0.035, 0.012], head_y_shift=True, head_rgba=(0.3, 0.3, 0.35),
                                            overlap=0.005)
    # the inner (-x) face of the part of the hook sticking out sideways, pulled towards the handle
    tool = ToolAnnotation(np.array([[xh - hh[0], yh + hh[1] / 2, zh]]), np.array([-X]), ("hook",))
    return (geoms, [Q_ID], grasp, tool), (0.05, 0.2)


def _brush(rng):
    geoms, grasp, (xh, yh, zh), hh = _tool(rng, (0.009, 0.012), (0.055, 0.07), [0.015, 0.04, 0.015],
                                            [0.02, 0.055, 0.02], head_rgba=(0.2, 0.2, 0.2))
    # front face centre (push-sweep) and the back face beside the handle (pull-sweep)
    tool = ToolAnnotation(np.array([[xh + hh[0], 0, zh], [xh - hh[0], 0.6 * hh[1], zh]]), np.array([X, -X]),
                          ("sweep", "sweep"))
    return (geoms, [Q_ID], grasp, tool), (0.08, 0.2)


def _container(rng, half_lo, half_hi, height_range, open_walls, base_rgba):
    """Bottom plate + four walls (module doc order); walls listed in open_walls are tiny placeholders."""
    hx, hy = rng.uniform(half_lo, half_hi)
    h = rng.uniform(*height_range)
    t = WALL_HALF
    rgba = _colour(rng, base_rgba)
    zc = 2 * t + h / 2
    walls = [
        _box([hx, hy, t], [0, 0, t], rgba),
        _box([t, hy, h / 2], [hx - t, 0, zc], rgba),
        _box([t, hy, h / 2], [-hx + t, 0, zc], rgba),
        _box([hx - 2 * t, t, h / 2], [0, hy - t, zc], rgba),
        _box([hx - 2 * t, t, h / 2], [0, -hy + t, zc], rgba),
    ]
    opening = np.zeros(3)
    for w in open_walls:
        walls[w] = Geom("box", np.full(3, TINY), np.array([0, 0, t]), Q_ID.copy(), np.zeros(4), used=False)
        opening += [X, -X, Y, -Y][w - 1]
    x_lo = -hx + (0 if 2 in open_walls else 2 * t)
    x_hi = hx - (0 if 1 in open_walls else 2 * t)
    y_lo = -hy + (0 if 4 in open_walls else 2 * t)
    y_hi = hy - (0 if 3 in open_walls else 2 * t)
    interior = ContainerInterior(np.array([(x_lo + x_hi) / 2, (y_lo + y_hi) / 2, 2 * t + h / 2]),
                                 np.array([(x_hi - x_lo) / 2, (y_hi - y_lo) / 2, h / 2]), opening)
    return walls, interior


def _open_box(rng):
    return _container(rng, [0.085, 0.075], [0.11, 0.1], (0.045, 0.07), (), (0.6, 0.45, 0.3)), (0.3, 0.6)


def _basket(rng):
    return _container(rng, [0.09, 0.07], [0.12, 0.09], (0.06, 0.09), (), (0.7, 0.55, 0.3)), (0.2, 0.4)


def _tray(rng):
    return _container(rng, [0.11, 0.08], [0.14, 0.11], (0.012, 0.02), (), (0.3, 0.3, 0.35)), (0.2, 0.5)


def _rack(rng):
    return _container(rng, [0.1, 0.07], [0.13, 0.09], (0.02, 0.035), (1, 2), (0.75, 0.75, 0.8)), (0.2, 0.5)


def _dustpan(rng):
    return _container(rng, [0.08, 0.09], [0.1, 0.12], (0.03, 0.05), (1,), (0.2, 0.3, 0.7)), (0.15, 0.3)


def _bin(rng):
    return _container(rng, [0.08, 0.08], [0.1, 0.1], (0.08, 0.1), (), (0.3, 0.55, 0.35)), (0.3, 0.6)


@dataclass(frozen=True)
class KindInfo:
    category: str  # "object" | "tool" | "container"
    split: str  # "train" | "eval"
    builder: object


KINDS: dict[str, KindInfo] = {
    "apple": KindInfo("object", "train", _apple),
    "orange": KindInfo("object", "train", _orange),
    "lemon": KindInfo("object", "train", _lemon),
    "banana": KindInfo("object", "train", _banana),
    "bottle": KindInfo("object", "train", _bottle),
    "can": KindInfo("object", "train", _can),
    "marker": KindInfo("object", "train", _marker),
    "brick": KindInfo("object", "train", _brick),
    "cube": KindInfo("object", "train", _cube),
    "cereal_box": KindInfo("object", "train", _cereal_box),
    "sponge": KindInfo("object", "train", _sponge),
    "mug": KindInfo("object", "train", _mug),
    "carrot": KindInfo("object", "eval", _carrot),
    "spatula": KindInfo("tool", "train", _spatula),
    "hammer": KindInfo("tool", "train", _hammer),
    "knife": KindInfo("tool", "train", _knife),
    "hook": KindInfo("tool", "train", _hook),
    "brush": KindInfo("tool", "eval", _brush),
    "open_box": KindInfo("container", "train", _open_box),
    "basket": KindInfo("container", "train", _basket),
    "tray": KindInfo("container", "train", _tray),
    "rack": KindInfo("container", "train", _rack),
    "dustpan": KindInfo("container", "eval", _dustpan),
    "bin": KindInfo("container", "eval", _bin),
}
KIND_NAMES: tuple = tuple(KINDS)  # asset_kind ids index this tuple
EVAL_KINDS: tuple = tuple(k for k, v in KINDS.items() if v.split == "eval")
SPLITS = ("train", "eval", "all")
FRICTION_RANGE = (0.6, 1.2)


def kind_id(kind: str) -> int:
    """Integer id of `kind` (index into KIND_NAMES)."""
    if kind not in KINDS:
        raise KeyError(f"unknown asset kind {kind!r}; known: {KIND_NAMES}")
    return KIND_NAMES.index(kind)


def kinds(category: str | None = None, split: str = "all") -> list[str]:
    """Kind names of a category ("object", "tool", "container" or None for all) in a split."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if category not in (None, "object", "tool", "container"):
        raise ValueError(f"category must be 'object', 'tool', 'container' or None, got {category!r}")
    return [k for k, v in KINDS.items()
            if (category is None or v.category == category) and (split == "all" or v.split == split)]


def sample(kind: str, rng: np.random.Generator, split: str = "all") -> AssetInstance:
    """A random instance of `kind` (sizes, mass, friction, colour randomised within physical ranges).

    split: "train" refuses evaluation-only kinds (EVAL_KINDS), "eval" refuses training kinds, "all" allows both.
    """
    if kind not in KINDS:
        raise KeyError(f"unknown asset kind {kind!r}; known: {KIND_NAMES}")
    info = KINDS[kind]
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if split != "all" and info.split != split:
        raise ValueError(f"asset kind {kind!r} belongs to the {info.split!r} split, not {split!r}")
    built, mass_range = info.builder(rng)
    mass = rng.uniform(*mass_range)
    friction = np.array([rng.uniform(*FRICTION_RANGE), 0.005, 0.0001])
    if info.category == "container":
        geoms, interior = built
        return _finish(kind, "container", geoms, mass, friction, [Q_ID], interior=interior)
    if len(built) == 3:
        geoms, rest, grasp = built
        tool = None
    else:
        geoms, rest, grasp, tool = built
    return _finish(kind, info.category, geoms, mass, friction, rest, grasp=grasp, tool=tool)
