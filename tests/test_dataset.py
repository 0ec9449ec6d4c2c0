"""Dataset schema (v2): round trip, validation errors naming file and field, crash/resume, the scene fields."""
import json
import os

import numpy as np
import pytest

from coil_jax.data import dataset as ds

DIMS = {"T": 5, "N": 8, "M": 4, "C": 2, "S": 7}


def fake_shard(index, num=2, seed=0):
    """A deterministic function of (seed, index), like the collector's shards."""
    rng = np.random.default_rng([seed, index])
    a = ds.empty_arrays(num, DIMS)
    for k, v in a.items():
        if v.dtype.kind == "f":
            a[k] = rng.normal(size=v.shape).astype(v.dtype)
        elif v.dtype == bool:
            a[k] = rng.random(v.shape) < 0.5
    a["length"] = rng.integers(1, DIMS["T"] + 1, size=num).astype(np.int32)
    a["keypoint_slot"] = rng.integers(0, DIMS["S"], size=(num, DIMS["M"])).astype(np.int32)
    a["primitive"] = rng.integers(0, 2, size=num).astype(np.int32)
    a["seed"] = np.arange(num, dtype=np.int64) + 100 * index
    return a, {"attempts": num}


def meta(seed=0, **config):
    return ds.make_metadata(DIMS, cameras={"left": {"K": np.eye(3).tolist()}}, config={"x": 1, **config},
                            seed=seed)


def test_round_trip(tmp_path):
    root = str(tmp_path / "d")
    shards = [fake_shard(i, num=2 + i) for i in range(3)]
    ds.write_shards(root, meta(), 3, lambda i: shards[i])
    d = ds.Dataset(root)
    assert d.num_episodes == 2 + 3 + 4
    assert d.metadata["schema_version"] == ds.SCHEMA_VERSION
    assert d.metadata["fields"]["points"]["dtype"] == "float16"
    for i in range(3):
        got = d.load_shard(i)
        assert set(got) == set(shards[i][0])
        for k, v in shards[i][0].items():
            np.testing.assert_array_equal(got[k], v)
            assert got[k].dtype == v.dtype
    allk = d.load_all(["keypoints", "length"])
    assert allk["keypoints"].shape == (9, 5, 4, 3)
    eps = list(d.episodes())
    assert len(eps) == 9
    assert eps[0]["keypoints"].shape[0] == shards[0][0]["length"][0]
    assert eps[0]["asset_kind"].shape == (DIMS["S"],)


def test_memory_mapped_fields_equal_loaded_ones(tmp_path):
    root = str(tmp_path / "d")
    shards = [fake_shard(i, num=2 + i) for i in range(3)]
    ds.write_shards(root, meta(), 3, lambda i: shards[i])
    d = ds.Dataset(root)
    ram = d.load_all()
    mm = d.load_all(mmap=("points", "points_mask"))
    pts = mm["points"]
    assert isinstance(pts, ds.ShardedArray) and all(isinstance(p, np.memmap) for p in pts.parts)
    assert pts.shape == ram["points"].shape and pts.dtype == np.float16 and len(pts) == 9
    assert isinstance(mm["keypoints"], np.ndarray) and not isinstance(mm["keypoints"], np.memmap)
    rng = np.random.default_rng(0)
    ep, t = rng.integers(0, 9, 40), rng.integers(0, DIMS["T"], 40)
    np.testing.assert_array_equal(pts[ep, t], ram["points"][ep, t])        # the sampler's gathers
    np.testing.assert_array_equal(mm["points_mask"][ep, t], ram["points_mask"][ep, t])
    np.testing.assert_array_equal(pts[ep], ram["points"][ep])
    np.testing.assert_array_equal(pts[np.array([-1])], ram["points"][[-1]])
    np.testing.assert_array_equal(np.asarray(pts), ram["points"])
    with pytest.raises(IndexError, match="out of range"):
        pts[np.array([9])]
    # A compressed shard (np.savez_compressed) cannot be mapped: its members are loaded instead.
    path = d.shard_path(1)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez_compressed(path.replace(".npz", ""), **arrays)
    got = d.load_shard(1, mmap=("points",))
    assert not isinstance(got["points"], np.memmap)
    np.testing.assert_array_equal(got["points"], shards[1][0]["points"])


@pytest.mark.parametrize("field,bad,msg", [
    ("points", lambda a: a["points"].astype(np.float32), "expected dtype float16"),
    ("visibility", lambda a: a["visibility"][..., :1], "expected shape"),
    ("length", lambda a: a["length"] * 0, "values must lie in"),
    ("actions", lambda a: np.full_like(a["actions"], np.nan), "NaN"),
    ("primitive", lambda a: a["primitive"] + 5, "0 or 1"),
])
def test_shard_validation_names_file_and_field(tmp_path, field, bad, msg):
    a, _ = fake_shard(0)
    a[field] = bad(a)
    path = str(tmp_path / "shard_00000.npz")
    np.savez(path, **a)
    with pytest.raises(ds.DatasetError) as e:
        ds.read_shard(path, DIMS)
    assert path in str(e.value) and f"'{field}'" in str(e.value) and msg in str(e.value)


