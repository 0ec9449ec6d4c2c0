"""benchmarks.profile: op_name -> scope parsing, HLO metadata parsing, and a real CPU trace breakdown."""
import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import profile
from benchmarks.common import apply_overrides, parse_variant
from coil_jax.policy.config import model_config


def test_scope_of_peels_wrappers_and_marks_backward():
    fwd = "jit(step_fn)/jvp(COILPolicy.encode)/st_layers_0/temporal/attn/dot_general"
    bwd = "jit(step_fn)/transpose(jvp(COILPolicy.encode))/st_layers_1/cross0/attn/dot_general"
    loop = "jit(_core_impl)/while/body/eval_jaxpr/COILPolicy.velocity/head/up0_res1/add"
    assert profile.scope_of(fwd, depth=3) == "fwd COILPolicy.encode/st_layers_0/temporal"
    assert profile.scope_of(bwd, depth=2) == "bwd COILPolicy.encode/st_layers_1"
    assert profile.scope_of(loop, depth=3) == "fwd COILPolicy.velocity/head/up0_res1"


def test_hlo_op_names_reads_instruction_metadata():
    text = ('  %fusion.3 = f32[4]{0} fusion(f32[4]{0} %p), kind=kLoop, calls=%fc, '
            'metadata={op_name="jit(f)/mlp/add" source_file="x.py" source_line=3}\n'
            '  ROOT %dot.1 = f32[2,2]{1,0} dot(%a, %b), metadata={op_name="jit(f)/out/dot_general"}\n'
            '  %p = f32[4]{0} parameter(0)\n')
    assert profile.hlo_op_names(text) == {"fusion.3": "jit(f)/mlp/add", "dot.1": "jit(f)/out/dot_general"}


def test_breakdown_of_a_cpu_program_accounts_its_scopes():
    def f(x):
        with jax.named_scope("big"):
            y = jnp.tanh(x @ x)
        with jax.named_scope("small"):
            z = jnp.sum(y[:8, :8])
        return z

    x = jnp.asarray(np.random.default_rng(0).normal(size=(384, 384)), jnp.float32)
    compiled = jax.jit(f).lower(x).compile()
    rep = profile.device_time_breakdown(lambda: compiled(x), compiled.as_text(), calls=3)
    assert rep["calls"] == 3 and rep["device_busy_ms"] > 0 and rep["wall_ms"] > 0
    scopes = {s["scope"]: s["ms"] for s in rep["scopes"]}
    assert "fwd big" in scopes  # the matmul's instruction was mapped to its name scope
    assert abs(sum(s["share"] for s in rep["scopes"]) - 1.0) < 1e-6
    assert "ms/call" in profile.format_report(rep)
    assert rep["warning"] == ""  # no command buffers on the CPU


def test_command_buffer_traces_are_flagged(monkeypatch):
    """On a GPU, kernels replayed by XLA command buffers carry the buffer's name, not their HLO op: the
    breakdown must say so (and how to get a real one) instead of reporting one opaque scope."""
    events = [("k0", "command_buffer_7", 9e6, 0.0), ("k1", "fusion.1", 1e6, 9.5e6)]
    monkeypatch.setattr(profile, "_device_events", lambda path: events)
    monkeypatch.setattr(profile.glob, "glob", lambda *a, **k: ["/dev/null"])
    monkeypatch.setattr(profile.os.path, "getmtime", lambda p: 0.0)
    rep = profile.device_time_breakdown(lambda: jnp.zeros(()), "", calls=1)
    assert "--xla_gpu_enable_command_buffer=" in rep["warning"] and "90%" in rep["warning"]
    assert profile.format_report(rep).splitlines()[1].startswith("WARNING")


def test_idle_gaps_match_the_complement_of_the_kernel_intervals():
    """The device's idle time in the profiled span: overlapping kernels on two streams count once; checked
    against a boolean timeline of 1 ns cells built with numpy."""
    rng = np.random.default_rng(0)
    starts = np.sort(rng.integers(0, 20_000, 60)).astype(float)
    durs = rng.integers(1, 400, 60).astype(float)
    events = [(f"k{i}", f"op{i}", d, s) for i, (s, d) in enumerate(zip(starts, durs))]
    rng.shuffle(events)  # two streams interleave in the trace: order must not matter
    tl = profile.idle_gaps(events, calls=2, top=3)
    lo, hi = int(starts.min()), int((starts + durs).max())
    busy = np.zeros(hi - lo, bool)
    for s, d in zip(starts, durs):
        busy[int(s) - lo:int(s + d) - lo] = True
    assert np.isclose(tl["span_ms"], (hi - lo) / 1e6 / 2)
    assert np.isclose(tl["idle_ms"], (~busy).sum() / 1e6 / 2)
    # the longest gap: the longest run of idle cells, and the instructions on either side of it
    idle = np.flatnonzero(np.diff(np.concatenate([[0], (~busy).astype(int), [0]])))
    first, stop = idle[0::2], idle[1::2]  # idle runs [first, stop) in cells
    i = int(np.argmax(stop - first))
    g = tl["gaps"][0]
    assert np.isclose(g["us"], (stop[i] - first[i]) / 1e3)
    assert g["before"] in {e[1] for e in events if e[3] == lo + stop[i]}
    assert g["after"] in {e[1] for e in events if e[3] + e[2] == lo + first[i]}
    assert len(tl["gaps"]) == 3 and tl["gaps"][0]["us"] >= tl["gaps"][1]["us"] >= tl["gaps"][2]["us"]
    assert profile.idle_gaps([], calls=1)["idle_ms"] == 0.0


def test_variant_overrides_reach_nested_model_keys():
    label, kv = parse_variant("cudnn:model.attention_impl=cudnn;per_device_batch_size=256")
    assert label == "cudnn" and kv == {"model.attention_impl": "cudnn", "per_device_batch_size": 256}
    import ml_collections
    cfg = ml_collections.ConfigDict({"per_device_batch_size": 128, "model": model_config("tiny")})
    apply_overrides(cfg, kv)
    assert cfg.model.attention_impl == "cudnn" and cfg.per_device_batch_size == 256
    try:
        apply_overrides(cfg, {"model.not_a_key": 1})
    except KeyError as e:
        assert "model.not_a_key" in str(e)
    else:
        raise AssertionError("unknown key accepted")


def test_mjx_stage_scopes_name_the_physics_stages_and_restore_mjx():
    """bench_sim --profile splits physics by MJX stage: inside the context a traced mjx.step carries a name
    scope per stage (collision, constraint assembly, kinematics, ...; the solver has its own); on exit MJX's
    functions are restored, and the scopes change no value."""
    import mujoco
    from mujoco import mjx
    from mujoco.mjx._src import collision_driver, smooth

    xml = """<mujoco><worldbody><geom type="plane" size="1 1 .1"/>
      <body pos="0 0 .2"><freejoint/><geom type="box" size=".05 .05 .05"/></body></worldbody></mujoco>"""
    m = mjx.put_model(mujoco.MjModel.from_xml_string(xml))
    d = mjx.make_data(m)
    original = (smooth.crb, collision_driver.collision)

    def stages(compiled):
        names = profile.hlo_op_names(compiled.as_text()).values()
        return {s for s in ("collision", "make_constraint", "kinematics", "solve")
                if any(f"/{s}/" in n for n in names)}

    with profile.mjx_stage_scopes():
        assert smooth.crb is not original[0]
        inside = jax.jit(lambda d: mjx.step(m, d)).lower(d).compile()
    assert (smooth.crb, collision_driver.collision) == original
    assert stages(inside) == {"collision", "make_constraint", "kinematics", "solve"}
    # (a program traced after the context may keep the names: JAX caches the traces of MJX's inner jits)
    d1, d2 = jax.jit(lambda d: mjx.step(m, d))(d), inside(d)
    np.testing.assert_array_equal(np.asarray(d1.qpos), np.asarray(d2.qpos))  # scopes change no value
