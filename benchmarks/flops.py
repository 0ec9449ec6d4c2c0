"""Model FLOPs of a jax function, counted from its jaxpr: the matmuls (dot_general) and convolutions.

The count is the program as traced (forward, backward and optimizer of a train step, no
rematerialisation, since remat recomputation is not model work), independent of the backend: XLA's own
cost analysis of a GPU-compiled program misses the matmuls it hands to cuBLAS/cuDNN as custom calls and
returns nothing for a lowered one on the GPU. Elementwise and reduction FLOPs are not counted (the
usual MFU convention; they are a few percent of a transformer's).
"""
from __future__ import annotations

import math

import jax
from jax.extend import core as jex_core


def _dot_flops(eqn) -> float:
    lhs, rhs = (v.aval.shape for v in eqn.invars[:2])
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    rhs_free = [d for i, d in enumerate(rhs) if i not in rc and i not in rb]
    return 2.0 * math.prod(lhs) * math.prod(rhs_free)


def _conv_flops(eqn) -> float:
    rhs = eqn.invars[1].aval.shape
    out = eqn.outvars[0].aval.shape
    out_feat = rhs[eqn.params["dimension_numbers"].rhs_spec[0]]
    return 2.0 * math.prod(out) * math.prod(rhs) / out_feat / eqn.params.get("batch_group_count", 1)


def _sub_jaxprs(eqn):
    """(jaxpr, multiplicity) of the sub-programs of an equation."""
    p = eqn.params
    name = eqn.primitive.name
    if name == "scan":
        return [(p["jaxpr"], p["length"])]
    if name == "while":  # trip count unknown statically: counted once (fori_loops with static bounds are scans)
        return [(p["body_jaxpr"], 1)]
    if name == "cond":
        return [(max(p["branches"], key=lambda j: count_jaxpr(j)), 1)]
    return [(v, 1) for v in p.values() if isinstance(v, (jex_core.Jaxpr, jex_core.ClosedJaxpr))]


def count_jaxpr(jaxpr) -> float:
    jaxpr = getattr(jaxpr, "jaxpr", jaxpr)
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            total += _dot_flops(eqn)
        elif name == "conv_general_dilated":
            total += _conv_flops(eqn)
        else:
            for sub, n in _sub_jaxprs(eqn):
                total += n * count_jaxpr(sub)
    return total


def model_flops(fn, *args) -> float:
    """Matmul + convolution FLOPs of one call fn(*args) (args may be arrays or ShapeDtypeStructs)."""
    return count_jaxpr(jax.make_jaxpr(fn)(*args))