def test_missing_and_unknown_fields(tmp_path):
    a, _ = fake_shard(0)
    del a["keypoints"]
    w = ds.ShardWriter(str(tmp_path), meta())
    with pytest.raises(ds.DatasetError, match=r"shard_00000\.npz: field 'keypoints': missing"):
        w.write(0, a)
    a, _ = fake_shard(0)
    a["colour"] = np.zeros(2)
    with pytest.raises(ds.DatasetError, match=r"field 'colour': not in schema"):
        w.write(0, a)


def test_metadata_validation(tmp_path):
    root = str(tmp_path)
    ds.write_shards(root, meta(), 1, fake_shard)
    path = os.path.join(root, "metadata.json")
    m = json.load(open(path))
    m["schema_version"] = 99
    json.dump(m, open(path, "w"))
    with pytest.raises(ds.DatasetError, match=r"metadata\.json: field 'schema_version'.*v99"):
        ds.Dataset(root)
    m["schema_version"] = 1   # a dataset collected before qpos / scene fields were recorded
    json.dump(m, open(path, "w"))
    with pytest.raises(ds.DatasetError, match=rf"field 'schema_version': this code reads schema v{ds.SCHEMA_VERSION}, "
                                              r"the dataset is v1"):
        ds.Dataset(root)
    m["schema_version"] = ds.SCHEMA_VERSION
    del m["dims"]["N"]
    json.dump(m, open(path, "w"))
    with pytest.raises(ds.DatasetError, match=r"metadata\.json: field 'dims\.N'"):
        ds.Dataset(root)
    with pytest.raises(ds.DatasetError, match="metadata.json: missing"):
        ds.Dataset(str(tmp_path / "nowhere"))


def test_prepare_runs_one_shard_ahead(tmp_path):
    """write_shards(prepare=...) prepares shard i and the next one to make before making shard i; a resume
    starts at the first missing shard."""
    root, calls = str(tmp_path / "d"), []
    make = lambda i: (calls.append(("make", i)), fake_shard(i))[1]
    prepare = lambda i: calls.append(("prepare", i))
    ds.write_shards(root, meta(num_shards=1), 1, make, prepare=prepare)
    calls.clear()
    ds.write_shards(root, meta(num_shards=3), 3, make, prepare=prepare)
    assert calls == [("prepare", 1), ("prepare", 2), ("make", 1), ("prepare", 2), ("make", 2)]
    assert ds.Dataset(root).num_episodes == 3 * fake_shard(0)[0]["length"].shape[0]


def test_resume_refuses_other_config(tmp_path):
    root = str(tmp_path)
    ds.write_shards(root, meta(seed=1), 1, fake_shard)
    with pytest.raises(ds.DatasetError, match=r"field 'seed': differs"):
        ds.ShardWriter(root, meta(seed=2))
    with pytest.raises(ds.DatasetError, match=r"field 'config\.x': differs"):
        ds.ShardWriter(root, meta(seed=1, x=3))
    with pytest.raises(ds.DatasetError, match=r"field 'config\.y': differs"):
        ds.ShardWriter(root, meta(seed=1, y=0))   # a setting the old run did not have


def test_dataset_grows_with_more_shards(tmp_path):
    """Asking a finished dataset for more shards (or resuming it from a new path) keeps its shards and
    appends the new ones; the grown dataset equals one collected with the larger count from the start."""
    shards = [fake_shard(i, num=2) for i in range(3)]
    grown, direct = str(tmp_path / "g"), str(tmp_path / "d")
    ds.write_shards(grown, meta(num_shards=2, out_dir="a"), 2, lambda i: shards[i])
    made, todo = [], []
    ds.write_shards(grown, meta(num_shards=3, out_dir="b"), 3, lambda i: (made.append(i), shards[i])[1],
                    on_start=todo.extend)
    assert made == todo == [2]
    ds.write_shards(direct, meta(num_shards=3, out_dir="b"), 3, lambda i: shards[i])
    a, b = ds.Dataset(grown).load_all(), ds.Dataset(direct).load_all()
    assert ds.Dataset(grown).num_episodes == 6 and a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert ds.Dataset(grown).metadata["config"]["num_shards"] == 3


class Crash(Exception):
    pass


