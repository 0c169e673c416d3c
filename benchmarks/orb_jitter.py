"""A null baseline: run a skyloc command or benchmark with every ORB keypoint moved by Gaussian noise.

    .venv/bin/python benchmarks/orb_jitter.py [--px 0.05] [--seed 0] -m skyloc.cli evaluate MAP TEST.csv --json J
    .venv/bin/python benchmarks/orb_jitter.py [--px 0.05] benchmarks/bench_robustness.py --scenarios … --json J

A change to the keypoints' positions far below any convention (0.05 px, against ORB's up to 0.6 px level offsets)
shows how much a flight's figures move by chance: an effect must exceed it to be told from noise
(`docs/simulator.md`, "Seventh round"). The noise is added after `features.orb_centres` (where it is on), per
keypoint, from one generator seeded with `--seed` (each process: learn and evaluate draw their own).
"""

from __future__ import annotations

import argparse
import runpy
import sys
from pathlib import Path

import numpy as np

from skyloc.registration import features


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--px", type=float, default=0.05, help="standard deviation of the noise, pixels")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("-m", dest="module", help="run this module (as python -m) instead of a script")
    parser.add_argument("rest", nargs=argparse.REMAINDER, help="the script (without -m) and its arguments")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    points = features.OpenCVFeatures._points

    def jittered(self, *a, **k):
        xy, descriptors = points(self, *a, **k)
        if self.binary and len(xy):
            xy = (xy + rng.normal(0.0, args.px, xy.shape)).astype(np.float32)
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
