#!/usr/bin/env python
"""Each sub-map's common roll, and the truth-free signals of whether its frames could observe it.

    benchmarks/common_roll.py MAP [MAP …] [--sim SIM_DIR …]

Per sub-map with fitted poses it prints: the fitted frames' count, their roll's mean and spread (standard deviation),
the mean's standard error (spread / √n), their pitch's mean, the yaws' median angle off their mean (`yaw`: small
for one heading, large for turns and lines flown both ways), the heights' spread, whether `camera.one_heading` says
it was flown one way, and whether the query time takes its common roll off (`off`) with `estimator.unroll_spread_deg`
at `--spread` (1°): where the map's rolls' spread pooled over its sub-maps (`camera.roll_spread_deg`, printed per map)
is under it, each one-way sub-map whose common roll exceeds that spread (`camera.unrolled`). A roll common to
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
    parser.add_argument("--spread", type=float, default=1.0, help="estimator.unroll_spread_deg (°)")
    args = parser.parse_args()
    for i, map_dir in enumerate(args.maps):
        truth = {}
        if i < len(args.sim):
            with (args.sim[i] / "flight.csv").open(newline="") as f:
                truth = {Path(r["file"]).name: r for r in csv.DictReader(f)}
        manifest = json.loads((map_dir / "manifest.json").read_text())
        submaps = []
        for s in manifest["submaps"]:
            z = dict(np.load(map_dir / s["file"], allow_pickle=False))
            poses = camera.unpack({k[len("refine."):]: v for k, v in z.items() if k.startswith("refine.")})
            if poses is not None and np.isfinite(poses.tilt_rms):
                submaps.append((s, poses))
        spread = camera.roll_spread_deg([p for _, p in submaps])
        print(f"\n{map_dir.name}: the rolls' spread pooled over its sub-maps {spread:.2f}°")
        print(f"{'sub':>4}{'n':>4}{'roll':>7}{'±':>5}{'se':>6}{'pitch':>7}{'yaw':>6}{'h sd':>6}{'1-way':>6}{'off':>5}"
              + ("  true roll  fit−true" if truth else ""))
        for s, poses in submaps:
            known = np.isfinite(poses.angles).all(axis=1)
            roll, pitch, _ = np.degrees(poses.angles[known]).T
            off = spread < args.spread and camera.unrolled(poses, spread) is not poses
            line = (f"{s['id']:>4}{known.sum():>4}{roll.mean():>+7.2f}{roll.std():>5.2f}"
                    f"{roll.std() / np.sqrt(known.sum()):>6.2f}{pitch.mean():>+7.2f}"
                    f"{camera.yaw_spread_deg(poses):>6.1f}"
                    f"{poses.centres[known, 2].std():>6.1f}{'yes' if camera.one_heading(poses) else 'no':>6}"
                    f"{'yes' if off else 'no':>5}")
            if truth:
                true = np.array([float(truth[n]["roll_deg"]) for n, k in zip(s["frames"], known) if k])
                line += f"  {true.mean():>+9.2f}  {roll.mean() - true.mean():>+8.2f}"
            print(line)

if __name__ == "__main__":
    main()
