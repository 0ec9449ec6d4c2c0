"""Grasp planning from an object's geometry (one env; vmap over the batch).

The asset library annotates every object and tool with a grasp region (franka_scene.assets.GraspRegion,
body frame): a segment `center +- half_length * axis` along which the fingers may close along `close_dir`,
the object being `width` wide there (antipodal: the two pad contacts face each other across the object,
and `width` fits the stroke). We sample a point on that segment, close the fingers along the world image of
`close_dir`, and approach along the direction orthogonal to it that is closest to straight down (the
least obstructed side on a table or inside an open container). The TCP frame (franka_scene.robot) has z =
approach direction and y = finger closing direction.

Clear of walls and neighbours (`plan_slot_grasp`, what the collector uses): the gripper is modelled as
three boxes (each finger's pad + link, and the hand; franka_scene.robot) with the fingers opened to the
planned pre-shape, each swept along the approach from the pre-grasp pose to the grasp (a box elongated along
its own z axis). Obstacles (`slot_obstacles`) are the other objects' bounding boxes and the containers'
plates and walls, derived from their bounds and interior box (an open side has no wall); the walls of the
grasped object's own container reach far outwards, so a finger cannot straddle a wall. The clearance of a
grasp is the smallest face-axis separating gap between any gripper box and any obstacle (> 0 proves them
disjoint, and is a lower bound of the distance). Candidates: the annotated closing direction at the sampled
slide and at both ends of the slide range, and closing along the object's two other body axes where its
bounding box fits the stroke and is centred on the grasp (not across a mug's handle); each with the
pre-shape margin in full or at 60%, the approach straight or tilted by 20 / 35 degrees about the closing
axis either way (the pads stay on the same faces, the hand swings away from a wall), and the TCP at the
grasp or 12 mm higher (only while the pads still reach well below the grasp centre). They are ordered by a
preference cost (narrower, tilted, higher, other axis); the first whose clearance reaches `clear_target`
(8 mm) is taken, else the clearest. A grasp whose clearance is
negative (the gripper would hit a wall or a neighbour on the way down) is not ok, and the collector then
prefers another object. The pad tips stay above the support under the object (the table, or the container's
floor plate, 8 mm above it) and, given the object's bounding box, the hand's underside above its top.
All of it is fixed-shape JAX (the candidates are a static list, vmapped).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from coil_jax.data import trajectory as tr
from franka_scene import robot as _robot

PAD_HALF_LENGTH = float(_robot.PAD_HALF[2])   # m: the pads reach this far past the TCP
PAD_HALF_WIDTH = float(_robot.PAD_HALF[0])    # m: ... and this far sideways (tilted approach)
TABLE_CLEARANCE = 0.002   # m between the pad tips and the table at the grasp (the TCP reaches it within 1 mm)
HAND_CLEARANCE = 0.003    # m between the hand's underside and the grasped object's top at the grasp
# the hand box's underside, m behind the TCP along the approach (franka_scene.robot: hand box z in [0, 2 hz]
# of the hand frame, TCP at TCP_OFFSET)
HAND_BELOW_TCP = float(_robot.TCP_OFFSET[2] - 2 * _robot.HAND_HALF[2])
# Candidate grasps (plan_grasp with obstacles), each option with a preference cost; candidates are tried in
# order of their summed cost. Pre-shape margins (fractions of preshape_margin) and approach tilts (rad, about
# the closing axis: the pads stay on the same faces, the hand swings away from a wall).
MARGINS = ((1.0, 0.0), (0.6, 1.0))   # not narrower: the TCP lags 2-3.5 mm sideways while descending
TILTS = ((0.0, 0.0), (0.35, 1.5), (-0.35, 1.5), (0.6, 3.0), (-0.6, 3.0))
# TCP raised (m, back along the approach) so the hand clears a wall top; only while the grasp centre stays
# >= RAISE_REACH above the pad tips (round objects must be held at their widest).
RAISES = ((0.0, 0.0), (0.012, 2.0))
RAISE_REACH = 0.015
# Closing along the object's other body axes (bounding-box width; e.g. through a mug's handle, or a lying
# capsule end to end) is less sure than the annotated grasp: it costs a little more than a narrower margin.
ALT_DIR_COST = 1.2
ALT_DIR_CENTRED = 0.003   # m: ... and only along an axis on which the bounding box is centred on the grasp
SLIDE_FIXED = (-1.0, 1.0)   # fixed slide candidates, as fractions of slide_frac * half_length
WALL_REACH = 0.1          # m: the walls of the grasped object's container are extended this far outwards
CLEAR_TARGET = 0.008      # m: a candidate this clear of every obstacle is taken without looking further


def frame_from_axes(z: jax.Array, y: jax.Array) -> jax.Array:
    """Rotation [3, 3] with columns (x, y, z), z given, y orthogonalised against z. z, y [3]."""
    z = z / jnp.linalg.norm(z)
    y = y - jnp.dot(y, z) * z
    y = y / jnp.maximum(jnp.linalg.norm(y), 1e-9)
    return jnp.stack([jnp.cross(y, z), y, z], -1)


def gripper_boxes(opening, sweep: float = 0.0):
    """The gripper's collision geometry in the TCP frame (z = approach, y = closing) with the fingers opened
    to `opening` (m, distance between the pad faces), as 3 boxes: each finger (its pad and link, franka_scene
    .robot, in one box: +y, -y) and the hand. Returns centres [3, 3], halves [3, 3]. sweep > 0 elongates each
    box backwards (-z) by sweep: the volume it sweeps while the TCP moves `sweep` along the approach
    (pre-grasp to grasp)."""
    ph, lh, hh = (np.asarray(v, np.float32) for v in (_robot.PAD_HALF, _robot.FINGER_LINK_HALF, _robot.HAND_HALF))
    tcp_z = float(_robot.TCP_OFFSET[2])
    link_z = 2 * hh[2] + lh[2] - tcp_z                       # link centre, TCP frame (the pad is centred at 0)
    z_lo, z_hi = min(-ph[2], link_z - lh[2]), max(ph[2], link_z + lh[2])
    f_half = np.array([max(ph[0], lh[0]), ph[1] + lh[1], (z_hi - z_lo) / 2], np.float32)
    q = 0.5 * jnp.asarray(opening, jnp.float32)
    fy = q + f_half[1]
    zero = jnp.zeros_like(q)
    fz = zero + (z_lo + z_hi) / 2
    centres = jnp.stack([jnp.stack([zero, fy, fz]), jnp.stack([zero, -fy, fz]),
                         jnp.stack([zero, zero, zero + hh[2] - tcp_z])])
    halves = jnp.asarray(np.stack([f_half, f_half, hh]))
    centres = centres.at[:, 2].add(-0.5 * sweep)
    halves = halves.at[:, 2].add(0.5 * sweep)
    return centres, halves


def clearance(pos, rot, box_c, box_h, obstacles) -> jax.Array:
    """Smallest gap [] between gripper boxes (TCP-frame centres box_c [P, 3], halves box_h [P, 3], the TCP
    at pos [3] with rotation rot [3, 3]) and the masked obstacle boxes (centres [B, 3], rotations [B, 3, 3],
    halves [B, 3], mask [B]; +inf when none). Each pair's gap is the largest separation of the boxes'
    projections on their 6 face normals: > 0 proves them disjoint and is <= their distance; <= 0 may still
    be disjoint (the 9 edge-edge axes are not tried: conservative)."""
    oc, orot, oh, omask = obstacles
    m = jnp.abs(jnp.einsum("ki,bkj->bij", rot, orot))                        # |R1^T R2| [B, 3, 3]
    d = oc[None] - (pos + box_c @ rot.T)[:, None]                              # [P, B, 3] world
    d1 = jnp.abs(jnp.einsum("pbk,ki->pbi", d, rot))                            # gripper box frame
    d2 = jnp.abs(jnp.einsum("pbk,bkj->pbj", d, orot))                          # obstacle frame
    gap1 = d1 - box_h[:, None] - jnp.einsum("bij,bj->bi", m, oh)[None]
    gap2 = d2 - jnp.einsum("bij,pi->pbj", m, box_h) - oh[None]
    gap = jnp.maximum(jnp.max(gap1, -1), jnp.max(gap2, -1))                     # [P, B]
    return jnp.min(jnp.where(omask[None], gap, jnp.inf))


def _aabb_width(bounds, d):
    """Extent [] of a body-frame AABB bounds [2, 3] along the body-frame unit direction d [3]."""
    return jnp.sum(jnp.abs(d) * (bounds[1] - bounds[0]))


def plan_grasp(key: jax.Array, obj_pos: jax.Array, obj_rot: jax.Array, center: jax.Array, axis: jax.Array,
               half_length: jax.Array, close_dir: jax.Array, width: jax.Array, home_rot: jax.Array, *,
               table_z: float, stroke: float, slide_frac: float = 0.6, pregrasp_dist: float = 0.1,
               preshape_margin: float = 0.025, bounds: jax.Array | None = None, floor_z: jax.Array | None = None,
               obstacles: tuple | None = None, clear_target: float = CLEAR_TARGET) -> dict:
    """A top-biased antipodal grasp of one object.

    obj_pos [3], obj_rot [3, 3] (world pose of the slot body); center, axis, close_dir [3], half_length,
    width [] (body-frame grasp region); home_rot [3, 3] (TCP orientation at home: of the two mirror
    grasps we take the one with the smaller wrist yaw change).
    Optional: bounds [2, 3] (the object's body-frame AABB: adds the candidates closing along its other two
    body axes and keeps the hand above its top); floor_z [] (height of the support under the object, >=
    table_z: a container's floor); obstacles (centres [B, 3], rotations [B, 3, 3], halves [B, 3], mask [B]:
    boxes the gripper must not touch; see slot_obstacles). Without these: the annotated grasp only, as
    sampled, opened to width + preshape_margin.
    Returns dict: pos [3], quat [4] (TCP at the grasp), pre_pos [3] (pregrasp_dist back along the approach),
    approach [3] (unit), opening [] (m, pre-shape: pad distance on the way down), clearance [] (m, to the
    obstacles; +inf without), candidate [] int, ok [] bool (width fits the stroke, the approach points
    downwards and the clearance is >= 0).
    """
    down = jnp.array([0.0, 0.0, -1.0])
    s_rand = jax.random.uniform(key, (), minval=-slide_frac, maxval=slide_frac)
    floor = jnp.asarray(table_z, jnp.float32) if floor_z is None else jnp.maximum(floor_z, table_z)
    # candidates: (body closing dir, width, slide, margin, recentre on the AABB along the closing dir)
    dirs, widths, recentre = [close_dir], [width], [False]
    if bounds is not None:
        d1 = jnp.cross(axis, close_dir)
        d1 = d1 / jnp.maximum(jnp.linalg.norm(d1), 1e-9)
        dirs += [d1, axis]
        widths += [_aabb_width(bounds, d1), _aabb_width(bounds, axis)]
        recentre += [True, True]
    slides = [s_rand] + [slide_frac * f for f in SLIDE_FIXED] if obstacles is not None else [s_rand]
    margins = MARGINS if obstacles is not None else ((1.0, 0.0),)
    tilts = TILTS if obstacles is not None else ((0.0, 0.0),)
    raises = RAISES if obstacles is not None else ((0.0, 0.0),)
    cand = [(mc + tc + rc_ + (ALT_DIR_COST if rc else 0.0), (d, w, rc, s, preshape_margin * mf, tilt, r))
            for mf, mc in margins for tilt, tc in tilts for r, rc_ in raises
            for d, w, rc in zip(dirs, widths, recentre) for s in (slides if not rc else slides[:1])]
    cand = [c for _, c in sorted(cand, key=lambda c: c[0])]              # stable: ties keep the listed order
    D = jnp.stack([jnp.asarray(c[0], jnp.float32) for c in cand])
    W = jnp.stack([jnp.asarray(c[1], jnp.float32) for c in cand])
    RC = jnp.asarray([c[2] for c in cand])
    Sl = jnp.stack([jnp.asarray(c[3], jnp.float32) for c in cand])
    M = jnp.asarray([c[4] for c in cand], jnp.float32)
    TL = jnp.asarray([c[5] for c in cand], jnp.float32)
    RS = jnp.asarray([c[6] for c in cand], jnp.float32)
    mid = None if bounds is None else 0.5 * (bounds[0] + bounds[1])
    corners = obj_box = None
    if bounds is not None:
        sel = jnp.asarray(np.array(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij")).reshape(3, 8).T)
        corners_b = jnp.where(sel == 1, bounds[1], bounds[0])                     # [8, 3] body frame
        corners = obj_pos + corners_b @ obj_rot.T
        obj_box = ((obj_pos + obj_rot @ mid)[None], obj_rot[None], (0.5 * (bounds[1] - bounds[0]))[None],
                   jnp.ones(1, bool))

    def one(d, w, rc, s, m, tilt, raise_):
        c_b = center + jnp.where(rc, 0.0, s) * half_length * axis
        if mid is not None:
            c_b = jnp.where(rc, c_b + jnp.dot(mid - c_b, d) * d, c_b)
        c_w = obj_pos + obj_rot @ c_b
        n_w = obj_rot @ d
        n_w = n_w / jnp.maximum(jnp.linalg.norm(n_w), 1e-9)
        a = down - jnp.dot(down, n_w) * n_w
        # Closing direction vertical (object lying so): no downward approach exists; approach along the
        # grasp axis' horizontal normal instead and flag the grasp as not ok.
        a_norm = jnp.linalg.norm(a)
        ok_dir = a_norm > 0.5                                      # approach within 60 deg of vertical
        fallback = jnp.cross(n_w, obj_rot @ axis)
        fallback = jnp.where(jnp.linalg.norm(fallback) > 1e-3, fallback, jnp.cross(n_w, jnp.array([1.0, 0.0, 0.0])))
        a = jnp.where(a_norm > 1e-3, a / jnp.maximum(a_norm, 1e-9),
                      fallback / jnp.maximum(jnp.linalg.norm(fallback), 1e-9))
        a0 = a
        a = jnp.cos(tilt) * a + jnp.sin(tilt) * jnp.cross(n_w, a)          # tilt about the closing axis
        ok_dir = ok_dir & (jnp.dot(a, down) > 0.5)
        y = jnp.where(jnp.dot(n_w, home_rot[:, 1]) < 0, -n_w, n_w)
        rot = frame_from_axes(a, y)
        # Keep the pad tips above the support: TCP height >= the pad's reach below it + clearance.
        min_z = floor + PAD_HALF_LENGTH * jnp.abs(a[2]) + PAD_HALF_WIDTH * jnp.abs(rot[2, 0]) + TABLE_CLEARANCE
        pos = c_w.at[2].set(jnp.maximum(c_w[2], min_z))
        if corners is not None:
            # ... and the hand's underside above the object's top (measured along the untilted approach)
            rise = jnp.max((corners - pos) @ -a0)
            pos = pos - jnp.maximum(rise - (HAND_BELOW_TCP - HAND_CLEARANCE), 0.0) * a0
        pos = pos - raise_ * a
        reach = (raise_ == 0) | (jnp.dot(pos - c_w, -a) <= PAD_HALF_LENGTH - RAISE_REACH)
        opening = jnp.clip(w + m, 0.0, stroke)
        ok = ok_dir & reach & (w > 0) & (w < stroke - 0.005)
        if mid is not None:
            # another body axis only where the bounding box is centred on the grasp centre along it (no
            # handle or head on one side: a mug is not held across its handle)
            ok = ok & (~rc | (jnp.abs(jnp.dot(mid - center, d)) <= ALT_DIR_CENTRED))
        gc, gh = gripper_boxes(opening, pregrasp_dist)
        if obj_box is not None:
            # a tilted hand must not come down on the object's top
            ok = ok & (clearance(pos, rot, gc[2:], gh[2:], obj_box) >= -1e-4)
        if obstacles is None:
            clear = jnp.asarray(jnp.inf, jnp.float32)
        else:
            clear = clearance(pos, rot, gc, gh, obstacles)
        return pos, tr.mat_to_quat(rot), a, opening, clear, ok

    pos, quat, a, opening, clear, ok = jax.vmap(one)(D, W, RC, Sl, M, TL, RS)
    rank = jnp.arange(len(cand), dtype=jnp.float32)
    score = jnp.where(ok, jnp.minimum(clear, clear_target), -jnp.inf) - 1e-7 * rank
    i = jnp.argmax(score)
    ok_i = ok[i] & (clear[i] >= 0.0)
    return {"pos": pos[i], "quat": quat[i], "pre_pos": pos[i] - pregrasp_dist * a[i], "approach": a[i],
            "opening": opening[i], "clearance": clear[i], "candidate": i, "ok": ok_i}


def slot_obstacles(slot_pos, slot_rot, bounds, active, interior_center, interior_half, *, n_obj: int,
                   grasp_slot, support):
    """Obstacle boxes for grasping slot `grasp_slot` (one env). slot_pos [S, 3], slot_rot [S, 3, 3]; bounds
    [S, 2, 3] (body-frame AABBs); active [S]; interior_center / interior_half [S, 3] (containers' free
    volume, body frame); slots >= n_obj are containers; support []: the grasped object's container index
    (-1: the table). Returns (centres [B, 3], rotations [B, 3, 3], halves [B, 3], mask [B]) with B = n_obj +
    5 * (S - n_obj): every other active object's AABB, and every active container's plate and four walls
    (an open side's wall has zero thickness and is masked; the plate of the grasped object's own container
    is left to the floor height of plan_grasp)."""
    S = slot_pos.shape[0]
    lo, hi = bounds[:n_obj, 0], bounds[:n_obj, 1]
    oc = slot_pos[:n_obj] + jnp.einsum("sij,sj->si", slot_rot[:n_obj], 0.5 * (lo + hi))
    omask = active[:n_obj] & (jnp.arange(n_obj) != grasp_slot)
    blo, bhi = bounds[n_obj:, 0], bounds[n_obj:, 1]
    ilo, ihi = interior_center[n_obj:] - interior_half[n_obj:], interior_center[n_obj:] + interior_half[n_obj:]
    fl, top = ilo[:, 2], ihi[:, 2]
    st = lambda *v: jnp.stack(v, -1)
    boxes_lo = jnp.stack([st(blo[:, 0], blo[:, 1], blo[:, 2]), st(ihi[:, 0], blo[:, 1], fl),
                          st(blo[:, 0], blo[:, 1], fl), st(blo[:, 0], ihi[:, 1], fl),
                          st(blo[:, 0], blo[:, 1], fl)], 1)                        # [C, 5, 3] plate, +x, -x, +y, -y
    boxes_hi = jnp.stack([st(bhi[:, 0], bhi[:, 1], fl), st(bhi[:, 0], bhi[:, 1], top),
                          st(ilo[:, 0], bhi[:, 1], top), st(bhi[:, 0], bhi[:, 1], top),
                          st(bhi[:, 0], ilo[:, 1], top)], 1)
    # the grasped object's own container: its walls reach WALL_REACH outwards and sideways (a finger may not
    # straddle a wall: everything beyond a wall's inner face, below its top, is blocked)
    C = S - n_obj
    used = jnp.all(boxes_hi - boxes_lo > 1e-3, -1)
    out = jnp.array([[0, 0, 0], [1, 1, 0], [1, 1, 0], [1, 1, 0], [1, 1, 0]], jnp.float32) * WALL_REACH
    grow = (jnp.arange(C) == support)[:, None, None] * out
    side_lo = jnp.array([[0, 0, 0], [0, 1, 0], [1, 1, 0], [1, 0, 0], [1, 1, 0]], jnp.float32)
    side_hi = jnp.array([[0, 0, 0], [1, 1, 0], [0, 1, 0], [1, 1, 0], [1, 0, 0]], jnp.float32)
    boxes_lo = boxes_lo - grow * side_lo
    boxes_hi = boxes_hi + grow * side_hi
    crot = slot_rot[n_obj:]
    cc = slot_pos[n_obj:, None] + jnp.einsum("cij,ckj->cki", crot, 0.5 * (boxes_lo + boxes_hi))
    ch = 0.5 * (boxes_hi - boxes_lo)
    own = (jnp.arange(S - n_obj)[:, None] == support) & (jnp.arange(5)[None, :] == 0)
    cmask = active[n_obj:, None] & used & ~own
    return (jnp.concatenate([oc, cc.reshape(C * 5, 3)]),
            jnp.concatenate([slot_rot[:n_obj], jnp.repeat(crot, 5, axis=0)]),
            jnp.concatenate([0.5 * (hi - lo), ch.reshape(C * 5, 3)]),
            jnp.concatenate([omask, cmask.reshape(C * 5)]))


def support_floor_z(slot_pos, slot_rot, interior_center, interior_half, point, support, *, n_obj: int,
                    table_z: float):
    """Height [] of the support surface under `point` [3]: the table, or the floor plate of container
    `support` (>= 0) under it."""
    j = n_obj + jnp.maximum(support, 0)
    p_c, r_c = slot_pos[j], slot_rot[j]
    local = r_c.T @ (point - p_c)
    local = local.at[2].set(interior_center[j, 2] - interior_half[j, 2])
    return jnp.where(support >= 0, jnp.maximum((p_c + r_c @ local)[2], table_z), table_z)


def plan_slot_grasp(key, slot, slot_pos, slot_rot, lab: dict, home_rot, *, n_obj: int, table_z: float,
                    stroke: float, pregrasp_dist: float = 0.1, preshape_margin: float = 0.025,
                    slide_frac: float = 0.6) -> dict:
    """plan_grasp for slot `slot` of one env, clear of the env's other objects and containers (slot_obstacles)
    and above its support (support_floor_z). lab: the env's label arrays (grasp_*, bounds, active, support,
    interior_center, interior_half: collect.LABEL_FIELDS)."""
    sup = lab["support"][slot]
    obstacles = slot_obstacles(slot_pos, slot_rot, lab["bounds"], lab["active"], lab["interior_center"],
                               lab["interior_half"], n_obj=n_obj, grasp_slot=slot, support=sup)
    floor_z = support_floor_z(slot_pos, slot_rot, lab["interior_center"], lab["interior_half"], slot_pos[slot],
                              sup, n_obj=n_obj, table_z=table_z)
    return plan_grasp(key, slot_pos[slot], slot_rot[slot], lab["grasp_center"][slot], lab["grasp_axis"][slot],
                      lab["grasp_half_length"][slot], lab["grasp_close_dir"][slot], lab["grasp_width"][slot],
                      home_rot, table_z=table_z, stroke=stroke, slide_frac=slide_frac, pregrasp_dist=pregrasp_dist,
                      preshape_margin=preshape_margin, bounds=lab["bounds"][slot], floor_z=floor_z,
                      obstacles=obstacles)
