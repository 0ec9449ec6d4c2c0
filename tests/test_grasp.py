"""The grasp planner keeps the gripper clear of container walls and neighbours (coil_jax.data.grasp).

Synthetic scenes from the real asset builders (franka_scene.assets): an object inside a container, near a
wall. The planned gripper (the robot's five collision boxes, fingers opened to the planned pre-shape) is
checked against the container's actual wall geoms with an independent numpy separating-axis test, at
poses sampled along the whole descent from the pre-grasp to the grasp; pad tips above the container floor.
No MJX: the planner alone, jitted (a few seconds).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coil_jax.data import grasp as grasp_lib
from franka_scene import assets as A
from franka_scene import robot as R

N_OBJ, N_SLOT = 5, 7
STROKE, PRE, MARGIN = 0.085, 0.1, 0.025
HOME_ROT = np.diag([1.0, -1.0, -1.0])   # TCP pointing down (z = approach), as at the home pose


def _rotz(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _quat_mat(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _np_gap(c1, r1, h1, c2, r2, h2):
    """Independent SAT: the boxes are disjoint iff some axis separates their projections (returns the
    largest separation, > 0 iff disjoint)."""
    axes = [r1[:, i] for i in range(3)] + [r2[:, j] for j in range(3)]
    axes += [np.cross(r1[:, i], r2[:, j]) for i in range(3) for j in range(3)]
    best = -np.inf
    for a in axes:
        n = np.linalg.norm(a)
        if n < 1e-6:
            continue
        a = a / n
        best = max(best, abs((c2 - c1) @ a) - h1 @ np.abs(r1.T @ a) - h2 @ np.abs(r2.T @ a))
    return best


def _np_gripper(pos, rot, opening):
    """The gripper's collision boxes (world centre, rotation, half) from franka_scene.robot's constants."""
    q, ph, lh, hh = opening / 2, np.array(R.PAD_HALF), np.array(R.FINGER_LINK_HALF), np.array(R.HAND_HALF)
    tz = R.TCP_OFFSET[2]
    local = [([0, q + ph[1], 0], ph), ([0, -q - ph[1], 0], ph),
             ([0, q + 2 * ph[1] + lh[1], 2 * hh[2] + lh[2] - tz], lh),
             ([0, -q - 2 * ph[1] - lh[1], 2 * hh[2] + lh[2] - tz], lh), ([0, 0, hh[2] - tz], hh)]
    return [(pos + rot @ np.array(c, float), rot, h) for c, h in local]


def _scene(obj_kind, cont_kind, seed, offset_frac, yaw_c, rel_yaw, neighbour=None):
    """One env: container slot 5 at (0.5, 0.05) with yaw yaw_c; the object in it, its footprint pushed
    towards the interior's +y wall by offset_frac of the free play; optional second object."""
    rng = np.random.default_rng(seed)
    cont, obj = A.sample(cont_kind, rng), A.sample(obj_kind, rng)
    p_c = np.array([0.5, 0.05, 0.0])
    r_c = _rotz(yaw_c)
    it = cont.interior
    r_o_local = _rotz(rel_yaw)
    fc, fh = obj.footprint(0)
    ext = np.abs(r_o_local[:2, :2]) @ fh                                          # footprint AABB half, cont frame
    play = it.half[:2] - ext - 0.004
    assert np.all(play > 0), "object does not fit"
    # (with a neighbour: the object at the +x end of the interior, the neighbour beside it towards -x)
    c_local = it.center[:2] + np.array([play[0] - 0.02 if neighbour else 0.0, offset_frac * play[1]])
    o_local = np.concatenate([c_local - r_o_local[:2, :2] @ fc, [it.center[2] - it.half[2] + obj.rest_heights[0]]])
    slot_pos = np.zeros((N_SLOT, 3))
    slot_rot = np.tile(np.eye(3), (N_SLOT, 1, 1))
    slot_pos[:, 0] = -0.6                                                          # parked
    slot_pos[0], slot_rot[0] = p_c + r_c @ o_local, r_c @ r_o_local
    slot_pos[N_OBJ], slot_rot[N_OBJ] = p_c, r_c
    lab = {k: np.zeros((N_SLOT, 3)) for k in ("grasp_center", "grasp_axis", "grasp_close_dir",
                                               "interior_center", "interior_half")}
    lab.update(bounds=np.zeros((N_SLOT, 2, 3)), grasp_half_length=np.zeros(N_SLOT), grasp_width=np.zeros(N_SLOT),
               active=np.zeros(N_SLOT, bool), support=np.full(N_SLOT, -2, np.int32))
    objs = [(0, obj)]
    if neighbour is not None:
        # 5 mm beside the object towards -x
        nb = A.sample(neighbour, rng)
        x = c_local[0] - ext[0] - 0.005 - nb.bounds[1, 0]
        assert x + nb.bounds[0, 0] > it.center[0] - it.half[0] + 0.004, "neighbour does not fit"
        slot_pos[1] = p_c + r_c @ np.array([x, it.center[1], it.center[2] - it.half[2] + nb.rest_heights[0]])
        slot_rot[1] = r_c
        objs.append((1, nb))
    for s, a in objs:
        g = a.grasp
        lab["grasp_center"][s], lab["grasp_axis"][s], lab["grasp_close_dir"][s] = g.center, g.axis, g.close_dir
        lab["grasp_half_length"][s], lab["grasp_width"][s] = g.half_length, g.width
        lab["bounds"][s], lab["active"][s], lab["support"][s] = a.bounds, True, 0
    lab["bounds"][N_OBJ], lab["active"][N_OBJ], lab["support"][N_OBJ] = cont.bounds, True, -1
    lab["interior_center"][N_OBJ], lab["interior_half"][N_OBJ] = it.center, it.half
    # Each used wall as the half-space beyond its inner face (container frame), from the floor to its top
    # and 1 m out and sideways: a gripper box below the top must not reach past the face (nor straddle it).
    plate = cont.geoms[0]
    floor = plate.pos[2] + plate.size[2]
    walls = []
    for g in cont.geoms[1:]:
        if not g.used:
            continue
        k = int(np.argmin(g.size))                                                # the wall's normal axis
        sign = np.sign(g.pos[k])
        inner = g.pos[k] - sign * g.size[k]
        top = g.pos[2] + g.size[2]
        lo, hi = np.array([-1.0, -1.0, floor]), np.array([1.0, 1.0, top])
        lo[k], hi[k] = (inner, inner + 1.0) if sign > 0 else (inner - 1.0, inner)
        walls.append((p_c + r_c @ ((lo + hi) / 2), r_c, (hi - lo) / 2))
    floor_z = (p_c + r_c @ np.array([0, 0, floor]))[2]
    others = [(slot_pos[s] + slot_rot[s] @ a.bounds.mean(0), slot_rot[s], (a.bounds[1] - a.bounds[0]) / 2)
              for s, a in objs[1:]]
    return slot_pos, slot_rot, lab, walls, floor_z, others


