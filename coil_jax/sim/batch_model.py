"""Per-env randomised MJX models: one compiled program, E different scenes.

Mechanism
---------
MJX fixes at trace time everything that decides array *shapes* and control flow: geom types, the list of
candidate collision pairs (from contype/conaffinity/body tree, `collision_driver.geom_pairs`), the contact
count per pair, the kinematic tree. Those live in `mjx.Model` as numpy fields (pytree metadata). The
numeric fields (sizes, poses, masses, frictions, colours) are `jax.Array` leaves and may carry a batch
axis. So the scene MJCF is a single structural *template* with fixed slots (franka_scene.scene), and a
scene is a set of values for the slot rows of a few numeric fields:

* sampled per env (franka_scene.scene.SceneParams): `geom_size, geom_pos, geom_quat, geom_rgba,
  geom_friction` of the slot geoms, `body_mass, body_inertia, body_ipos, body_iquat, body_gravcomp` of the
  slot bodies (gravcomp makes the parked inactive slots weightless);
* derived here so the model stays self-consistent (what MuJoCo's compiler / mj_setConst would give):
  `geom_rbound` (read by MJX's `max_geom_pairs` broadphase and by the C engine's broadphase),
  `geom_aabb` (C midphase), `body_subtreemass`, `body_invweight0` (contact regulariser R),
  `dof_invweight0`.

`FieldRows` names which rows of which field are randomised (static, from the template); `SceneFields`
holds their values, leading axis E. Every one of the E envs may be a distinct scene; resampling scenes is
new *data* of the same shapes, so it never recompiles.

Two ways to use them, numerically identical:

* `batched_model(mjx_model, rows, fields) -> (model, in_axes)`: a full `mjx.Model` whose randomised
  fields have a leading axis E, and the matching `in_axes` tree for `jax.vmap` (Playground/Brax style).
* `merge_fields(mjx_model, rows, fields_i)`: inside a vmapped function, scatter one env's rows into the
  *closed-over* template. The env uses this: the template stays a compile-time constant (MJX runs 4-10x
  faster on the CPU with the model closed over than passed as an argument) and only the per-env rows
  travel as a pytree argument.

Compile cost: one program per (template, batch size E, control-step count), independent of which scenes
are in the batch. Measured with benchmarks/bench_sim.py (no persistent cache): the full scene's
E-env control step compiles in ~25-30 s on an H100 (E = 1 / 4096; the reference scene 18-47 s) and in
~100 s on the shared 2-core CPU (55-100 s for the reference). The persistent cache
(`coil_jax.enable_compilation_cache`) makes later processes load it in ~1 s.
"""
from __future__ import annotations

import copy
import dataclasses
from typing import Mapping

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

# Sampled per env.
GEOM_FIELDS = ("geom_size", "geom_pos", "geom_quat", "geom_rgba", "geom_friction")
BODY_FIELDS = ("body_mass", "body_inertia", "body_ipos", "body_iquat", "body_gravcomp")
# Derived from the sampled ones (kept consistent with what MuJoCo would compute).
DERIVED_GEOM_FIELDS = ("geom_rbound", "geom_aabb")
DERIVED_BODY_FIELDS = ("body_subtreemass", "body_invweight0")
DERIVED_DOF_FIELDS = ("dof_invweight0",)

# Trailing shape of one row of each field.
_ROW_SHAPE = {
    "geom_size": (3,), "geom_pos": (3,), "geom_quat": (4,), "geom_rgba": (4,), "geom_friction": (3,),
    "geom_rbound": (), "geom_aabb": (6,),
    "body_mass": (), "body_inertia": (3,), "body_ipos": (3,), "body_iquat": (4,), "body_gravcomp": (),
    "body_subtreemass": (), "body_invweight0": (2,),
    "dof_invweight0": (),
}

SceneFields = dict  # field name -> array [E, rows, *row_shape] (or [rows, *row_shape] for one env)


@dataclasses.dataclass(frozen=True)
class FieldRows:
    """Static row indices of the randomised fields of one template model.

    geom: [G] slot geom ids; body: [B] slot body ids (free bodies); subtree: body ids whose subtree mass
    changes (slot bodies and their ancestors, incl. world); dof: [D] dof ids of the slot bodies' joints.
    """

    geom: np.ndarray
    body: np.ndarray
    subtree: np.ndarray
    dof: np.ndarray

    def of(self, name: str) -> np.ndarray:
        if name.startswith("geom_"):
            return self.geom
        if name == "body_subtreemass":
            return self.subtree
        if name.startswith("body_"):
            return self.body
        if name.startswith("dof_"):
            return self.dof
        raise KeyError(name)


