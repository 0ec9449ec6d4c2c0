"""Render one episode: python -m experiments.render_episode data/default 0 /tmp/ep0.gif"""
import sys

from coil_jax.data import render


def main(argv):
    root = argv[1] if len(argv) > 1 else "data/default"
    ep = int(argv[2]) if len(argv) > 2 else 0
    out = argv[3] if len(argv) > 3 else f"episode_{ep}.gif"
    print(render.render_episode(root, ep, out))


if __name__ == "__main__":
    main(sys.argv)