@pytest.fixture(scope="module")
def planner():
    def plan(slot_pos, slot_rot, lab, obstacles=True):
        lab = {k: jnp.asarray(v) for k, v in lab.items()}
        if obstacles:
            return grasp_lib.plan_slot_grasp(jax.random.key(0), 0, jnp.asarray(slot_pos, jnp.float32),
                                             jnp.asarray(slot_rot, jnp.float32), lab, jnp.asarray(HOME_ROT),
                                             n_obj=N_OBJ, table_z=0.0, stroke=STROKE, pregrasp_dist=PRE,
                                             preshape_margin=MARGIN)
        # the planner before the clearance check: the annotated grasp, opened to width + margin, at the grasp
        # region's centre (no random slide along it: what it hits then depends on the case, not on the key)
        return grasp_lib.plan_grasp(jax.random.key(0), slot_pos[0], slot_rot[0], lab["grasp_center"][0],
                                    lab["grasp_axis"][0], lab["grasp_half_length"][0], lab["grasp_close_dir"][0],
                                    lab["grasp_width"][0], jnp.asarray(HOME_ROT), table_z=0.0, stroke=STROKE,
                                    slide_frac=0.0, pregrasp_dist=PRE, preshape_margin=MARGIN)
    return jax.jit(plan, static_argnames="obstacles")


