"""What a false registration reaches on a map's own ground: `outside.false_inliers` on each map given.

    .venv/bin/python benchmarks/false_level.py MAP [MAP …] [--pairs 200] [--frames N …]

For each map (e.g. those `bench_robustness.py --out DIR` keeps under DIR/maps): how many pairs of its training
frames have footprints that lie apart (they see different ground), how many of the first `--pairs` drawn
register (falsely, then), the most inliers among them, the weak threshold `outside.weak_inliers` makes of it and
the seconds the measurement took (`docs/confidence.md`, "outside_map"). `--frames N`: the time and peak memory
(tracemalloc) of drawing the pairs (`outside.apart_pairs`) on N footprints spread over 5 km × 5 km, as a prior
map of N views has (no registration).
"""

from __future__ import annotations

import argparse
import time
import tracemalloc
from pathlib import Path

import numpy as np

from skyloc.localiser import Localiser
from skyloc.search import outside


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("maps", type=Path, nargs="*")
    parser.add_argument("--pairs", type=int, default=outside.FALSE_PAIRS)
    parser.add_argument("--frames", type=int, nargs="*", default=[], help="footprints of a synthetic map to draw on")
    args = parser.parse_args()
    for n in args.frames:
        centres = np.random.default_rng(1).uniform(0, 5000, (n, 2))
        prints = outside.Footprints(centres, np.full(n, 60.0), np.zeros(n), np.full(n, 0.5))
        t0 = time.perf_counter()
        drawn = len(outside.apart_pairs(prints, np.ones(n, bool), args.pairs))
        seconds = time.perf_counter() - t0
        tracemalloc.start()
        outside.apart_pairs(prints, np.ones(n, bool), args.pairs)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        print(f"{n} footprints: {drawn} pairs apart drawn in {seconds * 1e3:.0f} ms, peak {peak / 1e6:.1f} MB "
              f"(an n × n distance matrix: {n * n * 8 / 1e9:.2f} GB)")
    for path in args.maps:
        loc = Localiser(path)
        if loc.footprints is None:
            print(f"{path.name:<28} no camera poses: weak below {outside.WEAK_INLIERS}")
            continue
        keypoints = [loc.verifier.frames[s.id].keypoints[i] if s.id in loc.verifier.frames else None
                     for s in loc.submaps for i in range(len(s.track))]
        known = np.array([k is not None for k in keypoints])
        t0 = time.perf_counter()
        level = outside.false_inliers(loc.footprints, keypoints, loc.registrar, args.pairs)
        seconds = time.perf_counter() - t0
        drawn = len(outside.apart_pairs(loc.footprints, known, args.pairs))
        print(f"{path.name:<28} frames {len(keypoints):4d}, pairs apart {count_apart(loc.footprints, known):6d}, "
              f"most inliers of a false registration {level:g} (of {drawn} drawn), "
              f"weak at ≤ {outside.weak_inliers(level)}, {seconds:.2f} s")


def count_apart(f: outside.Footprints, known: np.ndarray, rows: int = 256) -> int:
    """Pairs i < j of known frames whose footprints lie apart, counted a block of rows at a time."""
    c, r = f.centres[known], f.radii[known]
    total = 0
    for a in range(0, len(c), rows):
        gap = np.linalg.norm(c[a:a + rows, None] - c[None], axis=2)
        apart = np.triu(gap > r[a:a + rows, None] + r[None], a + 1)
        total += int(apart.sum())
    return total


if __name__ == "__main__":
    main()