def test_resume_after_crash_equals_uninterrupted(tmp_path):
    ref, crashed = str(tmp_path / "ref"), str(tmp_path / "crash")
    ds.write_shards(ref, meta(), 2, fake_shard)
    calls = []

    def crashing(i):
        calls.append(i)
        if i == 1:
            # Simulate kill -9 half way through writing shard 1: a partial tmp file is left behind.
            open(os.path.join(crashed, ".shard_00001.npz.tmp"), "wb").write(b"PK\x03partial")
            raise Crash
        return fake_shard(i)

    with pytest.raises(Crash):
        ds.write_shards(crashed, meta(), 2, crashing)
    assert ds.Dataset(crashed).num_episodes == 2  # shard 0 survived
    calls.clear()
    ds.write_shards(crashed, meta(), 2, lambda i: (calls.append(i), fake_shard(i))[1])
    assert calls == [1]  # shard 0 not recomputed
    assert not any(f.endswith(".tmp") for f in os.listdir(crashed))
    a, b = ds.Dataset(ref), ds.Dataset(crashed)
    assert [s["num_episodes"] for s in a.shards] == [s["num_episodes"] for s in b.shards]
    for k, v in a.load_all().items():
        np.testing.assert_array_equal(b.load_all()[k], v)


def test_resume_registers_shard_renamed_before_metadata_update(tmp_path):
    root = str(tmp_path)
    ds.write_shards(root, meta(), 1, fake_shard)
    m = json.load(open(os.path.join(root, "metadata.json")))
    m["shards"] = []  # the crash happened between the rename and the metadata rewrite
    json.dump(m, open(os.path.join(root, "metadata.json"), "w"))
    w = ds.ShardWriter(root, meta())
    assert w.done(0)
    assert ds.Dataset(root).num_episodes == 2


SCENE = ds.scene_metadata({"camera_width": 32}, nq=9, rows={"geom": [3, 4, 5], "body": [2], "subtree": [0, 1, 2],
                                                            "dof": [0, 1, 2, 3, 4, 5]})
SCENE_DIMS = {**DIMS, **ds.scene_dims(SCENE)}


def scene_shard(index, num=2):
    a, info = fake_shard(index, num)
    rng = np.random.default_rng(index)
    for k, v in ds.empty_arrays(num, SCENE_DIMS, ds.SCENE_FIELDS).items():
        a[k] = rng.normal(size=v.shape).astype(v.dtype)
    return a, info


def test_scene_fields_round_trip_and_are_all_or_none(tmp_path):
    assert ds.scene_dims(SCENE) == {"Q": 9, "G": 3, "B": 1, "A": 3, "D": 6}
    meta = ds.make_metadata(SCENE_DIMS, cameras={}, config={"x": 1}, seed=0, extra={"scene": SCENE})
    root = str(tmp_path / "d")
    shards = [scene_shard(i) for i in range(2)]
    ds.write_shards(root, meta, 2, lambda i: shards[i])
    d = ds.Dataset(root)
    assert d.metadata["scene"]["rows"]["dof"] == list(range(6))
    ep = d.episode(3)                                   # the second episode of shard 1
    n = shards[1][0]["length"][1]
    np.testing.assert_array_equal(ep["qpos"], shards[1][0]["qpos"][1, :n])
    fields = ds.episode_scene_fields(ep)
    assert set(fields) == set(ds.SCENE_ROW_FIELDS) and fields["geom_aabb"].shape == (3, 6)
    a, _ = scene_shard(0)
    del a["scene_body_mass"]
    with pytest.raises(ds.DatasetError, match=r"field 'scene_body_mass': missing .*all or none"):
        ds.ShardWriter(str(tmp_path / "e"), meta).write(0, a)
    a, _ = scene_shard(0)
    a["qpos"][0, 0, 0] = np.nan
    with pytest.raises(ds.DatasetError, match=r"field 'qpos': contains NaN"):
        ds.ShardWriter(str(tmp_path / "f"), meta).write(0, a)
    with pytest.raises(ds.DatasetError, match="cannot be replayed"):
        ds.episode_scene_fields({k: v for k, v in ep.items() if k != "scene_geom_pos"})
    # metadata with a scene entry needs its dims
    m = json.load(open(os.path.join(root, "metadata.json")))
    del m["dims"]["Q"]
    json.dump(m, open(os.path.join(root, "metadata.json"), "w"))
    with pytest.raises(ds.DatasetError, match=r"field 'dims\.Q'"):
        ds.Dataset(root)


def test_scene_fields_are_batch_models_rows():
    from coil_jax.sim import batch_model

    names = (batch_model.GEOM_FIELDS + batch_model.BODY_FIELDS + batch_model.DERIVED_GEOM_FIELDS
             + batch_model.DERIVED_BODY_FIELDS + batch_model.DERIVED_DOF_FIELDS)
    assert set(ds.SCENE_ROW_FIELDS) == set(names)
    for k, shape in ds.SCENE_ROW_FIELDS.items():
        assert tuple(shape[1:]) == batch_model._ROW_SHAPE[k], k
        assert {"G": "geom", "B": "body", "A": "subtree", "D": "dof"}[shape[0]] == (
            "subtree" if k == "body_subtreemass" else k.split("_")[0]), k
