#!/usr/bin/env python
"""Each sub-map's common roll, and the truth-free signals of whether its frames could observe it.

    benchmarks/common_roll.py MAP [MAP …] [--sim SIM_DIR …]

Per sub-map with fitted poses it prints: the fitted frames' count, their roll's mean and spread (standard deviation),
the mean's standard error (spread / √n), their pitch's mean, the yaws' spread (circular standard deviation: one
heading, or turns and lines flown both ways) and whether `camera.one_heading` says it was flown one way; per map, the
fitted rolls' spread pooled over its sub-maps (`camera.roll_spread_deg`), which `estimator.unroll_spread_deg` is
set against: under it, the common roll of each sub-map flown one way is taken off. A roll common to
frames all yawed alike moves all their ground the same way, by h·tan(roll), which their GPS baselines cannot see.
`--sim SIM_DIR` (one per MAP, the folder bench_robustness.py keeps under `--out W`, e.g. W/sim/callas/base): the
true rolls of the same frames (flight.csv), and the fitted mean less the true one. For docs/registration.md,
"Eighth round: the roll a one-way line cannot see".
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from skyloc.registration import camera


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("maps", type=Path, nargs="+")
    parser.add_argument("--sim", type=Path, action="append", default=[])
    args = parser.parse_args()
    for i, map_dir in enumerate(args.maps):
        truth = {}
        if i < len(args.sim):
            with (args.sim[i] / "flight.csv").open(newline="") as f:
                truth = {Path(r["file"]).name: r for r in csv.DictReader(f)}
        manifest = json.loads((map_dir / "manifest.json").read_text())
        print(f"\n{map_dir.name}")
        print(f"{'sub':>4}{'n':>4}{'roll':>7}{'±':>5}{'se':>6}{'pitch':>7}{'yaw sd':>7}{'h sd':>6}  unroll"
              + ("  true roll  fit−true" if truth else ""))
        every = []
        for s in manifest["submaps"]:
            z = dict(np.load(map_dir / s["file"], allow_pickle=False))
            poses = camera.unpack({k[len("refine."):]: v for k, v in z.items() if k.startswith("refine.")})
            if poses is None or not np.isfinite(poses.tilt_rms):
                continue
            every.append(poses)
            known = np.isfinite(poses.angles).all(axis=1)
            roll, pitch, yaw = np.degrees(poses.angles[known]).T
            heights = poses.centres[known, 2]
            line = (f"{s['id']:>4}{known.sum():>4}{roll.mean():>+7.2f}{roll.std():>5.2f}"
                    f"{roll.std() / np.sqrt(known.sum()):>6.2f}{pitch.mean():>+7.2f}{camera.yaw_spread_deg(poses):>7.1f}"
                    f"{heights.std():>6.1f}  {"yes" if camera.one_heading(poses) else "no":>6}")
            if truth:
                names = [n for n, k in zip(s["frames"], known) if k]
                true = np.array([float(truth[n]["roll_deg"]) for n in names])
                line += f"  {true.mean():>+9.2f}  {roll.mean() - true.mean():>+8.2f}"
            print(line)
        print(f"{map_dir.name}: rolls' spread pooled over its sub-maps {camera.roll_spread_deg(every):.2f}°")


if __name__ == "__main__":
    main()
