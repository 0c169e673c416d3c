"""CPU per localised frame of the live loop's path, on a flight `bench_live.py --out DIR` kept: to compare two
versions of the code on one map, where wall-clock latency on this shared machine moves more than the code does.

    nice .venv/bin/python benchmarks/bench_live.py --speed-mps 24 --replay max --no-autopilot --out DIR
    nice .venv/bin/python benchmarks/bench_localise_cost.py DIR [--every 2] [--repeat 1]

Opens DIR/live.map, and localises the way home's frames (every `--every`-th) through the sequence filter with the
live loop's single-threaded describer and its hints (the altitude held from the last fix, the manifest's heading).
Prints the median / mean wall time of each stage (describe, search, refine, estimate, and the rest: σ, `outside_map`,
the filter), the median process CPU per frame, and a checksum of the positions, σ and flags (the same on one map:
the same estimates). A static map measures `outside_map`'s false level once, at its first weak registration (a map
growing in flight does not): that frame's stage "rest" is seconds, so read the medians.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np

from skyloc.hint import Hint
from skyloc.live.fly import _Flight
from skyloc.localiser import Localiser
from skyloc.search.sequence import SequenceFilter


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dir", type=Path, help="the folder bench_live.py --out kept")
    parser.add_argument("--every", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=1)
    args = parser.parse_args()
    flight = args.dir / "flight" / "flight.csv"
    with open(flight, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["leg"] == "back"][::args.every]
    opened = Localiser(args.dir / "live.map")
    localiser = Localiser(args.dir / "live.map", _Flight._single_threaded(opened.config))
    longer_side = localiser.config.estimator.refine_image_px
    images = [localiser.describer.load(flight.parent / r["file"], longer_side) for r in rows]
    held = float(rows[0]["alt"])
    stages = ("describe", "search", "refine", "estimate")
    out = []
    for _ in range(args.repeat):
        track = SequenceFilter(localiser)
        for r, image in zip(rows, images):
            c0, t0 = time.process_time(), time.perf_counter()
            result = track.localise(image, float(r["time"]), Hint(held, float(r["yaw_deg"]), True))
            wall, cpu = (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3
            raw = result.raw
            out.append([wall, *(raw.ms[k] for k in stages), wall - raw.ms["total"], cpu, *raw.enu[:2], raw.sigma_m,
                        raw.outside_map])
    o = np.array(out, float)
    names = ("total", *stages, "rest")
    print(f"{len(rows)} return frames × {args.repeat}, ms median / mean: "
          + ", ".join(f"{n} {np.median(o[:, i]):.2f} / {np.mean(o[:, i]):.2f}" for i, n in enumerate(names)))
    print(f"process CPU per frame: median {np.median(o[:, 6]):.2f} ms, mean {np.mean(o[:, 6]):.2f} ms")
    print(f"checksum: east {np.nansum(o[:, 7]):.4f}, north {np.nansum(o[:, 8]):.4f}, sigma {np.nansum(o[:, 9]):.4f}, "
          f"outside_map {int(o[:, 10].sum())}")


if __name__ == "__main__":
    main()
