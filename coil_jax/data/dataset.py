"""Sharded episode dataset, schema v3 (the contract is in docs/ARCHITECTURE.md).

Layout of a dataset directory::

    metadata.json        schema version, dims, field specs, cameras, assets, config, seed, code version,
                         and the list of complete shards
    shard_00000.npz      E_i episodes padded to T frames (uncompressed npz, one array per field)
    shard_00001.npz
    ...

A shard is written to ``.shard_XXXXX.npz.tmp`` and renamed when complete (``os.replace`` is atomic), and
``metadata.json`` is rewritten the same way, so a crash (Ctrl-C, kill -9) loses at most the shard being
written. A shard file with its final name is complete even if the metadata update after its rename was lost:
`ShardWriter` re-registers such files on resume.

The number of episodes E_i varies per shard (the collector keeps only successful episodes of a fixed batch
of attempts), every other dim is fixed by the metadata ``dims``.

Schema v2 adds what re-creates an episode in MuJoCo (coil_jax.data.render draws it): per-frame ``qpos``
of the whole scene model and the per-env scene rows ``scene_<field>`` (the randomised model rows of
coil_jax.sim.batch_model, which the env writes into the slot template), with ``metadata['scene']``
naming the template (franka_scene.scene.SceneConfig) and the row ids. They are optional as a group (all
or none): the collector always writes them, a dataset with no simulator behind it (coil_jax.data.synthetic)
has none. Schema v3 adds ``scene_body_gravcomp`` (the parked slots float weightless; franka_scene.scene
SceneConfig.parking). A dataset of an older schema is refused with a DatasetError naming the schema
version (re-collect it).

Reader API (used by the trainer)::

    ds = Dataset("data/default")      # validates metadata.json
    ds.num_episodes, ds.dims, ds.metadata
    shard = ds.load_shard(0)          # dict name -> np.ndarray, validated
    arrays = ds.load_all(["keypoints", "length"])   # concatenated over shards
    arrays = ds.load_all(FIELDS, mmap=("points",))  # points: a ShardedArray of memory maps (not in RAM)
    for ep in ds.episodes(): ...      # dicts of one episode, trimmed to its length
"""
from __future__ import annotations

import json
import os
import re
import subprocess
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

SCHEMA_VERSION = 3
METADATA_FILE = "metadata.json"
SHARD_RE = re.compile(r"^shard_(\d{5})\.npz$")


class DatasetError(ValueError):
    """A dataset file does not match the schema; the message names the file and the field."""


@dataclass(frozen=True)
class Field:
    """One array of a shard. `shape` names dims of `metadata['dims']` (E = episodes in this shard)."""

    shape: tuple[str, ...]
    dtype: str
    units: str
    frame: str
    doc: str


