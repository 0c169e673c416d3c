"""Simulated out-and-back flights for `skyloc benchmark`: folders holding train.csv (out) and test.csv (back).

    .venv/bin/python benchmarks/prepare_bench_flights.py OUT [callas] [demo] [--data ../shared/data]
    skyloc benchmark OUT/callas OUT/demo ../shared/data/seneca ../shared/data/brighton --out bench

- callas: the real quarry orthomosaic, the flight of `bench_scenarios.py` (60 m, 8 m/s, back leg 20 m aside);
- demo: the bundled synthetic world, the flight of `skyloc demo` (80 m, 10 m/s, back leg 15 m aside).
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from bench_scenarios import CALLAS_PATH, DATA, waypoints_csv

from skyloc.demo import demo_flight
from skyloc.sim.simulate import SimConfig, simulate
from skyloc.sim.world import ensure_world


def prepare(name: str, out: Path, data: Path = DATA) -> Path:
    folder = out / name
    if name == "callas":
        ortho = data / "ortho" / "callas.tif"
        config = SimConfig(trajectory="out-and-back", waypoints=waypoints_csv(ortho, CALLAS_PATH, out / "callas-wp.csv"),
                           altitude_m=60.0, lateral_offset_m=20.0, speed_mps=8.0, brightness_std=4.0, seed=3)
    else:
        ortho, config = ensure_world(), demo_flight()
    sim = simulate(ortho, folder, config, progress=False)
    shutil.copyfile(sim.leg_csvs["out"], folder / "train.csv")
    shutil.copyfile(sim.leg_csvs["back"], folder / "test.csv")
    print(f"{folder}: {sim.n_written} frames ({sim.path_length_m:.0f} m planned), {sim.n_dropped} dropped")
    return folder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", type=Path)
    parser.add_argument("flights", nargs="*", help="callas and/or demo (default both)")
    parser.add_argument("--data", type=Path, default=DATA, help=f"the shared data folder (default {DATA})")
    args = parser.parse_args()
    for name in args.flights or ["callas", "demo"]:
        if name not in ("callas", "demo"):
            parser.error(f"unknown flight {name!r}: choose callas or demo")
        prepare(name, args.out, args.data)


if __name__ == "__main__":
    main()
