"""The evaluation pipelines end to end at their cheapest real settings: experiments.ablate and
experiments.compare on a synthetic dataset and one shared pick_place evaluator (its own file, so that the
suite's two workers split the MJX evaluation tests; test_eval.py holds the tasks, oracles and rollouts)."""
import json
import math

import numpy as np
import pytest

import coil_jax

coil_jax.enable_compilation_cache()

from conftest import with_overrides as _with  # noqa: E402


@pytest.fixture(scope="module")
def synthetic_pick_place(tmp_path_factory):
    """(data_dir, Evaluator): a synthetic dataset shaped like the small ablation preset's (ablate.ensure_data:
    64 points) and a pick_place evaluator with its settings, shared by the ablation and comparison pipelines
    so that their learned policies (one model config) share one compiled rollout."""
    from coil_jax.data.synthetic import make_synthetic_dataset
    from coil_jax.eval import rollout

    data = make_synthetic_dataset(str(tmp_path_factory.mktemp("synthetic") / "data"), num_episodes=8, T=24,
                                  N=64, M=8)
    return data, rollout.Evaluator("pick_place", rollout.dataset_eval_config(data))


# ---------------------------------------------------------------------------------------------- ablation
@pytest.mark.slow
def test_ablate_small_pipeline_and_resumability(tmp_path, synthetic_pick_place):
    from coil_jax.eval.metrics import wilson_interval
    from experiments import ablate
    from experiments.configs import ablate_small

    cfg = ablate_small.get_config()
    cfg.workdir = str(tmp_path / "ablate")
    cfg.variants = ("full", "no_keypoint_noise")  # one architecture: one compiled policy rollout
    cfg.granularities = ("sparse", "dense")
    cfg.task = "pick_place"  # the pipeline is task-agnostic; a shared evaluator of this task (the comparison's)
    cfg.episodes, cfg.num_envs = 3, 3
    _, ev = synthetic_pick_place
    # a caller's evaluator serves only runs with its settings: here another episode length or another task
    with pytest.raises(ValueError, match=r"evaluator: built with other settings than this run's: "
                                         r"episode_length=None \(this run: 40\)"):
        ablate.run(_with(cfg, episode_length=40), log=lambda s: None, evaluator=ev)
    with pytest.raises(ValueError, match="evaluator: built for task 'pick_place', not 'sweeping'"):
        ablate.run(_with(cfg, task="sweeping"), log=lambda s: None, evaluator=ev)
    logs = []
    rows = ablate.run(cfg, log=logs.append, evaluator=ev)
    assert ev._policy_cache  # the rollouts ran on the evaluator given
    assert [r["variant"] for r in rows] == ["full", "no_keypoint_noise"]
    for r in rows:
        assert set(r["per_granularity"]) == {"sparse", "dense"}
        assert 0.0 <= r["success_rate"] <= 100.0
        assert r["per_granularity"]["sparse"]["n"] >= 1  # the oracle succeeded on the episode batch
        per = r["per_granularity"].values()
        assert r["successes"] == sum(s["successes"] for s in per) and r["episodes"] == sum(s["n"] for s in per)
        lo, hi = wilson_interval(r["successes"], r["episodes"])
        np.testing.assert_allclose(r["ci95"], (100 * lo, 100 * hi))
        assert r["ci95"][0] <= 100 * r["successes"] / r["episodes"] <= r["ci95"][1]
    for f in ("ablation.csv", "ablation.json", "ablation.png"):
        assert (tmp_path / "ablate" / f).exists()
    assert any(l.startswith("train ") for l in logs) and any(l.startswith("evaluate ") for l in logs)
    table = logs[-1]
    assert "COIL (Full Method)" in table and "82%" in table
    # a rerun trains and evaluates nothing
    logs2 = []
    rows2 = ablate.run(cfg, log=logs2.append)
    assert not any(l.startswith("train ") or l.startswith("evaluate ") for l in logs2)
    assert sum(l.startswith("reuse ") for l in logs2) == 2
    assert [r["success_rate"] for r in rows2] == [r["success_rate"] for r in rows]


