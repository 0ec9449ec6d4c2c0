"""Look at a spec before running it: the scene's point cloud with keypoints and their target paths.

`plot_spec(points, spec, path="spec.png")` draws two panels (matplotlib, Agg backend): a 3D view and a top-down
(x-y) view. Cloud points are grey, shaded by height; each keypoint's path c_0 -> c_{H-1} is a coloured line
(colour per keypoint), with a circle at the start, small dots at intermediate steps and a star at the goal.
"""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from coil_jax.spec.spec import Spec, SpecError  # noqa: E402


def plot_spec(points, spec: Spec, path: str | None = None, points_mask=None, max_points: int = 20000,
              title: str | None = None, elev: float = 25.0, azim: float = -135.0, seed: int = 0,
              context: float = 0.12):
    """points: [N, 3] base-frame cloud (or None); spec: Spec; path: PNG to write (None: just return).
    context: metres of scene shown around the spec's bounding box.

    Returns the matplotlib Figure (close it with `plt.close(fig)` when done)."""
    if points is None:
        pts = np.zeros((0, 3))
    else:
        pts = np.asarray(points, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise SpecError(f"points: expected shape [N, 3], got {pts.shape}")
        if points_mask is not None:
            mask = np.asarray(points_mask, bool)
            if mask.shape != (len(pts),):
                raise SpecError(f"points_mask: expected shape [{len(pts)}], got {mask.shape}")
            pts = pts[mask]
        pts = pts[np.isfinite(pts).all(1)]
        # Only the scene around the spec: a whole-room cloud would shrink the paths to a dot.
        c_all = np.asarray(spec.targets, np.float64).reshape(-1, 3)
        near = np.all((pts >= c_all.min(0) - context) & (pts <= c_all.max(0) + context), axis=1)
        pts = pts[near]
        if len(pts) > max_points:  # keep the figure light
            pts = pts[np.random.default_rng(seed).choice(len(pts), max_points, replace=False)]
    c = np.asarray(spec.targets, np.float64)
    h, k, _ = c.shape
    colors = plt.get_cmap("tab10" if k <= 10 else "turbo")(np.linspace(0, 1, k) if k > 10 else np.arange(k))

    fig = plt.figure(figsize=(13, 6))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    if len(pts):
        z = pts[:, 2]
        shade = (z - z.min()) / max(np.ptp(z), 1e-9)
        gray = plt.get_cmap("Greys")(0.25 + 0.5 * shade)
        ax3.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=1, c=gray, depthshade=False, alpha=0.5)
        order = np.argsort(z)  # top view: higher points drawn last
        ax2.scatter(pts[order, 0], pts[order, 1], s=1, c=gray[order], alpha=0.6)
    for j in range(k):
        col = colors[j]
        label = spec.names[j] if spec.names is not None else f"kp {j}"
        ax3.plot(c[:, j, 0], c[:, j, 1], c[:, j, 2], "-", color=col, lw=1.8)
        ax2.plot(c[:, j, 0], c[:, j, 1], "-", color=col, lw=1.8, label=label if k <= 12 else None)
        if h > 2:
            ax3.scatter(c[1:-1, j, 0], c[1:-1, j, 1], c[1:-1, j, 2], s=8, color=col, depthshade=False)
            ax2.scatter(c[1:-1, j, 0], c[1:-1, j, 1], s=8, color=col)
        for ax, xyz in ((ax3, c[0, j]), (ax2, c[0, j, :2])):
            ax.scatter(*xyz, s=45, facecolors="white", edgecolors=[col], linewidths=1.8, zorder=5)
        ax3.scatter(*c[-1, j], s=110, marker="*", color=col, edgecolors="k", linewidths=0.4, depthshade=False)
        ax2.scatter(*c[-1, j, :2], s=110, marker="*", color=col, edgecolors="k", linewidths=0.4, zorder=6)

    # View: the spec's bounding box plus `context` metres of scene around it, true aspect ratio.
    lo = c.reshape(-1, 3).min(0) - context
    hi = c.reshape(-1, 3).max(0) + context
    if len(pts):
        lo[2] = max(lo[2], pts[:, 2].min() - 0.01)
    ax3.set_xlim(lo[0], hi[0])
    ax3.set_ylim(lo[1], hi[1])
    ax3.set_zlim(lo[2], hi[2])
    ax3.set_box_aspect(tuple(hi - lo))
    ax3.view_init(elev=elev, azim=azim)
    ax3.set_xlabel("x [m]")
    ax3.set_ylabel("y [m]")
    ax3.set_zlabel("z [m]")
    ax3.set_title("3D (base frame)")
    ax2.set_aspect("equal")
    ax2.set_xlim(lo[0], hi[0])
    ax2.set_ylim(lo[1], hi[1])
    ax2.set_xlabel("x [m] (forward)")
    ax2.set_ylabel("y [m] (left)")
    ax2.set_title("top view   o start   . steps   * goal")
    ax2.grid(alpha=0.3)
    if k <= 12:
        ax2.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    ids = "" if spec.object_ids is None else f", objects {sorted(set(spec.object_ids.tolist()))}"
    fig.suptitle(title or f"spec: H={h} steps, K={k} keypoints{ids}"
                 + (f"\n{spec.meta['instruction']}" if "instruction" in spec.meta else ""))
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig
