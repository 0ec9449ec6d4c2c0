"""scripts/device_pipeline.sh: the training overrides it assembles and its input checks, with a stand-in
`python3` on PATH that records its arguments (no GPU, nothing trained)."""
import os
import pathlib
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "device_pipeline.sh"


def _run(tmp_path, train_body="", ablate_body="", **env):
    """train_body / ablate_body: shell lines the stand-in runs after recording a training / ablation call (their
    output goes to the stage's log)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    log = tmp_path / "calls.txt"
    fake = bin_dir / "python3"
    # what it was called with, after the GPU memory setting it saw
    fake.write_text(f'#!/usr/bin/env bash\nprintf "prealloc=%s %s\\n" "$XLA_PYTHON_CLIENT_PREALLOCATE" "$*" >> "{log}"\n'
                    f'if [[ "$*" == *experiments.train* ]]; then\n{train_body}\n:\nfi\n'
                    f'if [[ "$*" == *experiments.ablate* ]]; then\n{ablate_body}\n:\nfi\n')
    fake.chmod(0o755)
    # the compilation cache the scripts see is this test's (never the suite's own, which PACK=1 would pack)
    full = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "OUT": str(tmp_path / "out"),
            "W": str(tmp_path / "w"), "STAGES": "train", "COIL_JAX_CACHE": str(tmp_path / "runs" / "xla"), **env}
    proc = subprocess.run(["bash", str(SCRIPT)], cwd=tmp_path, env=full, capture_output=True, text=True,
                          timeout=60)
    calls = log.read_text().splitlines() if log.exists() else []
    return proc, [c for c in calls if "experiments.train" in c or "experiments.evaluate" in c
                  or "experiments.collect" in c or "experiments.ablate" in c or "experiments.compare" in c]


def test_spec_max_becomes_the_augmentation_maxima(tmp_path):
    proc, train = _run(tmp_path, SPEC_MAX="16x12", EXTRA="--config.model.spec_offsets=True")
    assert proc.returncode == 0, proc.stderr
    assert len(train) == 1
    args = train[0].split()
    assert "--config.augment.h_max=16" in args and "--config.augment.k_max=12" in args
    # FAST_START's padded program and the user's EXTRA stay, the user's last (so it can override either)
    assert "--config.augment.h_buckets=()" in args and "--config.precompile=False" in args
    assert args[-1] == "--config.model.spec_offsets=True"
    assert "overrides: --config.augment.h_max=16" in (tmp_path / "out" / "train.log").read_text()


def test_the_default_spec_range_adds_no_maxima(tmp_path):
    proc, train = _run(tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert len(train) == 1 and "h_max" not in train[0] and "k_max" not in train[0]


def test_the_default_training_config_is_the_short_recipe_with_its_own_schedule(tmp_path):
    """TCFG defaults to train_gpu_short.py, whose schedule (steps, warm-up, checkpoints) is left to the config
    unless STEPS / WU / CE name one; another config file is passed on as given."""
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    proc, train = _run(tmp_path / "a")
    args = train[0].split()
    assert "--config=experiments/configs/train_gpu_short.py" in args
    assert not any(a.startswith(("--config.num_steps", "--config.optim.warmup_steps", "--config.checkpoint_every"))
                   for a in args)
    proc, train = _run(tmp_path / "b", TCFG="experiments/configs/train_gpu.py", STEPS="4000", WU="300", CE="2500")
    args = train[0].split()
    assert "--config=experiments/configs/train_gpu.py" in args
    assert {"--config.num_steps=4000", "--config.optim.warmup_steps=300", "--config.checkpoint_every=2500"} <= set(args)


@pytest.mark.parametrize("bad", ["16", "16x", "x12", "16 x 12", "a6x12"])
def test_a_malformed_spec_max_stops_before_anything_runs(tmp_path, bad):
    proc, train = _run(tmp_path, SPEC_MAX=bad)
    assert proc.returncode == 2
    assert "SPEC_MAX must be HxK" in proc.stderr and f"'{bad}'" in proc.stderr
    assert train == [] and not (tmp_path / "out").exists()


@pytest.mark.parametrize("spec_max, tcfg, gr, expected", [
    ("32x32", None, None, "dense_real"),   # the whole range: the script's Dense default
    ("16x12", None, None, "medium"),       # Dense would be refused by the evaluator: Medium instead
    ("16x12", None, "sparse", "sparse"),   # a granularity the user names is kept
    (None, None, None, "medium"),          # the short recipe's own range, 16 x 12
    (None, "experiments/configs/train_gpu.py", None, "dense_real"),  # the full GPU preset's, 32 x 32
])
def test_the_evaluation_granularity_follows_the_spec_range(tmp_path, spec_max, tcfg, gr, expected):
    env = {"STAGES": "eval", **({"SPEC_MAX": spec_max} if spec_max else {}), **({"TCFG": tcfg} if tcfg else {}),
           **({"GR": gr} if gr else {})}
    proc, calls = _run(tmp_path, **env)
    assert proc.returncode == 0, proc.stderr
    assert len(calls) == 1 and "experiments.evaluate" in calls[0]
    assert f"--granularity={expected}" in calls[0].split()


@pytest.mark.parametrize("el, out_dir", [(None, "eval_pick_place"), ("180", "eval_pick_place_L180")])
def test_the_evaluation_length_is_passed_on_and_names_its_folder(tmp_path, el, out_dir):
    proc, calls = _run(tmp_path, STAGES="eval", **({"EL": el} if el else {}))
    assert proc.returncode == 0, proc.stderr
    args = calls[0].split()
    assert f"--episode_length={el or 0}" in args and f"--out={tmp_path / 'w' / out_dir}" in args
    assert (tmp_path / "out" / f"{out_dir}.log").exists()


def test_collection_overrides_reach_the_collector_only(tmp_path):
    proc, calls = _run(tmp_path, STAGES="collect,train", CEXTRA="--config.p_tool_use=0.9 --config.seed=3")
    assert proc.returncode == 0, proc.stderr
    collect = [c for c in calls if "experiments.collect" in c]
    train = [c for c in calls if "experiments.train" in c]
    assert len(collect) == 1 and len(train) == 1
    args = collect[0].split()
    assert args[-2:] == ["--config.p_tool_use=0.9", "--config.seed=3"]
    assert f"--config.out_dir={tmp_path / 'w' / 'data'}" in args
    assert "p_tool_use" not in train[0]


def test_training_prepares_each_evaluation_beside_the_training(tmp_path):
    """With STAGES=train,eval, once the run's config.json exists, `evaluate --prepare=all` (the evaluation's own
    arguments, in the memory training leaves) runs for each task beside the training, and every evaluation
    starts after the preparations ended; a call that trains without evaluating prepares too (for the next
    call's evaluation); PREP=0 or a call that only evaluates prepares nothing."""
    ckpt = tmp_path / "w" / "run" / "checkpoints"
    ckpt.mkdir(parents=True)
    (ckpt / "config.json").write_text("{}")
    proc, calls = _run(tmp_path, STAGES="train,eval", TASKS="pick_place,sweeping")
    assert proc.returncode == 0, proc.stderr
    prep = [c for c in calls if "--prepare=all" in c]
    evals = [c for c in calls if "experiments.evaluate" in c and "--prepare=all" not in c]
    assert len(prep) == 2 and len(evals) == 2
    for p, e in zip(prep, evals):
        assert p.split()[0] == "prealloc=false" and e.split()[0] == "prealloc="
        assert p.split()[1:] == e.split()[1:] + ["--prepare=all"]
    assert max(calls.index(p) for p in prep) < min(calls.index(e) for e in evals)
    assert any("--task=sweeping" in p for p in prep)
    for env in ({"PREP": "0", "STAGES": "train,eval"}, {"STAGES": "eval"}):
        (tmp_path / "calls.txt").unlink()
        proc, calls = _run(tmp_path, **env)
        assert proc.returncode == 0, proc.stderr
        assert not any("--prepare=all" in c for c in calls) and any("experiments.evaluate" in c for c in calls)
    (tmp_path / "calls.txt").unlink()
    proc, calls = _run(tmp_path, STAGES="train", GR="sparse")
    assert proc.returncode == 0, proc.stderr
    prep = [c for c in calls if "experiments.evaluate" in c]
    assert len(prep) == 1 and "--prepare=all" in prep[0] and "--granularity=sparse" in prep[0]


def test_the_preparation_starts_after_the_first_training_step_not_after_the_training(tmp_path):
    """The preparation's compiles would slow the training's first-step compile (s53), so it waits for the
    train log's first-step line; it does not wait for the training's end. A training that ends before its first
    step (no line) still gets its evaluation prepared when its config.json exists, and none when it does not."""
    ckpt = tmp_path / "w" / "run" / "checkpoints"
    ckpt.mkdir(parents=True)
    (ckpt / "config.json").write_text("{}")
    log = tmp_path / "calls.txt"
    body = (f'sleep 2; echo "start-up: first_step took 1.0 s"; '
            f'for i in $(seq 100); do grep -q prepare=all "{log}" && break; sleep 0.1; done; echo train-end >> "{log}"')
    proc, _ = _run(tmp_path, train_body=body, STAGES="train,eval", GR="sparse")
    assert proc.returncode == 0, proc.stderr
    lines = log.read_text().splitlines()
    order = [("train" if "experiments.train" in c else "prep" if "--prepare=all" in c else
              "end" if c == "train-end" else "eval" if "experiments.evaluate" in c else c) for c in lines]
    assert order == ["train", "prep", "end", "eval"], lines
    log.unlink()
    proc, _ = _run(tmp_path, train_body="sleep 2", STAGES="train,eval")  # no first-step line: after the training
    assert proc.returncode == 0, proc.stderr
    order = ["train" if "experiments.train" in c else "prep" if "--prepare=all" in c else "eval"
             for c in log.read_text().splitlines()]
    assert order == ["train", "prep", "eval"]
    log.unlink()
    (ckpt / "config.json").unlink()
    proc, calls = _run(tmp_path, STAGES="train,eval")
    assert proc.returncode == 0, proc.stderr
    assert not any("--prepare=all" in c for c in calls) and "evaluation not prepared" in proc.stdout


def test_pack_writes_the_compilation_cache_as_parts_that_unpack_into_the_next_machines_cache(tmp_path):
    """PACK=1 leaves the compilation cache in $OUT as xz parts; in .xla_carry/ they unpack into the cache before
    anything runs (scripts/device_env.sh), once."""
    cache = tmp_path / "runs" / "xla"
    cache.mkdir(parents=True)
    blob = os.urandom(40_000)
    (tmp_path / "bin").mkdir()
    smi = tmp_path / "bin" / "nvidia-smi"  # the unpacking happens only where a GPU is
    smi.write_text("#!/usr/bin/env bash\necho 'name, memory.total [MiB], driver_version'\n")
    (cache / "jit_step-abc-cache").write_bytes(blob)
    proc, _ = _run(tmp_path, PACK="1", STAGES="none")
    assert proc.returncode == 0, proc.stderr
    parts = sorted((tmp_path / "out").glob("xla_cache.tar.xz.part_*"))
    assert parts
    (tmp_path / "runs").rename(tmp_path / "old_runs")  # a bare machine: no cache
    carry = tmp_path / ".xla_carry"
    carry.mkdir()
    for p in parts:
        (carry / p.name).write_bytes(p.read_bytes())
    smi.chmod(0o644)  # not executable: no GPU, nothing unpacked
    proc, _ = _run(tmp_path, STAGES="none")
    assert proc.returncode == 0, proc.stderr
    assert not any(cache.iterdir()) and "unpacked" not in proc.stdout
    smi.chmod(0o755)
    proc, _ = _run(tmp_path, STAGES="none")
    assert proc.returncode == 0, proc.stderr
    assert (cache / "jit_step-abc-cache").read_bytes() == blob
    assert "1 programs unpacked" in proc.stdout
    proc, _ = _run(tmp_path, STAGES="none")  # the next call on the same machine: nothing to unpack again
    assert "unpacked" not in proc.stdout


def test_the_ablate_stage_runs_the_variants_with_the_results_carried_in_and_returns_them(tmp_path):
    """STAGES=ablate: experiments.ablate with the GPU preset on W's data, the variants as a tuple, the task and
    episode counts; results carried in (ARES) are put where the run skips them, and every result comes back in
    one archive."""
    import tarfile

    ares = tmp_path / "carried"
    ares.mkdir()
    (ares / "full_sparse.json").write_text('{"summary": {}}')
    proc, calls = _run(tmp_path, STAGES="ablate", AVARS="full,no_keypoint_noise", ATASK="pick_place", EP="50",
                       ARES=str(ares))
    assert proc.returncode == 0, proc.stderr
    assert len(calls) == 1
    args = calls[0].split()
    w = tmp_path / "w"
    for a in ("--config=experiments/configs/ablate_gpu.py", f"--config.data_dir={w}/data",
              f"--config.workdir={w}/ablate", "--config.task=pick_place",
              "--config.variants=('full','no_keypoint_noise',)", "--config.episodes=50"):
        assert a in args, (a, args)
    assert (w / "ablate" / "results" / "full_sparse.json").read_text() == '{"summary": {}}'
    with tarfile.open(tmp_path / "out" / "ablate_results.tgz") as t:
        assert "results/full_sparse.json" in t.getnames()
    proc, calls = _run(tmp_path, STAGES="ablate", AVARS="full")
    assert "--config.variants=('full',)" in calls[-1].split() and "--config.task=sweeping" in calls[-1].split()


def test_the_ablate_stage_prepares_each_trained_variants_evaluation_after_its_first_step(tmp_path):
    """With PREP=1 (the default) the ablate stage runs `evaluate --prepare=all` for a variant once the study's
    output shows that variant's training past its first step, with the variant's checkpoint directory, the
    stage's task, granularities (AGR, also the study's) and episode counts, into W/ablate (where the study keeps
    its oracle rollouts); a variant the study does not train (its results stored) gets none, and the stage ends
    after the preparation. PREP=0 prepares nothing."""
    w = tmp_path / "w"
    log = tmp_path / "calls.txt"
    body = (f'echo "train {w}/ablate/full (from scratch)"; sleep 1; echo "start-up: first_step took 1.0 s"; '
            f'for i in $(seq 100); do grep -q prepare=all "{log}" && break; sleep 0.1; done; '
            f'echo "stored no_keypoint_noise: every granularity evaluated"; echo ablate-end >> "{log}"')
    proc, calls = _run(tmp_path, ablate_body=body, STAGES="ablate", AVARS="full,no_keypoint_noise",
                       ATASK="pick_place", AGR="sparse", EP="50", NENV="25")
    assert proc.returncode == 0, proc.stderr
    lines = log.read_text().splitlines()
    order = ["prep" if "--prepare=all" in c else "ablate" if "experiments.ablate" in c else c for c in lines]
    assert order == ["ablate", "prep", "ablate-end"], lines
    assert "--config.granularities=('sparse',)" in lines[0].split()
    prep = lines[1].split()
    assert prep[0] == "prealloc=false"
    for a in (f"--checkpoint={w}/ablate/full/checkpoints", "--task=pick_place", "--granularity=sparse",
              "--episodes=50", "--num_envs=25", f"--out={w}/ablate"):
        assert a in prep, (a, prep)
    log.unlink()
    proc, _ = _run(tmp_path, ablate_body=body.replace(f'grep -q prepare=all "{log}"', "false"), STAGES="ablate",
                   AVARS="full,no_keypoint_noise", PREP="0")
    assert proc.returncode == 0, proc.stderr
    assert not any("--prepare=all" in c for c in log.read_text().splitlines())


def test_apar_runs_each_variant_in_its_own_process_side_by_side_then_the_whole_study(tmp_path):
    """APAR=1: one experiments.ablate per variant (its variant alone, memory not preallocated), all started before
    any ends, then the study over every variant (which finds their results and writes the table); each variant's
    evaluation is prepared from its own process's output; the logs come back in a few files (a call returns at
    most 8)."""
    w = tmp_path / "w"
    log = tmp_path / "calls.txt"
    # each variant's process: its training's first step, then it waits until both variants' processes started
    # and its evaluation's preparation began
    body = (f'if [[ "$*" == *"variants=(\'full\',\'no_flow_randomization\',)"* ]]; then echo "stored full: done"; '
            f'else v=$(sed -n "s/.*variants=(.\\([a-z_]*\\).,).*/\\1/p" <<< "$*"); '
            f'echo "train {w}/ablate/$v (from scratch)"; echo "start-up: first_step took 1.0 s"; '
            f'for i in $(seq 100); do [ "$(grep -c "experiments.ablate" "{log}")" -ge 2 ] && break; sleep 0.1; done; '
            f'for i in $(seq 100); do grep -q "prepare=all.*/$v/checkpoints" "{log}" && break; sleep 0.1; done; '
            f'echo "step 10/10 loss 0.1 grad_norm 1.0 lr 1e-4 5000.0 samples/s"; echo "end $v" >> "{log}"; fi')
    # an 80 GB card (an H100): the variants' trainings recompute activations (model.remat) to fit side by side
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "nvidia-smi").write_text("#!/usr/bin/env bash\necho 81559\n")
    (tmp_path / "bin" / "nvidia-smi").chmod(0o755)
    proc, calls = _run(tmp_path, ablate_body=body, STAGES="ablate", APAR="1", AVARS="full,no_flow_randomization",
                       ATASK="pick_place", AGR="sparse", EP="50", NENV="25")
    assert proc.returncode == 0, proc.stderr
    lines = log.read_text().splitlines()
    ablates = [l for l in lines if "experiments.ablate" in l]
    assert len(ablates) == 3, lines
    for v, a in zip(("full", "no_flow_randomization"), sorted(ablates[:2], key=lambda l: "no_flow" in l)):
        args = a.split()
        assert args[0] == "prealloc=false" and f"--config.variants=('{v}',)" in args, a
        assert "--config.task=pick_place" in args and "--config.granularities=('sparse',)" in args
        assert "--config.train.model.remat=True" in args
    assert {"--config.variants=('full','no_flow_randomization',)", "--config.train.model.remat=True"} <= set(
        ablates[2].split())  # the same trainings' config: a variant left unfinished resumes in it
    # both processes were running before either ended; the whole study came after both
    first_end = min(i for i, l in enumerate(lines) if l.startswith("end "))
    assert sum("experiments.ablate" in l for l in lines[:first_end]) == 2
    assert lines.index(ablates[2]) > max(i for i, l in enumerate(lines) if l.startswith("end "))
    preps = [l for l in lines if "--prepare=all" in l]
    assert sorted(p.split()[3] for p in preps) == sorted(
        f"--checkpoint={w}/ablate/{v}/checkpoints" for v in ("full", "no_flow_randomization")), preps
    out = tmp_path / "out"
    variants_log = (out / "ablate_variants.log").read_text()
    assert "=== full" in variants_log and "=== no_flow_randomization" in variants_log
    for v in ("full", "no_flow_randomization"):  # each variant's start-up and logged steps, under its own header
        steps = variants_log.split(f"--- {v}: start-up and logged steps\n")[1].split("===")[0]
        assert "first_step took 1.0 s" in steps and "5000.0 samples/s" in steps, steps
    assert len([f for f in out.iterdir()]) <= 8, sorted(f.name for f in out.iterdir())


def test_the_compare_stage_trains_the_baselines_with_the_training_config_and_returns_the_results(tmp_path):
    import tarfile

    cres = tmp_path / "carried"
    cres.mkdir()
    (cres / "coil_pick_place_sparse_real.json").write_text("{}")
    proc, calls = _run(tmp_path, STAGES="compare", CRES=str(cres), CTASKS="pick_place", EP="20")
    assert proc.returncode == 0, proc.stderr
    args = calls[0].split()
    w = tmp_path / "w"
    for a in ("experiments.compare", "--checkpoint=train", "--train_config=experiments/configs/train_gpu_short.py",
              f"--data_dir={w}/data", f"--workdir={w}/compare", "--tasks=pick_place", "--episodes=20",
              "--granularities=sparse_real,medium_real,dense_real",
              "--methods=ee_path_2d,heuristic_flow,object_flow_2d,coil"):
        assert a in args, (a, args)
    assert (w / "compare" / "results" / "coil_pick_place_sparse_real.json").exists()
    with tarfile.open(tmp_path / "out" / "compare_results.tgz") as t:
        assert "results/coil_pick_place_sparse_real.json" in t.getnames()
    proc, calls = _run(tmp_path, STAGES="compare", CCKPT=str(w / "run" / "checkpoints"))
    assert f"--checkpoint={w}/run/checkpoints" in calls[-1].split()


