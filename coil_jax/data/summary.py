"""Dataset summary: episodes per primitive, objects seen, visibility rates, lengths, success rates."""
from __future__ import annotations

import collections

import numpy as np

from coil_jax.data import dataset as ds

PRIMITIVES = ("random_6dof", "tool_use")


def success_rates(meta: dict) -> dict:
    """Kept / attempted per primitive, summed over the shards' collection info."""
    att, suc = collections.Counter(), collections.Counter()
    for s in meta["shards"]:
        info = s.get("info", {})
        att.update(info.get("attempts", {}))
        suc.update(info.get("success", {}))
    return {p: {"kept": int(suc[p]), "attempted": int(att[p]),
                "rate": (suc[p] / att[p]) if att[p] else None} for p in PRIMITIVES}


def summarize(root: str) -> dict:
    d = ds.Dataset(root)
    names = d.metadata.get("asset_names", [])
    per_prim = collections.Counter()
    kinds = collections.Counter()
    lengths = []
    vis_sum = np.zeros(d.dims["C"])
    vis_any = 0.0
    frames = 0
    pts_valid = 0.0
    for i in range(len(d.shards)):
        a = d.load_shard(i, mmap=("points",))  # the clouds are not summarized: left on disk
        per_prim.update(PRIMITIVES[p] for p in a["primitive"])
        for row in a["asset_kind"]:
            kinds.update((names[k] if 0 <= k < len(names) else str(k)) for k in row if k >= 0)
        lengths.extend(a["length"].tolist())
        valid = np.arange(d.dims["T"])[None] < a["length"][:, None]          # [E, T]
        v = a["visibility"][valid]                                           # [F, M, C]
        vis_sum += v.mean(1).sum(0)
        vis_any += v.any(-1).mean(1).sum()
        pts_valid += a["points_mask"][valid].mean(1).sum()
        frames += int(valid.sum())
    f = max(frames, 1)
    return {"root": root, "episodes": d.num_episodes, "per_primitive": dict(per_prim), "objects_seen": dict(kinds),
            "length": {"min": int(min(lengths, default=0)), "mean": float(np.mean(lengths)) if lengths else 0.0,
                       "max": int(max(lengths, default=0))},
            "visibility_per_camera": (vis_sum / f).round(3).tolist(), "visible_in_any_camera": round(vis_any / f, 3),
            "points_valid_fraction": round(pts_valid / f, 3), "success": success_rates(d.metadata),
            "code_version": d.metadata["code_version"]}


def format_summary(s: dict) -> str:
    lines = [f"dataset {s['root']}: {s['episodes']} episodes  (code {s['code_version']})",
             "  per primitive: " + ", ".join(f"{k}={v}" for k, v in sorted(s["per_primitive"].items())),
             "  success: " + ", ".join(f"{k} {v['kept']}/{v['attempted']}" for k, v in s["success"].items()),
             f"  length: min {s['length']['min']} mean {s['length']['mean']:.1f} max {s['length']['max']}",
             f"  keypoint visibility per camera {s['visibility_per_camera']}, in any {s['visible_in_any_camera']}",
             f"  valid point fraction {s['points_valid_fraction']}",
             "  objects seen: " + ", ".join(f"{k}={v}" for k, v in sorted(s["objects_seen"].items()))]
    return "\n".join(lines)