def field_rows(mj_model: mujoco.MjModel, geom_ids, body_ids) -> FieldRows:
    """FieldRows for randomising `geom_ids` and `body_ids` of `mj_model` (derived rows added)."""
    geom = np.asarray(geom_ids, dtype=np.int32).reshape(-1)
    body = np.asarray(body_ids, dtype=np.int32).reshape(-1)
    if geom.size and (geom.min() < 0 or geom.max() >= mj_model.ngeom):
        raise ValueError(f"geom_ids must lie in [0, {mj_model.ngeom}), got {geom}")
    if body.size and (body.min() < 1 or body.max() >= mj_model.nbody):
        raise ValueError(f"body_ids must lie in [1, {mj_model.nbody}) (not the world), got {body}")
    allowed = {int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_CAPSULE),
               int(mujoco.mjtGeom.mjGEOM_ELLIPSOID), int(mujoco.mjtGeom.mjGEOM_CYLINDER),
               int(mujoco.mjtGeom.mjGEOM_BOX)}
    bad = [int(g) for g in geom if int(mj_model.geom_type[g]) not in allowed]
    if bad:
        raise ValueError(f"randomised geoms must be primitives (sphere/capsule/ellipsoid/cylinder/box); "
                         f"geoms {bad} are not")
    subtree = set()
    for b in body:
        b = int(b)
        while True:
            subtree.add(b)
            if b == 0:
                break
            b = int(mj_model.body_parentid[b])
    dof = [d for b in body for d in range(mj_model.body_dofadr[b], mj_model.body_dofadr[b] + mj_model.body_dofnum[b])]
    return FieldRows(geom=geom, body=body, subtree=np.array(sorted(subtree), dtype=np.int32),
                     dof=np.array(dof, dtype=np.int32))