def test_the_carried_wheels_are_installed_from_either_folder(tmp_path):
    """.whl/ alone (the pipeline's carry) or with .whl_test/: every wheel found is installed, once, with nothing
    fetched; with neither, nothing is installed."""
    (tmp_path / ".whl").mkdir()
    (tmp_path / ".whl" / "a-1.0-py3-none-any.whl").write_bytes(b"")

    def installs():
        lines = (tmp_path / "calls.txt").read_text().splitlines()
        (tmp_path / "calls.txt").unlink()
        return [l.split()[1:] for l in lines if "pip install" in l]

    proc, _ = _run(tmp_path, STAGES="none")
    assert proc.returncode == 0, proc.stderr
    (pip,) = installs()
    assert "--no-index" in pip and pip[-1] == ".whl/a-1.0-py3-none-any.whl"
    (tmp_path / ".whl_test").mkdir()
    (tmp_path / ".whl_test" / "b-1.0-py3-none-any.whl").write_bytes(b"")
    _run(tmp_path, STAGES="none")
    (pip,) = installs()
    assert pip[-2:] == [".whl/a-1.0-py3-none-any.whl", ".whl_test/b-1.0-py3-none-any.whl"]
    for d in (".whl", ".whl_test"):
        for f in (tmp_path / d).iterdir():
            f.unlink()
    _run(tmp_path, STAGES="none")
    assert not (tmp_path / "calls.txt").exists() or not installs()
