"""A null baseline: run a skyloc command or benchmark with every ORB keypoint moved by Gaussian noise.

    .venv/bin/python benchmarks/orb_jitter.py [--px 0.05] [--seed 0] -m skyloc.cli evaluate MAP TEST.csv --json J
    .venv/bin/python benchmarks/orb_jitter.py [--px 0.05] benchmarks/bench_robustness.py --scenarios … --json J

A change to the keypoints' positions far below any convention (0.05 px, against ORB's up to 0.6 px level offsets)
shows how much a flight's figures move by chance: an effect must exceed it to be told from noise
(`docs/confidence.md`, "Seventh round"). The noise is added after `features.orb_centres` (where it is on), per
keypoint, from one generator seeded with `--seed` (each process: learn and evaluate draw their own).

`--convention` instead moves every keypoint of pyramid level L ≥ 1 by one offset per level, drawn once from the
seed (learn and evaluate draw the same), with the per-axis size of OpenCV's slip at that level (0.1, 0.1, 0.6 px,
`features.orb_centres`): another keypoint convention as far off as OpenCV's, in a chance direction. A change of
convention that moves a flight no more than that is not told apart by it.
"""

from __future__ import annotations

import argparse
import runpy
import sys
from pathlib import Path

import numpy as np

from skyloc.registration import features

SLIP_PX = (0.0, 0.1, 0.1, 0.6)  # per ORB pyramid level (`features.ORB_LEVELS`): OpenCV's slip's size per axis


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--px", type=float, default=0.05, help="standard deviation of the noise, pixels")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--convention", action="store_true", help="one offset per pyramid level, not per keypoint")
    parser.add_argument("-m", dest="module", help="run this module (as python -m) instead of a script")
    parser.add_argument("rest", nargs=argparse.REMAINDER, help="the script (without -m) and its arguments")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    levels = np.random.default_rng([args.seed, 1]).normal(0.0, 1.0, (len(SLIP_PX), 2)) * np.array(SLIP_PX)[:, None]
    points = features.OpenCVFeatures._points

    def jittered(self, keypoints, *a, **k):
        xy, descriptors = points(self, keypoints, *a, **k)
        if self.binary and len(xy):
            noise = levels[[p.octave for p in keypoints]] if args.convention else rng.normal(0.0, args.px, xy.shape)
            xy = (xy + noise).astype(np.float32)
        return xy, descriptors

    features.OpenCVFeatures._points = jittered
    if args.module:
        sys.argv = [args.module, *args.rest]
        runpy.run_module(args.module, run_name="__main__", alter_sys=True)
    else:
        sys.argv = list(args.rest)
        sys.path.insert(0, str(Path(args.rest[0]).resolve().parent))
        runpy.run_path(args.rest[0], run_name="__main__")


if __name__ == "__main__":
    main()
