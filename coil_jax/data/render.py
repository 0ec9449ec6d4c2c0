"""Render an episode of a dataset to a GIF/MP4: point cloud + keypoints with their flows (matplotlib).

The dataset does not store object poses, so this draws what the policy sees: the fused point cloud of the
frame (grey), the keypoints coloured by slot (filled = visible in some camera, hollow = occluded) and each
keypoint's flow over the next `flow_horizon` frames (lines). MuJoCo offscreen rendering
(mujoco.Renderer, MUJOCO_GL=egl/osmesa) would need per-frame object poses in the dataset: not yet done.
"""
from __future__ import annotations

import numpy as np

from coil_jax.data import dataset as ds


def render_episode(root: str, episode: int, out_path: str, stride: int = 2, flow_horizon: int = 10,
                   fps: int = 10) -> str:
    import imageio
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = ds.Dataset(root)
    if not 0 <= episode < d.num_episodes:
        raise IndexError(f"{root}: episode {episode} out of range [0, {d.num_episodes})")
    ep = next(e for i, e in enumerate(d.episodes()) if i == episode)
    T = ep["keypoints"].shape[0]
    colours = plt.get_cmap("tab10")(ep["keypoint_slot"] % 10)
    lo = np.minimum(ep["keypoints"].reshape(-1, 3).min(0), [0.1, -0.5, 0.0])
    hi = np.maximum(ep["keypoints"].reshape(-1, 3).max(0), [0.9, 0.5, 0.4])
    frames = []
    fig = plt.figure(figsize=(6, 5), dpi=80)
    for t in range(0, T, stride):
        fig.clf()
        ax = fig.add_subplot(projection="3d")
        pts = ep["points"][t][ep["points_mask"][t]].astype(np.float32)
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=1, c="0.6")
        kp = ep["keypoints"][t]
        vis = ep["visibility"][t].any(-1)
        ax.scatter(kp[vis, 0], kp[vis, 1], kp[vis, 2], s=12, c=colours[vis])
        ax.scatter(kp[~vis, 0], kp[~vis, 1], kp[~vis, 2], s=12, facecolors="none", edgecolors=colours[~vis])
        fut = ep["keypoints"][t:min(T, t + flow_horizon)]
        for m in range(kp.shape[0]):
            ax.plot(fut[:, m, 0], fut[:, m, 1], fut[:, m, 2], c=colours[m], lw=1)
        a = ep["actions"][t]
        ax.scatter([a[0]], [a[1]], [a[2]], marker="x", c="r", s=30)
        ax.set_xlim(lo[0], hi[0]); ax.set_ylim(lo[1], hi[1]); ax.set_zlim(lo[2], hi[2])
        ax.set_title(f"episode {episode} ({['random 6-DoF', 'tool use'][int(ep['primitive'])]}) frame {t}/{T}")
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    imageio.mimsave(out_path, frames, duration=1.0 / fps) if out_path.endswith(".gif") else \
        imageio.mimsave(out_path, frames, fps=fps)
    return out_path