def rbound_aabb(geom_type: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounding-sphere radius [..] and local AABB [.., 6] (centre, half extents) of primitive geoms.

    geom_type: [G] int; size: [..., G, 3]. Matches MuJoCo's compiler for sphere/capsule/ellipsoid/
    cylinder/box (the centre of a primitive's AABB is its frame origin).
    """
    s = np.asarray(size, dtype=np.float64)
    t = np.broadcast_to(np.asarray(geom_type), s.shape[:-1])
    T = mujoco.mjtGeom
    r0, r1 = s[..., 0], s[..., 1]
    rbound = np.select(
        [t == T.mjGEOM_SPHERE, t == T.mjGEOM_CAPSULE, t == T.mjGEOM_ELLIPSOID, t == T.mjGEOM_CYLINDER,
         t == T.mjGEOM_BOX],
        [r0, r0 + r1, s.max(-1), np.sqrt(r0 ** 2 + r1 ** 2), np.linalg.norm(s, axis=-1)], default=np.nan)
    half = np.select(
        [t[..., None] == T.mjGEOM_SPHERE, t[..., None] == T.mjGEOM_CAPSULE,
         t[..., None] == T.mjGEOM_CYLINDER],
        [np.stack([r0, r0, r0], -1), np.stack([r0, r0, r0 + r1], -1), np.stack([r0, r0, r1], -1)],
        default=s)  # box and ellipsoid: the size itself
    aabb = np.concatenate([np.zeros_like(half), half], axis=-1)
    return rbound, aabb


def _check(name: str, value, E: int, n_rows: int) -> np.ndarray:
    """`value` as [E, n_rows, *row_shape]; a per-env layout with extra axes (e.g. dof_invweight0 as
    [E, S, 6]) is accepted if it holds the same entries per env."""
    value = np.asarray(value, dtype=np.float64)
    want = (E, n_rows) + _ROW_SHAPE[name]
    if value.ndim < 1 or value.shape[0] != E or value.size != int(np.prod(want)):
        raise ValueError(f"{name}: expected shape {list(want)}, got {list(value.shape)}")
    return value.reshape(want)


def scene_fields(mj_model: mujoco.MjModel, rows: FieldRows, values: Mapping[str, np.ndarray]) -> SceneFields:
    """All randomised rows for E envs: the sampled `values` plus the derived fields (host, numpy).

    values: `GEOM_FIELDS` each [E, G, *row] and `BODY_FIELDS` each [E, B, *row] (G = len(rows.geom),
    B = len(rows.body)); optionally `geom_rbound`, `geom_aabb`, `body_invweight0`, `dof_invweight0` if the
    sampler already computed them (franka_scene.scene does), else they are computed here: rbound/aabb in
    closed form, invweight0 with `mj_setConst` on a scratch copy of `mj_model`, one env at a time (as
    MuJoCo would after changing masses). `body_subtreemass` is always summed here over the body tree.
    Returns float32 arrays for every field of the five *_FIELDS tuples.
    """
    missing = [k for k in GEOM_FIELDS + BODY_FIELDS if k not in values]
    if missing:
        raise ValueError(f"scene_fields: missing fields {missing}")
    E = int(np.shape(values["geom_size"])[0])
    n_rows = {"geom": len(rows.geom), "body": len(rows.body), "dof": len(rows.dof)}
    out = {}
    for k in GEOM_FIELDS + BODY_FIELDS + DERIVED_GEOM_FIELDS + ("body_invweight0", "dof_invweight0"):
        if k in values:
            out[k] = _check(k, values[k], E, n_rows[k.split("_")[0]])
    for k in ("geom_quat", "body_iquat"):
        out[k] = out[k] / np.linalg.norm(out[k], axis=-1, keepdims=True)
    if "geom_rbound" not in out or "geom_aabb" not in out:
        out["geom_rbound"], out["geom_aabb"] = rbound_aabb(mj_model.geom_type[rows.geom], out["geom_size"])

    # Subtree masses: every body's mass plus its descendants' (parents have lower ids in MuJoCo).
    mass = np.broadcast_to(mj_model.body_mass, (E, mj_model.nbody)).copy()
    mass[:, rows.body] = out["body_mass"]
    for b in range(mj_model.nbody - 1, 0, -1):
        mass[:, mj_model.body_parentid[b]] += mass[:, b]
    out["body_subtreemass"] = mass[:, rows.subtree]

    if "body_invweight0" not in out or "dof_invweight0" not in out:
        m = copy.deepcopy(mj_model)  # scratch: mj_setConst rewrites many constants
        d = mujoco.MjData(m)
        inv = np.empty((E, len(rows.body), 2))
        dinv = np.empty((E, len(rows.dof)))
        for e in range(E):
            for k in BODY_FIELDS:
                getattr(m, k)[rows.body] = out[k][e]
            mujoco.mj_setConst(m, d)
            inv[e] = m.body_invweight0[rows.body]
            dinv[e] = m.dof_invweight0[rows.dof]
        out["body_invweight0"], out["dof_invweight0"] = inv, dinv
    return {k: v.astype(np.float32) for k, v in out.items()}


def template_fields(mj_model: mujoco.MjModel, rows: FieldRows, E: int = 1) -> SceneFields:
    """The template's own values of the randomised rows, tiled to [E, ...] (a scene that changes nothing)."""
    out = {}
    for k in GEOM_FIELDS + BODY_FIELDS + DERIVED_GEOM_FIELDS + DERIVED_BODY_FIELDS + DERIVED_DOF_FIELDS:
        v = np.asarray(getattr(mj_model, k))[rows.of(k)].astype(np.float32)
        out[k] = np.broadcast_to(v, (E,) + v.shape).copy()
    return out


def merge_fields(mjx_model: mjx.Model, rows: FieldRows, fields: Mapping[str, jax.Array]) -> mjx.Model:
    """`mjx_model` with one env's randomised rows written in (traceable; call inside vmap).

    fields: name -> [rows, *row_shape] for one env. Rows not listed keep the template's (constant) values.
    """
    updates = {}
    for k, v in fields.items():
        base = getattr(mjx_model, k)
        idx = rows.of(k)
        if v.shape != (len(idx),) + base.shape[1:]:
            raise ValueError(f"merge_fields: {k} for one env must have shape "
                             f"{[len(idx), *base.shape[1:]]}, got {list(v.shape)}")
        updates[k] = jnp.asarray(base).at[idx].set(v.astype(base.dtype))
    return mjx_model.replace(**updates)


def batched_model(mjx_model: mjx.Model, rows: FieldRows, fields: Mapping[str, np.ndarray]
                  ) -> tuple[mjx.Model, mjx.Model]:
    """(model, in_axes): `mjx_model` with a leading batch axis E on every randomised field.

    fields: name -> [E, rows, *row_shape] (from `scene_fields`). `in_axes` is an `mjx.Model`-shaped tree
    with 0 on the batched fields and None elsewhere, for `jax.vmap(f, in_axes=(in_axes, ...))`.
    """
    E = None
    updates = {}
    for k, v in fields.items():
        v = jnp.asarray(v)
        if E is None:
            E = v.shape[0]
        if v.shape[0] != E:
            raise ValueError(f"batched_model: {k} has batch {v.shape[0]}, expected {E}")
        base = jnp.asarray(getattr(mjx_model, k))
        full = jnp.broadcast_to(base, (E,) + base.shape)
        updates[k] = full.at[:, rows.of(k)].set(v.astype(base.dtype))
    in_axes = jax.tree_util.tree_map(lambda _: None, mjx_model)
    in_axes = in_axes.replace(**{k: 0 for k in updates})
    return mjx_model.replace(**updates), in_axes


def apply_fields_to_mjmodel(mj_model: mujoco.MjModel, rows: FieldRows, fields: Mapping[str, np.ndarray],
                            i: int | None = None) -> mujoco.MjModel:
    """Write one env's randomised rows (env `i` of a batch, or an un-batched dict) into `mj_model` in place.

    For running the same scene in MuJoCo's C engine (tests, rendering). Returns `mj_model`.
    """
    for k, v in fields.items():
        v = np.asarray(v)
        if i is not None:
            v = v[i]
        getattr(mj_model, k)[rows.of(k)] = v
    return mj_model