# The schema: every shard must hold exactly these arrays (plus any of OPTIONAL_FIELDS).
FIELDS: dict[str, Field] = {
    "length": Field(("E",), "int32", "frames", "-", "valid frames (control steps) of the episode"),
    "points": Field(("E", "T", "N", 3), "float16", "m", "base", "fused point cloud of the side cameras"),
    "points_mask": Field(("E", "T", "N"), "bool", "-", "-", "valid points (False = padding)"),
    "keypoints": Field(("E", "T", "M", 3), "float32", "m", "base", "ground-truth keypoint tracks"),
    "visibility": Field(("E", "T", "M", "C"), "bool", "-", "-",
                        "per camera: projects inside the image and is not occluded"),
    "keypoint_slot": Field(("E", "M"), "int32", "-", "-", "object slot (0..N_OBJ-1, then N_OBJ + container) "
                           "each keypoint lies on"),
    "joint_pos": Field(("E", "T", 7), "float32", "rad", "-", "arm joint positions"),
    "gripper": Field(("E", "T", 1), "float32", "m", "-", "gripper opening (finger distance)"),
    "tcp_pose": Field(("E", "T", 7), "float32", "m, quat wxyz", "base", "TCP pose"),
    "actions": Field(("E", "T", 10), "float32", "m, -, -", "base",
                     "action sent to the controller at this frame: TCP target pos(3) + rot6d(6) + g(1), "
                     "g in [0,1], 0 = open"),
    "primitive": Field(("E",), "int32", "-", "-", "0 = random 6-DoF, 1 = tool use"),
    "asset_kind": Field(("E", "S"), "int32", "-", "-", "asset id per slot (-1 = inactive)"),
    "seed": Field(("E",), "int64", "-", "-", "per-episode seed (seed, shard, env index folded)"),
}
# The per-env scene rows of coil_jax.sim.batch_model (its GEOM/BODY/DERIVED_* fields), each stored as
# "scene_<name>" [E, rows, *row]. Row dims: G = randomised geoms (the slot geoms), B = randomised bodies
# (the slot bodies), A = bodies whose subtree mass changes (the slot bodies and their ancestors, world
# included), D = dofs of the slot bodies' free joints.
SCENE_ROW_FIELDS: dict[str, tuple] = {
    "geom_size": ("G", 3), "geom_pos": ("G", 3), "geom_quat": ("G", 4), "geom_rgba": ("G", 4),
    "geom_friction": ("G", 3), "geom_rbound": ("G",), "geom_aabb": ("G", 6),
    "body_mass": ("B",), "body_inertia": ("B", 3), "body_ipos": ("B", 3), "body_iquat": ("B", 4),
    "body_gravcomp": ("B",), "body_subtreemass": ("A",), "body_invweight0": ("B", 2), "dof_invweight0": ("D",),
}
SCENE_PREFIX = "scene_"
# Optional as a group: a shard holds all of these or none (see the module docstring).
SCENE_FIELDS: dict[str, Field] = {
    "qpos": Field(("E", "T", "Q"), "float32", "m, quat wxyz, rad", "world",
                  "MjData.qpos of the whole scene model at the frame (before the frame's action): arm joints, "
                  "fingers, then the slots' free joints (pos + wxyz quat); the frame's keypoints and poses "
                  "lag it by one physics substep (mj_step computes positions before integrating)"),
    **{SCENE_PREFIX + k: Field(("E",) + v, "float32", "MuJoCo model units", "model",
                               f"per-env rows of MjModel.{k} (batch_model; ids in metadata scene.rows)")
       for k, v in SCENE_ROW_FIELDS.items()},
}
OPTIONAL_FIELDS: dict[str, Field] = {
    "target_slot": Field(("E",), "int32", "-", "-", "slot the primitive grasped (6-DoF) or pushed (tool use)"),
    "tool_slot": Field(("E",), "int32", "-", "-", "slot of the grasped tool (-1 for random 6-DoF)"),
    **SCENE_FIELDS,
}
ALL_FIELDS = {**FIELDS, **OPTIONAL_FIELDS}
REQUIRED_DIMS = ("T", "N", "M", "C", "S")
SCENE_DIMS = ("Q", "G", "B", "A", "D")  # required when metadata has a "scene" entry
REQUIRED_METADATA = ("schema_version", "dims", "fields", "shards", "cameras", "config", "seed", "code_version")


def shard_name(index: int) -> str:
    return f"shard_{index:05d}.npz"


def code_version() -> str:
    """`git describe --always --dirty` of the source tree, or 'unknown' outside git."""
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty"], capture_output=True, text=True,
                             cwd=os.path.dirname(os.path.abspath(__file__)), timeout=10)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def field_specs() -> dict:
    """The schema as JSON (written into metadata.json so a reader needs no code to interpret it)."""
    out = {}
    for name, f in ALL_FIELDS.items():
        out[name] = {"shape": list(f.shape), "dtype": f.dtype, "units": f.units, "frame": f.frame,
                     "doc": f.doc, "required": name in FIELDS}
    return out


