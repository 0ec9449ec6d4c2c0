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

Round objects (spheres, lying capsules) never rest on their round surface alone: MuJoCo's condim-3
contacts have no rolling resistance, so a perfect sphere or cylinder is in neutral equilibrium and rolls
down any slope, and a container tilts by ~2e-4 rad under an off-centre load (soft contacts), after
which the object rolls towards its low side and tilts it further (an apple in a rack rolled 43 mm in
5 s, accelerating). Their box primitive therefore flattens their underside, as real fruit, cans and
bottles are flat or dented where they rest: a thin foot (FOOT_HALF_*) flush with the round bottom, or,
for kinds whose box is an end part (banana stalk, bottle and marker caps, carrot top), that end part
lowered until its bottom is flush with the capsule's. Static friction then holds them on small tilts.

Mass properties are computed analytically from the primitives (solid, uniform density) and summed, the
same convention MuJoCo uses when it infers inertia from geoms; the few primitives that overlap (a tool
handle entering its head) overlap by a few millimetres only. Tests check them against trimesh's mass
properties of the tessellated surface (a flat foot overlaps its round primitive by ~2% of the volume,
counted twice: a slightly heavier base). The inertia is given as principal moments `inertia` in the
principal frame `iquat` (MuJoCo's body_inertia / body_iquat), plus the full tensor about the COM.

Surface points are sampled analytically on the exact primitives (patches area-weighted, uniform on each)
and points lying inside or on another primitive are rejected, so every sample lies on the outer surface
of the union. The trimesh surface (`mesh`) is only built on demand (tests, visualisation).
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
# flat foot of round objects (fractions of the radius): half width 0.25 r, half height 0.15 r. Its top
# corners lie inside the round primitive (2 * 0.25^2 + 0.7^2 < 1); the bottom face protrudes at most
# 0.065 r (~2 mm) beyond a sphere, 0.03 r beyond a cylinder
FOOT_HALF_WIDTH = 0.25
FOOT_HALF_HEIGHT = 0.15

_C45 = float(np.cos(np.pi / 4))
_EYE3 = np.eye(3)
_EYE3.flags.writeable = False
Q_ID = np.array([1.0, 0.0, 0.0, 0.0])
Q_Z_TO_X = np.array([_C45, 0.0, _C45, 0.0])  # rotation about y by +90 deg: local z -> body x
Q_Z_TO_Y = np.array([_C45, -_C45, 0.0, 0.0])  # rotation about x by -90 deg: local z -> body y


# ----------------------------------------------------------------------------------------------
# small rotation helpers (wxyz quaternions)

def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """[..., 4] wxyz quaternion(s), any norm -> [..., 3, 3] rotation matrices."""
    q = np.asarray(q, dtype=float)
    if q.shape == (4,) and q[0] == 1.0 and not q[1:].any():  # the common case of a geom's identity pose
        return _EYE3.copy()
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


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
    _rot: np.ndarray | None = field(default=None, repr=False, compare=False)

    def rot(self) -> np.ndarray:
        """(3, 3) rotation geom -> body (computed once; the geom is immutable)."""
        if self._rot is None:
            object.__setattr__(self, "_rot", quat_to_mat(self.quat))
        return self._rot

    def part_areas(self) -> np.ndarray:
        """Areas of the surface patches sample_surface_batch draws from: a box's 6 faces (+x, -x, +y, -y, +z, -z),
        a capsule's cylinder and its two hemispherical caps together."""
        if self.type == "box":
            a, b, c = self.size
            return 4.0 * np.array([b * c, b * c, a * c, a * c, a * b, a * b])
        r, h = self.size[0], self.size[1]
        return np.array([4.0 * np.pi * r * h, 4.0 * np.pi * r * r])

    def volume(self) -> float:
        if self.type == "box":
            a, b, c = self.size
            return float(8.0 * a * b * c)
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
        """(2, 3) axis-aligned bounds after rotating the body by `rot` (3, 3) (identity if None).

        Closed form: a box of half extents s in world rotation Q spans |Q| s about its centre; a capsule
        spans |Q[:, 2]| h + r (the hull of corners() is the same set)."""
        q = self.rot() if rot is None else rot @ self.rot()
        centre = self.pos if rot is None else rot @ self.pos
        if self.type == "box":
            half = np.abs(q) @ self.size
        else:
            half = np.abs(q[:, 2]) * self.size[1] + self.size[0]
        return np.array([centre - half, centre + half])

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
    friction: np.ndarray
    bounds: np.ndarray
    rest_quats: np.ndarray
    rest_heights: np.ndarray
    grasp: GraspRegion | None = None
    tool: ToolAnnotation | None = None
    interior: ContainerInterior | None = None
    _mesh: trimesh.Trimesh | None = field(default=None, repr=False)
    _face_geom: np.ndarray | None = field(default=None, repr=False)
    _footprints: dict | None = field(default=None, repr=False)
    _packed: dict | None = field(default=None, repr=False)
    _mass_props: tuple | None = field(default=None, repr=False)
    _fp_halves: np.ndarray | None = field(default=None, repr=False)

    def _mass_properties(self) -> tuple:
        """(com, principal moments, iquat, tensor about the COM), computed on first use and cached."""
        if self._mass_props is None:
            self._mass_props = _mass_properties([g for g in self.geoms if g.used], self.mass)
        return self._mass_props

    @property
    def com(self) -> np.ndarray:
        return self._mass_properties()[0]

    @property
    def inertia(self) -> np.ndarray:
        return self._mass_properties()[1]

    @property
    def iquat(self) -> np.ndarray:
        return self._mass_properties()[2]

    @property
    def inertia_tensor(self) -> np.ndarray:
        return self._mass_properties()[3]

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
        """n points (n, 3) on the outer surface and their unit outward normals (n, 3), body frame.

        Exact (analytic) area-uniform samples on the primitives, see sample_surface_batch (this is a batch
        of one). Deterministic for a given rng.
        """
        pts, nrm = sample_surface_batch([self], n, [rng])
        return pts[0], nrm[0]

    def packed(self) -> dict:
        """The used primitives as fixed-size arrays (MAX_PRIMS rows, padding has zero area), cached."""
        if self._packed is None:
            used = [g for g in self.geoms if g.used]
            k = len(used)
            pk = dict(is_box=np.zeros(MAX_PRIMS, bool), size=np.zeros((MAX_PRIMS, 3)),
                      pos=np.zeros((MAX_PRIMS, 3)), rot=np.tile(_EYE3, (MAX_PRIMS, 1, 1)),
                      valid=np.zeros(MAX_PRIMS, bool), areas=np.zeros((MAX_PRIMS, 6)))
            for i, g in enumerate(used):
                pk["is_box"][i] = g.type == "box"
                pk["size"][i], pk["pos"][i], pk["rot"][i] = g.size, g.pos, g.rot()
                a = g.part_areas()
                pk["areas"][i, :len(a)] = a
            pk["valid"][:k] = True
            self._packed = pk
        return self._packed

    def footprint_halves(self) -> np.ndarray:
        """(R, 2) footprint half extents of every resting pose (read-only, cached)."""
        if self._fp_halves is None:
            self._fp_halves = np.stack([self.footprint(k)[1] for k in range(len(self.rest_quats))])
            self._fp_halves.flags.writeable = False
        return self._fp_halves

    def footprint(self, rest_index: int) -> tuple[np.ndarray, np.ndarray]:
        """Support-plane rectangle in resting pose `rest_index` before yaw: centre (2,), half extents (2,)."""
        if self._footprints is None:
            self._footprints = {}
        if rest_index not in self._footprints:
            rot = quat_to_mat(self.rest_quats[rest_index])
            boxes = np.stack([g.aabb(rot) for g in self.geoms if g.used])
            lo, hi = boxes[:, 0].min(0), boxes[:, 1].max(0)
            self._footprints[rest_index] = ((lo[:2] + hi[:2]) / 2, (hi[:2] - lo[:2]) / 2)
        c, h = self._footprints[rest_index]
        return c.copy(), h.copy()


MAX_PRIMS = 5  # primitives per asset (containers)
_PATCHES = 6  # patches per primitive: box faces +x, -x, +y, -y, +z, -z; capsule cylinder, caps (+ 4 empty)


def _surface_candidates(pk: dict, r: np.ndarray, u: np.ndarray):
    """Candidate surface samples of A assets at once.

    pk: packed arrays stacked over assets (is_box [A, K], size/pos [A, K, 3], rot [A, K, 3, 3], valid [A, K],
    areas [A, K, 6]); r [A, m] and u [A, m, 3] uniform [0, 1) numbers. Returns points, normals [A, m, 3]
    (body frame, exactly on the primitive they were drawn on) and keep [A, m]: False for points inside or
    on another primitive of the same asset (not on the outer surface of the union).
    """
    A, m = r.shape
    K = pk["size"].shape[1]
    cdf = np.cumsum(pk["areas"].reshape(A, -1), axis=1)
    cdf = cdf / cdf[:, -1:]
    # per-row searchsorted in one call: shift row a's cdf and draws by a
    off = np.arange(A)[:, None]
    flat = (cdf + off).ravel()
    patch = np.searchsorted(flat, (r + off).ravel(), side="right").reshape(A, m) - off * cdf.shape[1]
    patch = np.clip(patch, 0, cdf.shape[1] - 1)
    gi, part = patch // _PATCHES, patch % _PATCHES
    rows = np.arange(A)[:, None]
    is_box = pk["is_box"][rows, gi]
    size, pos, rot = pk["size"][rows, gi], pk["pos"][rows, gi], pk["rot"][rows, gi]
    any_box, any_cap = bool(is_box.any()), bool((~is_box).any())
    local, normal = np.empty((A, m, 3)), np.empty((A, m, 3))
    if any_box:
        # box: a uniform point on face `part` (axis part // 2, sign + for even)
        axis = part // 2
        sign = np.where(part % 2 == 0, 1.0, -1.0)
        onehot = axis[..., None] == np.arange(3)
        box_local = np.where(onehot, sign[..., None] * size, (2.0 * u - 1.0) * size)
        box_normal = np.where(onehot, sign[..., None], 0.0)
        local[:], normal[:] = box_local, box_normal
    if any_cap:
        # capsule: cylinder (part 0: angle, height) or caps (part 1: uniform direction, z = cos(polar) uniform)
        rad, hl = size[..., 0], size[..., 1]
        phi = 2.0 * np.pi * u[..., 0]
        zc = 2.0 * u[..., 1] - 1.0
        sc = np.sqrt(np.maximum(0.0, 1.0 - zc * zc))
        cyl = part == 0
        cap_normal = np.stack([np.where(cyl, 1.0, sc) * np.cos(phi), np.where(cyl, 1.0, sc) * np.sin(phi),
                               np.where(cyl, 0.0, zc)], -1)
        seg = np.where(cyl, hl * zc, np.where(zc >= 0, hl, -hl))
        cap_local = rad[..., None] * cap_normal
        cap_local[..., 2] += seg
        if any_box:
            local = np.where(is_box[..., None], local, cap_local)
            normal = np.where(is_box[..., None], normal, cap_normal)
        else:
            local, normal = cap_local, cap_normal
    pts = (rot @ local[..., None])[..., 0] + pos
    nrm = (rot @ normal[..., None])[..., 0]
    # signed distance of every point to every other primitive of its asset
    keep = pk["valid"][rows, gi] & (pk["areas"].reshape(A, -1)[rows, patch] > 0)
    for k in range(K if K > 1 else 0):  # a single primitive rejects nothing
        rk, ok, sk = pk["rot"][:, k], pk["pos"][:, k], pk["size"][:, k]
        col_box = pk["is_box"][:, k]
        lk = (pts - ok[:, None]) @ rk
        d = None
        if col_box.any():
            q = np.abs(lk) - sk[:, None]
            d = np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(-1), 0.0)
        if not col_box.all():
            z = np.clip(lk[..., 2], -sk[:, None, 1], sk[:, None, 1])
            d_cap = np.sqrt(lk[..., 0] ** 2 + lk[..., 1] ** 2 + (lk[..., 2] - z) ** 2) - sk[:, None, 0]
            d = d_cap if d is None else np.where(col_box[:, None], d, d_cap)
        other = pk["valid"][:, k, None] & (gi != k)
        keep &= ~other | (d > 1e-7)
    return pts, nrm, keep