# ---------------------------------------------------------------------------------------------- comparison
@pytest.mark.slow
def test_compare_pipeline_table_and_resumability(tmp_path, synthetic_pick_place, monkeypatch):
    """experiments.compare end to end at its cheapest real settings: all four methods (the learned ones
    trained a few steps here on a synthetic dataset), one task, a sparse and a dense setting, the 3 scenes
    whose oracle program is already compiled. At most two rollout programs are compiled, none twice: one
    shared by the three learned policies (one model config; the ablation pipeline's, if it ran first on
    this evaluator), one for the heuristic."""
    from coil_jax.data import dataset as ds
    from coil_jax.eval import rollout
    from experiments import compare
    from experiments.configs import ablate_small

    data, ev = synthetic_pick_place
    kw = dict(checkpoint="train", train_config=ablate_small.get_config().train, data_dir=data,
              workdir=str(tmp_path / "cmp"), episodes=3, num_envs=3, tasks=["pick_place"],
              grans=["sparse_real", "dense_real"], methods=list(compare.METHODS), seed=0)
    # an evaluator built with other settings (the default 1,024 points, not the data's 64) is refused
    with pytest.raises(ValueError, match=r"evaluators\['pick_place'\]: built with other settings than this "
                                         r"run's: num_points=1024 \(this run: 64\)"):
        compare.run(log=lambda s: None, **{**kw, "methods": ["heuristic_flow"],
                                           "evaluators": {"pick_place": rollout.Evaluator("pick_place")}})
    kw["evaluators"] = {"pick_place": ev}
    builds, program = [], ev._policy_program

    def counted(pid, build):  # records the key of every program built (a cache hit builds nothing)
        def record_and_build():
            builds.append(pid)
            return build()
        return program(pid, record_and_build)

    monkeypatch.setattr(ev, "_policy_program", counted)
    logs = []
    cells = compare.run(log=logs.append, **kw)
    assert sorted(l.split()[1] for l in logs if l.startswith("train ")) == sorted(
        str(tmp_path / "cmp" / m) for m in ("coil", "ee_path_2d", "object_flow_2d"))
    assert sum(l.startswith("evaluate ") for l in logs) == 7
    learned = [k for k in ev._policy_cache if k != "heuristic_flow"]
    assert "heuristic_flow" in ev._policy_cache and len(learned) == 1, list(ev._policy_cache)
    assert len(builds) == len(set(builds)) and set(builds) <= {"heuristic_flow", learned[0]}, builds
    assert cells[("heuristic_flow", "pick_place", "sparse_real")] is None  # General-Flow: dense only
    for (m, t, g), c in cells.items():
        if c is not None:
            assert c["n"] >= 1 and 0 <= c["successes"] <= c["n"] and c["episodes"] == 3, (m, g, c)
    assert ds.Dataset(str(tmp_path / "cmp" / "data_ee_path_2d")).dims["M"] == 1
    # every result says why its episodes failed: pick_place's success is inside & bin still & no NaN
    for path in (tmp_path / "cmp" / "results").glob("*.json"):
        r = json.loads(path.read_text())
        p = {k: np.asarray(v) for k, v in r["parts"].items()}
        assert all(len(v) == 3 for v in p.values()), path
        np.testing.assert_array_equal(np.asarray(r["success"]), p["object_inside"] & p["container_ok"] & ~p["nan"])
        np.testing.assert_array_equal(p["container_ok"], p["container_moved"] < 0.02)
        ok = np.asarray(r["oracle_success"])
        assert r["summary"]["parts_mean"]["container_ok"] == pytest.approx(p["container_ok"][ok].mean())
        # the grasp yaw's split, counted here episode by episode
        t, up = p["grasp_tilt"].astype(float)[ok], p["object_lifted"].astype(bool)[ok]
        near = [i for i in range(len(t)) if not math.isnan(t[i])]
        al = [i for i in near if t[i] < 30.0]
        assert r["summary"]["grasp_yaw"] == {**r["summary"]["grasp_yaw"], "closed": len(near), "aligned": len(al),
                                             "aligned_lifted": sum(bool(up[i]) for i in al),
                                             "crossed": len(near) - len(al),
                                             "crossed_lifted": sum(bool(up[i]) for i in near if i not in al)}
        # ... and the carry's: lifted episodes whose carrot came within 5 cm of the bin's centre while lifted
        ok_e = np.asarray(r["success"], bool)[ok]
        c = p["carry_goal_dist"].astype(float)[ok]
        carried = [i for i in range(len(c)) if up[i] and c[i] < 0.05]
        assert r["summary"]["carry"] == {**r["summary"]["carry"], "lifted": int(up.sum()), "carried": len(carried),
                                         "carried_succeeded": sum(bool(ok_e[i]) for i in carried)}
        np.testing.assert_array_equal(np.isnan(c), ~up)  # defined exactly where the carrot was lifted
        # success had the episodes been shorter: per episode after each chunk of 8 steps, the last the result
        by = np.asarray(r["success_by_step"], bool)
        assert by.shape == (3, -(-ev.length // 8)) and (by[:, -1] == np.asarray(r["success"])).all()
        assert r["summary"]["success_by_step"] == {"steps": list(range(8, 8 * by.shape[1] + 1, 8)),
                                                   "successes": by[ok].sum(0).tolist()}
    # the table: paper Table 1's layout (methods x tasks x settings, successes / episodes), then the paper's
    table = logs[-1]
    lines = table.splitlines()
    assert lines[0].split("|")[1].strip() == "Pick-and-Place" and lines[1].split("|")[1].split() == ["Sparse", "Dense"]
    rows = {l.split("|")[0].strip(): l.split("|")[1].split() for l in lines[3:7]}
    assert list(rows) == ["RT-Trajectory", "General-Flow", "Im2Flow2Act", "COIL (Ours)"]
    for m, name in compare.NAMES.items():
        want = [("--" if cells[(m, "pick_place", g)] is None else
                 f"{cells[(m, 'pick_place', g)]['successes']}/{cells[(m, 'pick_place', g)]['n']}")
                for g in kw["grans"]]
        assert rows[name] == want
    assert "paper Table 1" in table and "9/10" in table
    assert (tmp_path / "cmp" / "compare.txt").read_text().strip() == table.strip()
    assert len(list((tmp_path / "cmp" / "results").glob("*.json"))) == 7
    # a rerun trains and evaluates nothing and prints the same table
    logs2 = []
    cells2 = compare.run(log=logs2.append, **kw)
    assert not any(l.startswith("train ") or l.startswith("evaluate ") for l in logs2)
    assert sum(l.startswith("reuse ") for l in logs2) == 3
    assert cells2 == cells and logs2[-1] == table
    assert all(c["tracker"]["preset"] == "default" for c in cells.values() if c is not None)
    # stored results come from the default tracker: under another they are refused, not mixed in
    with pytest.raises(ValueError, match=r"results/.*\.json: evaluated with tracker .*'default'"):
        compare.run(log=logs2.append, **{**kw, "tracker": "perfect"})