def _atomic_write_json(path: str, obj) -> None:
    tmp = os.path.join(os.path.dirname(path), "." + os.path.basename(path) + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _expected_shape(path: str, name: str, f: Field, dims: Mapping[str, int], num: int) -> tuple[int, ...]:
    shape = []
    for d in f.shape:
        if isinstance(d, int):
            shape.append(d)
        elif d == "E":
            shape.append(num)
        elif d in dims:
            shape.append(int(dims[d]))
        else:
            raise DatasetError(f"{path}: field '{name}': metadata dims has no '{d}'")
    return tuple(shape)


def validate_arrays(path: str, arrays: Mapping[str, np.ndarray], dims: Mapping[str, int]) -> int:
    """Checks names, shapes, dtypes and basic ranges of a shard's arrays; returns E.

    Raises DatasetError naming `path` and the offending field.
    """
    for name in FIELDS:
        if name not in arrays:
            raise DatasetError(f"{path}: field '{name}': missing (schema v{SCHEMA_VERSION})")
    for name in arrays:
        if name not in ALL_FIELDS:
            raise DatasetError(f"{path}: field '{name}': not in schema v{SCHEMA_VERSION}")
    present = [k for k in SCENE_FIELDS if k in arrays]
    if present and len(present) != len(SCENE_FIELDS):
        missing = next(k for k in SCENE_FIELDS if k not in arrays)
        raise DatasetError(f"{path}: field '{missing}': missing (the scene fields {present[0]}, ... are "
                           "present, and the group is all or none)")
    num = int(np.shape(arrays["length"])[0]) if np.ndim(arrays["length"]) == 1 else -1
    if num < 0:
        raise DatasetError(f"{path}: field 'length': expected shape [E], got {np.shape(arrays['length'])}")
    for name, arr in arrays.items():
        f = ALL_FIELDS[name]
        want = _expected_shape(path, name, f, dims, num)
        if tuple(arr.shape) != want:
            raise DatasetError(f"{path}: field '{name}': expected shape {list(want)} "
                               f"({'x'.join(map(str, f.shape))}), got {list(arr.shape)}")
        if np.dtype(arr.dtype) != np.dtype(f.dtype):
            raise DatasetError(f"{path}: field '{name}': expected dtype {f.dtype}, got {arr.dtype}")
    length = arrays["length"]
    if num and (length.min() < 1 or length.max() > int(dims["T"])):
        raise DatasetError(f"{path}: field 'length': values must lie in [1, T={dims['T']}], "
                           f"got [{length.min()}, {length.max()}]")
    for name in ("points", "keypoints", "joint_pos", "gripper", "tcp_pose", "actions", "qpos"):
        if num and name in arrays and not isinstance(arrays[name], np.memmap) \
                and not np.all(np.isfinite(arrays[name])):
            raise DatasetError(f"{path}: field '{name}': contains NaN or inf")
    if num and not np.all(np.isin(arrays["primitive"], (0, 1))):
        raise DatasetError(f"{path}: field 'primitive': values must be 0 or 1")
    kslot = arrays["keypoint_slot"]
    if num and (kslot.min() < 0 or kslot.max() >= int(dims["S"])):
        raise DatasetError(f"{path}: field 'keypoint_slot': values must lie in [0, S={dims['S']})")
    return num


def validate_metadata(path: str, meta: Mapping) -> None:
    for key in REQUIRED_METADATA:
        if key not in meta:
            raise DatasetError(f"{path}: field '{key}': missing from metadata")
    if meta["schema_version"] != SCHEMA_VERSION:
        raise DatasetError(f"{path}: field 'schema_version': this code reads schema v{SCHEMA_VERSION}, "
                           f"the dataset is v{meta['schema_version']}")
    for d in REQUIRED_DIMS + (SCENE_DIMS if meta.get("scene") else ()):
        if not isinstance(meta["dims"].get(d), int) or meta["dims"][d] <= 0:
            raise DatasetError(f"{path}: field 'dims.{d}': missing or not a positive int")
    for name, f in FIELDS.items():
        spec = meta["fields"].get(name)
        if spec is None:
            raise DatasetError(f"{path}: field 'fields.{name}': missing")
        if spec.get("dtype") != f.dtype or list(spec.get("shape", [])) != list(f.shape):
            raise DatasetError(f"{path}: field 'fields.{name}': spec {spec.get('shape')}/{spec.get('dtype')} "
                               f"differs from schema v{SCHEMA_VERSION} {list(f.shape)}/{f.dtype}")
    for i, s in enumerate(meta["shards"]):
        if not isinstance(s, dict) or "file" not in s or "num_episodes" not in s or "index" not in s:
            raise DatasetError(f"{path}: field 'shards[{i}]': needs file, index, num_episodes")


def load_metadata(root: str) -> dict:
    path = os.path.join(root, METADATA_FILE)
    if not os.path.exists(path):
        raise DatasetError(f"{path}: missing (not a coil-jax dataset directory?)")
    try:
        with open(path) as f:
            meta = json.load(f)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from e
    validate_metadata(path, meta)
    return meta


def _npz_memmap(path: str, zf, name: str) -> np.ndarray | None:
    """A read-only np.memmap of member `name` (.npy) of the open zip `zf` at `path`, or None if the member is
    compressed. np.savez stores members uncompressed and contiguous: the array's bytes start after the zip
    local header (30 bytes + file name + extra field) and the .npy header."""
    import struct
    import zipfile

    info = zf.getinfo(name + ".npy")
    if info.compress_type != zipfile.ZIP_STORED:
        return None
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        local = f.read(30)
        if local[:4] != b"PK\x03\x04":
            raise ValueError(f"member {name!r}: bad local header")
        name_len, extra_len = struct.unpack("<HH", local[26:30])
        f.seek(info.header_offset + 30 + name_len + extra_len)
        version = np.lib.format.read_magic(f)
        read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                       else np.lib.format.read_array_header_2_0)
        shape, fortran, dtype = read_header(f)
        offset = f.tell()
    if dtype.hasobject:
        raise ValueError(f"member {name!r}: object arrays are not allowed")
    if int(np.prod(shape)) == 0:
        return np.zeros(shape, dtype)
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape, order="F" if fortran else "C")