def _min_gap(g, boxes):
    """Smallest numpy SAT gap between the gripper, at 11 poses from the pre-grasp to the grasp, and boxes."""
    pos, pre, rot, opening = (np.asarray(g[k], float) for k in ("pos", "pre_pos", "quat", "opening"))
    rot = _quat_mat(rot)
    gaps = [_np_gap(c, r, h, cw, rw, hw) for t in np.linspace(0, 1, 11)
            for c, r, h in _np_gripper(pre + t * (pos - pre), rot, float(opening)) for cw, rw, hw in boxes]
    return min(gaps)


CASES = [  # object, container, seed, offset towards the +y wall, container yaw, object yaw in it
    ("cube", "basket", 0, 0.5, 0.3, 0.0),
    ("apple", "open_box", 0, 0.5, 0.3, 0.0),
    ("brick", "tray", 0, 0.8, 0.3, np.pi / 2),
    ("lemon", "open_box", 1, 0.8, 0.3, 0.5),
    ("marker", "basket", 1, 0.5, 0.3, 0.0),
    ("sponge", "tray", 1, 0.8, 0.3, 0.5),
    ("mug", "basket", 1, 0.5, 0.3, 0.0),
]


@pytest.mark.parametrize("case", CASES, ids=[f"{c[0]}-{c[1]}" for c in CASES])
def test_planned_gripper_clear_of_container_walls(planner, case):
    slot_pos, slot_rot, lab, walls, floor_z, _ = _scene(*case)
    g = planner(slot_pos, slot_rot, lab)
    assert bool(g["ok"]), f"no clear grasp found (clearance {float(g['clearance']):.4f})"
    gap = _min_gap(g, walls)
    assert gap > 0.0, f"gripper meets a wall: SAT gap {gap:.4f} m"
    # the planner's own clearance is a lower bound of what the independent check finds
    assert float(g["clearance"]) <= gap + 1e-4
    # the fingers open wider than the object's extent along the closing direction (they pass over it)
    rot = _quat_mat(np.asarray(g["quat"], float))
    b = lab["bounds"][0]
    corners = np.array([[b[i, 0], b[j, 1], b[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    along = (slot_pos[0] + corners @ slot_rot[0].T) @ rot[:, 1]
    assert float(g["opening"]) >= along.max() - along.min() + 0.005
    # the pad tips stay above the container's floor plate (not the table 8 mm below it)
    tip_z = np.asarray(g["pos"]) + rot @ np.array([0, 0, R.PAD_HALF[2]])
    assert tip_z[2] >= floor_z - 1e-4


def test_cases_are_hard_for_the_annotated_grasp(planner):
    """The cases above would hit a wall with the annotated grasp opened to width + margin (the old
    planner) in most cases: the test above checks something. At the grasp region's centre all but the
    sponge in the tray do (it clears by 2.5 mm there, and hits at some of the planner's random slides)."""
    gaps = {}
    for case in CASES:
        slot_pos, slot_rot, lab, walls, _, _ = _scene(*case)
        gaps[case[:2]] = _min_gap(planner(slot_pos, slot_rot, lab, obstacles=False), walls)
    assert sum(g < 0 for g in gaps.values()) >= len(CASES) - 1, gaps


@pytest.mark.parametrize("seed,neighbour", [(0, "mug"), (1, "cube"), (2, "mug")])
def test_neighbour_in_the_container_is_avoided_or_flagged(planner, seed, neighbour):
    """A neighbour 5 mm beside the object, across its annotated closing direction: the annotated grasp's
    finger would land on it; the planned gripper clears it and the walls, or the grasp is flagged not ok."""
    slot_pos, slot_rot, lab, walls, _, others = _scene("cube", "basket", seed, 0.0, 0.2, np.pi / 2,
                                                       neighbour=neighbour)
    assert _min_gap(planner(slot_pos, slot_rot, lab, obstacles=False), others) < 0.0
    g = planner(slot_pos, slot_rot, lab)
    if bool(g["ok"]):
        assert _min_gap(g, walls + others) > 0.0
    else:
        assert float(g["clearance"]) < 0.0 and seed == 2     # (seed 2: the basket is too tight for the mug)


def test_no_clear_grasp_is_flagged():
    """An object pressed into a narrow slot (walls closer than a finger's thickness on both sides): not ok."""
    rng = np.random.default_rng(0)
    obj = A.sample("cube", rng)
    half = (obj.bounds[1] - obj.bounds[0]) / 2
    # two thin walls touching the cube on both sides along every horizontal direction: a tight sleeve
    walls = [(np.array([sx * (half[0] + 0.004), 0, 0.05]), np.eye(3), np.array([0.004, 0.2, 0.05])) for sx in (1, -1)]
    walls += [(np.array([0, sy * (half[1] + 0.004), 0.05]), np.eye(3), np.array([0.2, 0.004, 0.05])) for sy in (1, -1)]
    oc = jnp.asarray(np.stack([w[0] for w in walls]) + [0.5, 0, 0])
    obstacles = (oc, jnp.asarray(np.stack([w[1] for w in walls])), jnp.asarray(np.stack([w[2] for w in walls])),
                 jnp.ones(4, bool))
    g = grasp_lib.plan_grasp(jax.random.key(0), jnp.array([0.5, 0, half[2]]), jnp.eye(3), obj.grasp.center,
                             obj.grasp.axis, obj.grasp.half_length, obj.grasp.close_dir, obj.grasp.width,
                             jnp.asarray(HOME_ROT), table_z=0.0, stroke=STROKE, bounds=jnp.asarray(obj.bounds),
                             obstacles=obstacles)
    assert not bool(g["ok"]) and float(g["clearance"]) < 0


def test_without_obstacles_matches_the_annotated_grasp():
    """No bounds / obstacles: the plain annotated grasp (the oracle's call), opened to width + margin."""
    rng = np.random.default_rng(1)
    obj = A.sample("brick", rng)
    gr = obj.grasp
    g = grasp_lib.plan_grasp(jax.random.key(3), jnp.array([0.5, 0.1, 0.03]), jnp.eye(3), gr.center, gr.axis,
                             gr.half_length, gr.close_dir, gr.width, jnp.asarray(HOME_ROT), table_z=0.0,
                             stroke=STROKE, preshape_margin=MARGIN)
    np.testing.assert_allclose(float(g["opening"]), min(gr.width + MARGIN, STROKE), atol=1e-6)
    rot = _quat_mat(np.asarray(g["quat"], float))
    np.testing.assert_allclose(rot[:, 2], [0, 0, -1], atol=1e-6)                   # straight down
    assert abs(rot[:, 1] @ gr.close_dir) > 0.999 and bool(g["ok"])


def test_mug_is_not_held_across_its_handle(planner):
    """Other body axes are candidates only where the bounding box is centred on the grasp: never the mug's
    handle axis (body x), however close the walls."""
    for case in [c for c in CASES if c[0] == "mug"] + [("mug", "open_box", s, 0.8, 0.3, 0.0) for s in range(3)]:
        slot_pos, slot_rot, lab, _, _, _ = _scene(*case)
        g = planner(slot_pos, slot_rot, lab)
        closing_body = slot_rot[0].T @ _quat_mat(np.asarray(g["quat"], float))[:, 1]
        assert abs(closing_body[0]) < 0.1, (case, closing_body)
