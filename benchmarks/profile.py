"""Where a compiled program spends its device time: a jax.profiler trace, aggregated per model scope.

    from benchmarks import profile
    report = profile.device_time_breakdown(lambda: compiled(*args), compiled.as_text(), calls=5)
    print(profile.format_report(report))

The trace's device kernels (GPU: one event per kernel on the device plane; CPU: the XLA thunks) carry the
HLO instruction that launched them; the optimized HLO text maps each instruction to its `op_name`
metadata (the jax/flax name stack, e.g. `jit(step)/transpose(jvp(COILPolicy))/st_layers_0/temporal/attn/
dot_general`). Kernel time is summed per scope (the module path, forward and backward apart), per HLO
instruction, and in total, and compared with the wall time of the same calls: a device busy well below the
wall time means launch or host overhead (few, small kernels), not arithmetic, is what costs.
"""
from __future__ import annotations

import collections
import contextlib
import functools
import glob
import os
import re
import shutil
import tempfile
import time
import warnings

import jax

_WRAPPER = re.compile(r"^(?:jvp|transpose|vmap|remat|checkpoint|while|body|cond|scan)\((.*)\)$")
# name-stack entries that are program structure, not model scopes
_STRUCTURAL = {"while", "body", "cond", "eval_jaxpr", "checkpoint", "remat", "rematted_computation", "scan",
               "main", "step", "step_fn", "train_step", "_core_impl"}
# container instructions: on the CPU their event spans their body's events (double counting)
_CONTAINERS = ("while", "conditional", "call")
_META = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?metadata=\{[^}]*op_name=\"([^\"]+)\"")


# MJX pipeline stages that mujoco.mjx names no scope for (its forward.py names fwd_position, fwd_velocity,
# fwd_actuation, fwd_acceleration, solve and the integrators only): (module, function).
MJX_STAGES = (("smooth", "kinematics"), ("smooth", "com_pos"), ("smooth", "crb"), ("smooth", "factor_m"),
              ("smooth", "transmission"), ("smooth", "com_vel"), ("smooth", "rne"), ("smooth", "solve_m"),
              ("collision_driver", "collision"), ("constraint", "make_constraint"), ("passive", "passive"))


@contextlib.contextmanager
def mjx_stage_scopes():
    """While tracing inside this context, each MJX stage of `MJX_STAGES` runs under a `jax.named_scope` of
    its name, so a profile splits physics into kinematics, collision, constraint assembly, the solver, ...
    (mujoco.mjx's forward pass looks these functions up on their modules at call time, which is what the
    patch replaces). The functions are restored on exit. Names only: values are unchanged. Trace the program
    to profile inside the context in a fresh process (JAX caches the traces of MJX's inner jits, so one traced
    before may lack the scopes, and one traced after may keep them)."""
    import importlib

    saved = []
    try:
        for mod_name, fn_name in MJX_STAGES:
            mod = importlib.import_module(f"mujoco.mjx._src.{mod_name}")
            fn = getattr(mod, fn_name)
            saved.append((mod, fn_name, fn))

            def scoped(*args, _fn=fn, _name=fn_name, **kwargs):
                with jax.named_scope(_name):
                    return _fn(*args, **kwargs)

            setattr(mod, fn_name, functools.wraps(fn)(scoped))
        yield
    finally:
        for mod, fn_name, fn in saved:
            setattr(mod, fn_name, fn)


def hlo_op_names(hlo_text: str) -> dict[str, str]:
    """Instruction name -> op_name metadata, from an (optimized) HLO module's text."""
    out = {}
    for line in hlo_text.splitlines():
        m = _META.match(line)
        if m:
            out[m.group(1)] = m.group(2)
    return out