def read_shard(path: str, dims: Mapping[str, int], mmap: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """Loads and validates one shard file. Fields in `mmap` are read-only memory maps of the file (read
    from disk when indexed; uncompressed shards only, compressed members are loaded) and skip the NaN
    scan (done when the shard was written: a scan would read the whole file)."""
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {}
            for k in z.files:
                m = _npz_memmap(path, z.zip, k) if k in mmap else None
                arrays[k] = z[k] if m is None else m
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
        raise DatasetError(f"{path}: cannot read shard ({e})") from e
    validate_arrays(path, arrays, dims)
    return arrays


class ShardedArray:
    """Per-shard arrays (e.g. memory maps) seen as one array concatenated along axis 0 (episodes), for the
    gathers a sampler does: `a[ep]` and `a[ep, t, ...]` with integer index arrays of one shape. Nothing is
    concatenated: each gather reads only the rows it returns."""

    def __init__(self, parts: Sequence[np.ndarray]):
        if not parts:
            raise ValueError("ShardedArray needs at least one part")
        self.parts = list(parts)
        self.dtype = np.dtype(self.parts[0].dtype)
        tail = tuple(self.parts[0].shape[1:])
        for p in self.parts:
            if tuple(p.shape[1:]) != tail or np.dtype(p.dtype) != self.dtype:
                raise ValueError(f"ShardedArray: parts differ: {p.shape} {p.dtype} vs [*, {tail}] {self.dtype}")
        self.starts = np.concatenate([[0], np.cumsum([p.shape[0] for p in self.parts])]).astype(np.int64)
        self.shape = (int(self.starts[-1]),) + tail
        self.ndim = len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    def __array__(self, dtype=None, copy=None):
        out = np.concatenate([np.asarray(p) for p in self.parts], 0)
        return out if dtype is None else out.astype(dtype)

    def __getitem__(self, index):
        index = index if isinstance(index, tuple) else (index,)
        ep = np.asarray(index[0])
        if ep.dtype.kind not in "iu":
            raise TypeError(f"ShardedArray: the episode index must be integers, got {ep.dtype}")
        ep = np.where(ep < 0, ep + self.shape[0], ep)
        if ep.size and (ep.min() < 0 or ep.max() >= self.shape[0]):
            raise IndexError(f"ShardedArray: episode index out of range [0, {self.shape[0]})")
        rest = [np.broadcast_to(np.asarray(r), ep.shape) for r in index[1:]]
        shard = np.searchsorted(self.starts, ep, side="right") - 1
        local = ep - self.starts[shard]
        out = np.empty(ep.shape + self.shape[1 + len(rest):], self.dtype)
        for i in np.unique(shard):
            sel = shard == i
            out[sel] = self.parts[int(i)][(local[sel],) + tuple(r[sel] for r in rest)]
        return out


class Dataset:
    """Read-only view of a dataset directory (validates metadata on open and each shard on load)."""

    def __init__(self, root: str):
        self.root = root
        self.metadata = load_metadata(root)
        self.dims: dict[str, int] = dict(self.metadata["dims"])
        self.shards = sorted(self.metadata["shards"], key=lambda s: s["index"])
        for s in self.shards:
            p = os.path.join(root, s["file"])
            if not os.path.exists(p):
                raise DatasetError(f"{p}: listed in {os.path.join(root, METADATA_FILE)} field 'shards' "
                                   "but missing")

    @property
    def num_episodes(self) -> int:
        return int(sum(s["num_episodes"] for s in self.shards))

    def __len__(self) -> int:
        return self.num_episodes

    def shard_path(self, i: int) -> str:
        return os.path.join(self.root, self.shards[i]["file"])

    def load_shard(self, i: int, mmap: Sequence[str] = ()) -> dict[str, np.ndarray]:
        path = self.shard_path(i)
        arrays = read_shard(path, self.dims, mmap)
        n = self.shards[i]["num_episodes"]
        if arrays["length"].shape[0] != n:
            raise DatasetError(f"{path}: field 'length': {arrays['length'].shape[0]} episodes, metadata "
                               f"says {n}")
        return arrays

    def load_all(self, fields: Sequence[str] | None = None, mmap: Sequence[str] = ()) -> dict[str, np.ndarray]:
        """All shards concatenated along E (fields=None: every field present). Fields in `mmap` stay on disk:
        a ShardedArray of per-shard memory maps (GPU-scale datasets whose point clouds exceed host memory)."""
        parts: dict[str, list] = {}
        for i in range(len(self.shards)):
            arrays = self.load_shard(i, mmap)
            for k in fields or arrays.keys():
                if k not in arrays:
                    raise DatasetError(f"{self.shard_path(i)}: field '{k}': missing")
                parts.setdefault(k, []).append(arrays[k])
        if not parts:
            return {k: np.zeros(_expected_shape(self.root, k, ALL_FIELDS[k], self.dims, 0), ALL_FIELDS[k].dtype)
                    for k in (fields or FIELDS)}
        return {k: ShardedArray(v) if k in mmap else np.concatenate(v, 0) for k, v in parts.items()}

    @staticmethod
    def _episode(arrays: Mapping[str, np.ndarray], e: int) -> dict[str, np.ndarray]:
        n = int(arrays["length"][e])
        return {k: (v[e, :n] if ALL_FIELDS[k].shape[1:2] == ("T",) else v[e]) for k, v in arrays.items()}

    def episodes(self) -> Iterator[dict[str, np.ndarray]]:
        """One dict per episode; per-frame fields trimmed to the episode length."""
        for i in range(len(self.shards)):
            arrays = self.load_shard(i)
            for e in range(arrays["length"].shape[0]):
                yield self._episode(arrays, e)

    def episode(self, index: int) -> dict[str, np.ndarray]:
        """Episode `index` (0-based over all shards, in shard order), loading only its shard."""
        if not 0 <= index < self.num_episodes:
            raise IndexError(f"{self.root}: episode {index} out of range [0, {self.num_episodes})")
        for i, s in enumerate(self.shards):
            if index < s["num_episodes"]:
                return self._episode(self.load_shard(i), index)
            index -= s["num_episodes"]
        raise AssertionError("unreachable")


def scene_metadata(scene_config: Mapping, nq: int, rows: Mapping[str, Sequence[int]],
                   base_body: str = "fr3_link0") -> dict:
    """metadata['scene']: how to rebuild an episode's MuJoCo model.

    scene_config: the franka_scene.scene.SceneConfig of the template (as a dict); nq: its qpos size;
    rows: the batch_model.FieldRows ids {'geom', 'body', 'subtree', 'dof'}. The model of episode e is the
    template built from scene_config with the episode's scene_<field> rows written at these ids.
    """
    return {"template": "franka_scene.scene.build_scene_model(SceneConfig(**scene_config))",
            "scene_config": json.loads(json.dumps(dict(scene_config))), "nq": int(nq),
            "rows": {k: [int(i) for i in np.asarray(rows[k]).reshape(-1)] for k in ("geom", "body", "subtree", "dof")},
            "fields": list(SCENE_ROW_FIELDS), "base_body": base_body}


def scene_dims(scene: Mapping) -> dict:
    """The SCENE_DIMS sizes of a scene_metadata entry."""
    r = scene["rows"]
    return {"Q": int(scene["nq"]), "G": len(r["geom"]), "B": len(r["body"]), "A": len(r["subtree"]),
            "D": len(r["dof"])}


def episode_scene_fields(episode: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The batch_model scene rows of one episode (a dict from `Dataset.episodes()`), keyed by model field."""
    missing = [k for k in SCENE_FIELDS if k not in episode]
    if missing:
        raise DatasetError(f"episode: field '{missing[0]}': missing (a dataset without the scene fields, "
                           "e.g. synthetic, cannot be replayed in MuJoCo)")
    return {k: np.asarray(episode[SCENE_PREFIX + k]) for k in SCENE_ROW_FIELDS}


def make_metadata(dims: Mapping[str, int], *, cameras: Mapping, config: Mapping, seed: int,
                  extra: Mapping | None = None) -> dict:
    """Fresh metadata (no shards yet). `config` must be JSON-able (the collection config); `extra` may
    carry a "scene" entry (`scene_metadata`), then dims must include SCENE_DIMS."""
    meta = {
        "schema_version": SCHEMA_VERSION,
        "dims": {k: int(v) for k, v in dims.items()},
        "fields": field_specs(),
        "frames": {"base": "robot base frame fr3_link0 (world (0, 0, table_top_z)), x forward, z up",
                   "quat": "MuJoCo (w, x, y, z)"},
        "cameras": dict(cameras),
        "config": json.loads(json.dumps(config)),
        "seed": int(seed),
        "code_version": code_version(),
        "shards": [],
    }
    meta.update(extra or {})
    return meta


# Keys whose mismatch makes a resume produce different data than an uninterrupted run.
_RESUME_KEYS = ("schema_version", "dims", "config", "seed")
# Collection settings that do not change any shard's content (a shard is a function of the seed, its index
# and the rest of the config): a dataset may be grown with more shards, resumed after it was moved, or
# resumed with another number of scene-sampling processes.
_GROWABLE_CONFIG_KEYS = ("num_shards", "out_dir", "scene_workers")


# Config keys added after datasets were written, with the value that reproduces those datasets: a dataset
# without the key resumes under that value.
_ADDED_CONFIG_DEFAULTS = {("sim", "impl"): "jax"}


def _with_added_defaults(config: Mapping) -> dict:
    config = dict(config)
    for (node, leaf), value in _ADDED_CONFIG_DEFAULTS.items():
        if isinstance(config.get(node), Mapping) and leaf not in config[node]:
            config[node] = {**config[node], leaf: value}
    return config


def _resume_mismatch(old: Mapping, new: Mapping) -> str | None:
    """The first field (dotted, e.g. 'config.num_envs') whose mismatch forbids resuming, or None."""
    for key in _RESUME_KEYS:
        if key != "config" and old[key] != new[key]:
            return key
    a, b = _with_added_defaults(old["config"]), _with_added_defaults(new["config"])
    changed = [k for k in sorted(set(a) | set(b)) if k not in _GROWABLE_CONFIG_KEYS
               and (k not in a or k not in b or a[k] != b[k])]  # a key only one side has differs too
    return f"config.{changed[0]}" if changed else None


# The collection settings that define what the policy observes; a policy is evaluated and deployed with the
# settings of the data it was trained on (coil_jax.eval.rollout.eval_config).
OBSERVATION_KEYS = ("camera_width", "camera_height", "num_points", "crop_low", "crop_high", "point_roi",
                    "roi_cells", "roi_rays", "visibility_tol")


def observation_settings(metadata: Mapping) -> dict:
    """The observation settings of a dataset's metadata: OBSERVATION_KEYS found in metadata['config'],
    'ctrl_dt' (s) and the physics' 'ctrl_interp' (coil_jax.sim config; "hold" for data collected before the
    option); keys the metadata lacks (e.g. synthetic datasets) are left out."""
    cfg = metadata.get("config") or {}
    out = {k: (list(cfg[k]) if isinstance(cfg[k], (list, tuple)) else cfg[k]) for k in OBSERVATION_KEYS if k in cfg}
    if out.get("point_roi") and "roi_cells" not in cfg:
        out["roi_cells"] = [16, 9]  # collected before the ROI grid was a setting (session 11): its fixed grid
    if "ctrl_dt" in metadata:
        out["ctrl_dt"] = float(metadata["ctrl_dt"])
    if isinstance(cfg.get("sim"), Mapping):  # a collector's config: its physics is what the policy acted in
        # "hold" = coil_jax.sim.config.LEGACY_CTRL_INTERP (not imported: this module stays free of jax)
        out["ctrl_interp"] = str(cfg["sim"].get("ctrl_interp", "hold"))
    return out


class ShardWriter:
    """Writes shards atomically into `root` and keeps metadata.json's list of complete shards.

    Resuming: opening an existing directory checks that dims/config/seed match (else DatasetError
    naming the field; `num_shards` and `out_dir` may differ, so a dataset can be grown with more shards)
    and re-registers completed shard files; `done(i)` says which to skip.
    """

    def __init__(self, root: str, metadata: Mapping):
        self.root = root
        os.makedirs(root, exist_ok=True)
        self.meta_path = os.path.join(root, METADATA_FILE)
        meta = json.loads(json.dumps(metadata))
        if os.path.exists(self.meta_path):
            old = load_metadata(root)
            key = _resume_mismatch(old, meta)
            if key is not None:
                raise DatasetError(f"{self.meta_path}: field '{key}': differs from this run's; "
                                   "resuming would mix datasets (use another output directory)")
            # a listed shard whose file is gone (deleted, or lost with the disk) must be regenerated
            meta["shards"] = [s for s in old["shards"] if os.path.exists(os.path.join(root, s["file"]))]
        self.meta = meta
        self.dims = meta["dims"]
        listed = {s["index"] for s in meta["shards"]}
        for fname in sorted(os.listdir(root)):
            m = SHARD_RE.match(fname)
            if m and int(m.group(1)) not in listed:
                # Renamed but the metadata update after it was lost: the file is complete.
                arrays = read_shard(os.path.join(root, fname), self.dims)
                meta["shards"].append({"index": int(m.group(1)), "file": fname,
                                       "num_episodes": int(arrays["length"].shape[0])})
            elif fname.endswith(".npz.tmp"):
                os.remove(os.path.join(root, fname))  # a shard that was being written: lost
        meta["shards"].sort(key=lambda s: s["index"])
        _atomic_write_json(self.meta_path, meta)

    def done(self, index: int) -> bool:
        return any(s["index"] == index for s in self.meta["shards"])

    def write(self, index: int, arrays: Mapping[str, np.ndarray], info: Mapping | None = None) -> str:
        """Validates and writes shard `index`; `info` (JSON-able, e.g. success counts) goes into the listing."""
        fname = shard_name(index)
        path = os.path.join(self.root, fname)
        arrays = {k: np.asarray(v) for k, v in arrays.items()}
        num = validate_arrays(path, arrays, self.dims)
        tmp = os.path.join(self.root, "." + fname + ".tmp")
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        self.meta["shards"] = [s for s in self.meta["shards"] if s["index"] != index]
        entry = {"index": int(index), "file": fname, "num_episodes": num}
        if info:
            entry["info"] = json.loads(json.dumps(info))
        self.meta["shards"].append(entry)
        self.meta["shards"].sort(key=lambda s: s["index"])
        _atomic_write_json(self.meta_path, self.meta)
        return path


def write_shards(root: str, metadata: Mapping, num_shards: int,
                 make_shard: Callable[[int], tuple[Mapping[str, np.ndarray], Mapping | None]],
                 on_shard: Callable[[int, Mapping], None] | None = None,
                 on_start: Callable[[list[int]], None] | None = None,
                 prepare: Callable[[int], None] | None = None) -> ShardWriter:
    """Resumable loop: for each shard index not yet complete, `make_shard(i) -> (arrays, info)` and write.

    `make_shard` must be a deterministic function of the shard index (and the seed it closes over) so that
    a resumed run equals an uninterrupted one. `on_start(todo)` gets the indices still to make (a progress
    bar's total on resume). `prepare(i)`, if given, is called for shard i and then for the next index still
    to make before `make_shard(i)`: a generator starts the next shard's work while this one is finished and
    written (a crash loses that work, never a written shard). It may be called more than once per index.
    """
    writer = ShardWriter(root, metadata)
    todo = [i for i in range(num_shards) if not writer.done(i)]
    if on_start is not None:
        on_start(todo)
    for j, i in enumerate(todo):
        if prepare is not None:
            prepare(i)
            if j + 1 < len(todo):
                prepare(todo[j + 1])
        arrays, info = make_shard(i)
        writer.write(i, arrays, info)
        if on_shard is not None:
            on_shard(i, info or {})
    return writer


def empty_arrays(num: int, dims: Mapping[str, int], names: Iterable[str] = FIELDS) -> dict[str, np.ndarray]:
    """Zero arrays of the schema's shapes and dtypes (length = 1), for tests and padding."""
    out = {n: np.zeros(_expected_shape("<new>", n, ALL_FIELDS[n], dims, num), ALL_FIELDS[n].dtype)
           for n in names}
    if "length" in out:
        out["length"][:] = 1
    return out
