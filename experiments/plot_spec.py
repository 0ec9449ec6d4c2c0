"""Plot a spec over a point cloud so a user can check it before running it.

    python -m experiments.plot_spec --spec=spec.json --points=cloud.npy --out=spec.png

--spec: a Spec file (.json or .npz, see coil_jax.spec.Spec.save). --points: optional [N, 3] base-frame cloud
(.npy, or .npz with a `points` array and optional `points_mask`). --out: PNG path.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np


def _load_points(path: str):
    if path.endswith(".npz"):
        with np.load(path) as z:
            if "points" not in z:
                raise SystemExit(f"--points: {path} has no 'points' array (keys: {sorted(z.files)})")
            pts = z["points"]
            mask = z["points_mask"] if "points_mask" in z else None
    else:
        pts, mask = np.load(path), None
    pts = np.asarray(pts, np.float64)
    if pts.ndim == 3:  # [T, N, 3] from a dataset episode: take the first frame
        pts = pts[0]
        mask = None if mask is None else mask[0]
    return pts, mask


def main(argv=None) -> int:
    from coil_jax.spec import Spec
    from coil_jax.spec.plot import plot_spec

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--spec", required=True, help="spec file (.json or .npz)")
    parser.add_argument("--points", default=None, help="point cloud (.npy [N,3] or .npz with 'points')")
    parser.add_argument("--out", default="spec.png", help="output PNG")
    parser.add_argument("--title", default=None)
    parser.add_argument("--elev", type=float, default=25.0)
    parser.add_argument("--azim", type=float, default=-135.0)
    args = parser.parse_args(argv)
    spec = Spec.load(args.spec)
    pts, mask = _load_points(args.points) if args.points else (None, None)
    plot_spec(pts, spec, path=args.out, points_mask=mask, title=args.title, elev=args.elev, azim=args.azim)
    print(f"wrote {args.out}: H={spec.num_steps} steps, K={spec.num_keypoints} keypoints"
          + (f", {len(pts)} points" if pts is not None else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