def scope_of(op_name: str, depth: int = 3) -> str:
    """'jit(step)/transpose(jvp(COILPolicy))/st_layers_0/temporal/attn/dot_general' ->
    'bwd COILPolicy/st_layers_0/temporal' (depth module levels; 'fwd' / 'bwd' from the transpose)."""
    backward = "transpose(" in op_name
    parts = []
    for part in op_name.split("/"):
        while True:  # peel jit(...)/jvp(...)/transpose(...) wrappers
            m = _WRAPPER.match(part)
            if not m:
                break
            part = m.group(1)
        if part and not part.startswith(("jit(", "pjit(")) and part not in _STRUCTURAL:  # jit(f): a program
            parts.append(part)
    # keep module names (the name stack), drop the primitive at the end
    mods = parts[:-1] if len(parts) > 1 else parts
    return ("bwd " if backward else "fwd ") + "/".join(mods[:depth]) if mods else "(other)"


def _device_events(xspace_path: str):
    """(kernel name, hlo_op, duration_ns, start_ns) of every device-side event in a trace."""
    from jax.profiler import ProfileData

    warnings.filterwarnings("ignore", message="builtin type event_stats", category=DeprecationWarning)
    pd = ProfileData.from_file(xspace_path)
    gpu = [p for p in pd.planes if p.name.startswith("/device:")]
    events = []
    if gpu:
        for plane in gpu:
            for line in plane.lines:
                if "stream" not in line.name.lower():
                    continue  # derived lines (XLA Modules / Ops) would double count
                for e in line.events:
                    stats = dict(e.stats)
                    events.append((e.name, str(stats.get("hlo_op", e.name)), float(e.duration_ns),
                                   float(e.start_ns)))
    else:  # CPU: XLA thunks on the host threads
        for plane in pd.planes:
            for line in plane.lines:
                for e in line.events:
                    stats = dict(e.stats)
                    if "hlo_op" in stats:
                        events.append((e.name, str(stats["hlo_op"]), float(e.duration_ns), float(e.start_ns)))
    return events


def idle_gaps(events, calls: int, top: int = 10) -> dict:
    """Where the device waits: events (name, hlo_op, duration_ns, start_ns) of `calls` calls -> the timeline's
    span from the first kernel's start to the last one's end, the time no kernel ran in it (on any stream:
    the complement of the union of the kernels' intervals), both per call, and the `top` longest idle gaps
    with the instruction before and after each. Between the profiled calls the host waits for the result
    (block_until_ready), so those gaps are counted too and show as the longest ones; busy = span - idle.
    A device idle much of a call's span is bound by launches or the host, not by its arithmetic."""
    if not events:
        return {"span_ms": 0.0, "idle_ms": 0.0, "idle_share": 0.0, "gaps": []}
    ev = sorted((e[3], e[3] + e[2], e[1]) for e in events)
    gaps, idle, end, last = [], 0.0, ev[0][1], ev[0][2]
    for start, stop, op in ev[1:]:
        if start > end:
            g = start - end
            idle += g
            gaps.append((g, last, op))
        if stop > end:
            end, last = stop, op
    span = end - ev[0][0]
    gaps.sort(key=lambda g: -g[0])
    ms = lambda ns: ns / 1e6 / calls  # noqa: E731
    return {"span_ms": ms(span), "idle_ms": ms(idle), "idle_share": idle / span if span > 0 else 0.0,
            "gaps": [{"us": g / 1e3, "after": a, "before": b} for g, a, b in gaps[:top]]}