def sample_surface_batch(assets: list, n: int, rngs: list, chunk: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """n surface points and outward unit normals per asset, [A, n, 3] each (body frames).

    Exact, area-uniform samples on the outer surface of each asset's union of primitives: a patch (box
    face, capsule cylinder or the two hemispherical caps) is drawn with probability proportional to its
    area, a point uniformly on it (closed form), and points inside or on another primitive of the asset
    are rejected. rngs: one np.random.Generator per asset (the same one may repeat); each asset's samples
    depend only on its own rng's draws, so the result is deterministic for given generators.
    """
    if n <= 0:
        raise ValueError(f"sample_surface: n must be positive, got {n}")
    A = len(assets)
    m = n + n // 4 + 16  # candidates per round (most assets keep > 90 %; the rest take another round)
    out_p, out_n = np.zeros((A, n, 3)), np.zeros((A, n, 3))
    have = np.zeros(A, int)
    n_used = np.array([int(a.packed()["valid"].sum()) for a in assets])
    for _ in range(50):
        todo = np.nonzero(have < n)[0]
        if todo.size == 0:
            break
        for k in np.unique(n_used[todo]):  # batches of assets with the same number of primitives
            group = todo[n_used[todo] == k]
            for start in range(0, group.size, chunk):
                idx = group[start:start + chunk]
                r = np.stack([rngs[a].random(m) for a in idx])
                u = np.stack([rngs[a].random((m, 3)) for a in idx])
                packs = [assets[a].packed() for a in idx]
                pk = {key: np.stack([p[key][:k] for p in packs]) for key in packs[0]}
                pts, nrm, keep = _surface_candidates(pk, r, u)
                for row, a in enumerate(idx):
                    sel = np.nonzero(keep[row])[0][:n - have[a]]
                    out_p[a, have[a]:have[a] + len(sel)] = pts[row, sel]
                    out_n[a, have[a]:have[a] + len(sel)] = nrm[row, sel]
                    have[a] += len(sel)
    short = np.nonzero(have < n)[0]
    if short.size:
        a = int(short[0])
        raise RuntimeError(f"sample_surface({assets[a].kind}): only {have[a]} of {n} points on the outer surface")
    return out_p, out_n


def _mass_properties(used: list, mass: float) -> tuple:
    """COM (3,), principal moments (3,), their frame iquat (4,) and the tensor about the COM (3, 3) of
    solid primitives sharing `mass` in proportion to their volumes."""
    vols = [g.volume() for g in used]
    total = sum(vols)
    masses = [mass * v / total for v in vols]
    com = sum(m * g.pos for g, m in zip(used, masses)) / mass
    tensor = np.zeros((3, 3))
    for g, m in zip(used, masses):
        r = g.rot()
        d = g.pos - com
        tensor += (r * np.diagonal(g.local_inertia(m))) @ r.T + m * (d @ d * _EYE3 - np.outer(d, d))
    moments, axes = np.linalg.eigh(tensor)
    if np.linalg.det(axes) < 0:
        axes[:, 0] = -axes[:, 0]
    return com, moments, mat_to_quat(axes), tensor


def _finish(kind: str, category: str, geoms: list, mass: float, friction: np.ndarray,
            rest_quats, grasp=None, tool=None, interior=None) -> AssetInstance:
    """Bounds, resting heights and footprints of a list of primitives (mass properties follow lazily)."""
    used = [g for g in geoms if g.used]
    boxes = np.stack([g.aabb() for g in used])
    bounds = np.stack([boxes[:, 0].min(0), boxes[:, 1].max(0)])
    rest_quats = np.array(rest_quats, float).reshape(-1, 4)
    heights, footprints = [], {}
    for k, q in enumerate(rest_quats):
        if np.array_equal(q, Q_ID):
            lo, hi = bounds
        else:
            rot = quat_to_mat(q)
            boxes = np.stack([g.aabb(rot) for g in used])
            lo, hi = boxes[:, 0].min(0), boxes[:, 1].max(0)
        heights.append(-lo[2])
        footprints[k] = ((lo[:2] + hi[:2]) / 2, (hi[:2] - lo[:2]) / 2)
    return AssetInstance(
        kind=kind, category=category, geoms=tuple(geoms), mass=float(mass), friction=friction, bounds=bounds,
        rest_quats=rest_quats, rest_heights=np.array(heights), grasp=grasp, tool=tool, interior=interior,
        _footprints=footprints)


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


def _flat_foot(r: float, center_z_of_axis: float, half_x: float, rgba) -> Geom:
    """A thin box flattening the underside of a round primitive of radius r (axis or centre at height
    center_z_of_axis): bottom face flush with the round bottom (z = center_z_of_axis - r), top corners
    inside the round shape. See module doc ("round objects")."""
    hz = FOOT_HALF_HEIGHT * r
    return _box([half_x, FOOT_HALF_WIDTH * r, hz], [0, 0, center_z_of_axis - r + hz], rgba=rgba)


def _sphere_object(rng, r_range, base_rgba):
    r = rng.uniform(*r_range)
    rgba = _colour(rng, base_rgba)
    cap = _capsule(r, SPHERE_HALF_LENGTH, rgba=rgba)
    foot = _flat_foot(r, 0.0, FOOT_HALF_WIDTH * r, rgba)
    return [foot, cap], [Q_ID], _grasp([0, 0, 0], Z, 0.0, Y, 2 * r)


def _lying_capsule(rng, r_range, hl_range, base_rgba, end=None, flush=True):
    """A capsule along x; `end` = (hx range, y/z fraction of r, side +1/-1, colour) adds an end box whose
    bottom is flush with the capsule's (it props the capsule so it cannot roll); without an end the box is
    a flat foot under the cylinder part. `flush=False` keeps the end box on the axis: the object can roll
    (the evaluation carrot, which the sweeping task pushes into a dustpan and which only ever lies on the
    table, never in a tilting container)."""
    r, hl = rng.uniform(*r_range), rng.uniform(*hl_range)
    rgba = _colour(rng, base_rgba)
    cap = _capsule(r, hl, quat=Q_Z_TO_X, rgba=rgba)
    if end is None:
        box = _flat_foot(r, 0.0, hl, rgba)
    else:
        hx_range, frac, side, col = end
        hx = rng.uniform(*hx_range)
        box = _box([hx, frac * r, frac * r], [side * (hl + r + hx - 0.004), 0, -(1 - frac) * r if flush else 0.0],
                   rgba=_colour(rng, col))
    return [box, cap], [Q_ID], _grasp([0, 0, 0], X, 0.6 * hl, Y, 2 * r)


def _box_object(rng, lo, hi, base_rgba, rest=(Q_ID,)):
    half = rng.uniform(lo, hi)
    box = _box(half, rgba=_colour(rng, base_rgba))
    close = Y if half[1] <= half[0] else X
    axis = X if half[1] <= half[0] else Y
    slide = max(0.0, half[int(np.argmax(axis))] - 0.02)
    return [box, _tiny("capsule")], list(rest), _grasp([0, 0, 0], axis, slide, close, 2 * min(half[0], half[1]))


def _apple(rng):
    return _sphere_object(rng, (0.030, 0.037), (0.75, 0.1, 0.1)), (0.12, 0.22)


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
                          end=((0.015, 0.02), 0.6, -1, (0.2, 0.6, 0.15)), flush=False), (0.04, 0.1)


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
