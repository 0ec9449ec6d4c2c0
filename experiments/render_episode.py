"""Render one dataset episode to a GIF (or MP4 with imageio-ffmpeg): the MuJoCo scene replayed from the
recorded qpos, with the keypoints (coloured by object, hollow = occluded) and their flows drawn in.

    python -m experiments.render_episode --data=data/default --episode=0 --out=/tmp/ep0.gif \
        [--camera=overview|cam_left|cam_right] [--width=640 --height=360] [--stride=2] [--flow_horizon=10]
    python -m experiments.render_episode data/default 0 /tmp/ep0.gif      # positional form (DATA EPISODE OUT)

Without an OpenGL context (MUJOCO_GL=egl, see coil_jax.data.render) it falls back to a matplotlib view of
the point cloud with a warning; --backend=mujoco makes that an error instead.
"""
from __future__ import annotations

import argparse
import sys


def parse_args(argv):
    p = argparse.ArgumentParser(prog="python -m experiments.render_episode", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("pos", nargs="*", metavar="DATA EPISODE OUT", help="positional form of --data --episode --out")
    p.add_argument("--data", default=None, help="dataset directory (default data/default)")
    p.add_argument("--episode", type=int, default=None, help="episode index over all shards (default 0)")
    p.add_argument("--out", default=None, help="output .gif or .mp4 (default episode_<EPISODE>.gif)")
    p.add_argument("--camera", default="overview", help="overview (free camera), cam_left or cam_right")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--stride", type=int, default=2, help="render every k-th frame")
    p.add_argument("--flow_horizon", type=int, default=10, help="frames of future flow drawn per keypoint")
    p.add_argument("--fps", type=float, default=None, help="default: real time (1 / (ctrl_dt * stride))")
    p.add_argument("--backend", default="auto", choices=("auto", "mujoco", "matplotlib"))
    a = p.parse_args(argv)
    if len(a.pos) > 3:
        p.error(f"at most 3 positional arguments (DATA EPISODE OUT), got {a.pos}")
    pos = list(a.pos) + [None] * (3 - len(a.pos))
    for name, value in zip(("data", "episode", "out"), pos):
        if value is not None:
            if getattr(a, name) is not None:
                p.error(f"{name} given both positionally and as --{name}")
            setattr(a, name, int(value) if name == "episode" else value)
    a.data = a.data or "data/default"
    a.episode = 0 if a.episode is None else a.episode
    a.out = a.out or f"episode_{a.episode}.gif"
    return a


def main(argv=None):
    a = parse_args(sys.argv[1:] if argv is None else argv)
    from coil_jax.data import render

    print(render.render_episode(a.data, a.episode, a.out, stride=a.stride, flow_horizon=a.flow_horizon, fps=a.fps,
                                camera=a.camera, width=a.width, height=a.height, backend=a.backend))


if __name__ == "__main__":
    main()