def device_time_breakdown(call, hlo_text: str, calls: int = 5, logdir: str | None = None,
                          depth: int = 3) -> dict:
    """Profiles `calls` calls of `call()` (a closure around one compiled program whose optimized HLO text
    is `hlo_text`; a closure so that a step with donated state can thread it). Returns per-call totals,
    scopes and instructions (ms per call)."""
    jax.block_until_ready(call())  # warm
    own = logdir is None
    logdir = logdir or tempfile.mkdtemp(prefix="coil_prof_")
    try:
        t0 = time.perf_counter()
        with jax.profiler.trace(logdir):
            for _ in range(calls):
                jax.block_until_ready(call())
        wall = (time.perf_counter() - t0) / calls
        paths = sorted(glob.glob(os.path.join(logdir, "**", "*.xplane.pb"), recursive=True), key=os.path.getmtime)
        if not paths:
            raise RuntimeError(f"no .xplane.pb trace written under {logdir}")
        events = _device_events(paths[-1])
    finally:
        if own:
            shutil.rmtree(logdir, ignore_errors=True)
    names = hlo_op_names(hlo_text)
    by_scope, by_op, count = collections.Counter(), collections.Counter(), collections.Counter()
    for _, hlo_op, dur, _ in events:
        if hlo_op.split(".")[0] in _CONTAINERS:
            continue
        op_name = names.get(hlo_op, hlo_op)
        by_scope[scope_of(op_name, depth)] += dur
        by_op[(hlo_op, op_name)] += dur
        count[hlo_op] += 1
    total = sum(by_scope.values())
    by_kind = collections.Counter()  # layers folded together: st_layers_0/temporal + st_layers_1/temporal
    for scope, t in by_scope.items():
        by_kind[re.sub(r"_\d+(?=/|$)", "_*", scope)] += t
    ms = lambda ns: ns / 1e6 / calls  # noqa: E731
    hidden = sum(t for (o, _), t in by_op.items() if o.startswith("command_buffer"))
    warning = ""
    if total and hidden > 0.5 * total:
        # XLA's GPU command buffers (CUDA graphs) report every kernel they replay under the command buffer's
        # thunk, so the trace cannot say which HLO instruction, hence which model scope, a kernel belongs to.
        warning = (f"{100 * hidden / total:.0f}% of the device time ran inside XLA command buffers, which hide "
                   "each kernel's HLO instruction: rerun with XLA_FLAGS=--xla_gpu_enable_command_buffer= for a "
                   "per-scope breakdown (that run's timings are then without CUDA graphs)")
        warnings.warn(warning)
    return {"calls": calls, "wall_ms": 1e3 * wall, "device_busy_ms": ms(total), "warning": warning,
            "kernels_per_call": len(events) / calls,
            "scopes": [{"scope": s, "ms": ms(t), "share": t / total if total else 0.0}
                       for s, t in by_scope.most_common()],
            "scope_kinds": [{"scope": s, "ms": ms(t), "share": t / total if total else 0.0}
                            for s, t in by_kind.most_common()],
            "ops": [{"hlo_op": o, "op_name": n, "ms": ms(t), "launches_per_call": count[o] / calls}
                    for (o, n), t in by_op.most_common(40)],
            "timeline": idle_gaps(events, calls)}


def format_report(r: dict, top_scopes: int = 25, top_ops: int = 15) -> str:
    lines = [f"wall {r['wall_ms']:.2f} ms/call, device busy {r['device_busy_ms']:.2f} ms/call "
             f"({100 * r['device_busy_ms'] / max(r['wall_ms'], 1e-9):.0f}%), "
             f"{r['kernels_per_call']:.0f} kernels/call"]
    if r.get("warning"):
        lines.append("WARNING: " + r["warning"])
    tl = r.get("timeline")
    if tl:
        lines.append(f"device timeline {tl['span_ms']:.2f} ms/call, idle {tl['idle_ms']:.2f} ms/call "
                     f"({100 * tl['idle_share']:.0f}%, the waits between profiled calls included); longest gaps: "
                     + ", ".join(f"{g['us']:.0f} us after {g['after']}" for g in tl["gaps"][:5]))
    lines += ["| scope (layers folded) | ms/call | share |", "|---|---|---|"]
    lines += [f"| {s['scope']} | {s['ms']:.3f} | {100 * s['share']:.1f}% |" for s in r["scope_kinds"][:top_scopes]]
    lines += ["| HLO instruction | ms/call | launches | op_name |", "|---|---|---|---|"]
    lines += [f"| {o['hlo_op']} | {o['ms']:.3f} | {o['launches_per_call']:.0f} | {o['op_name'][-90:]} |"
              for o in r["ops"][:top_ops]]
    return "\n".join(lines)
