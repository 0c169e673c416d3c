"""Accuracy at scale on simulated flights over real orthophotos (run on demand, not in CI).

    .venv/bin/python benchmarks/bench_scenarios.py [callas] [naip] [--out DIR]    (data: $SKYLOC_DATA or ../shared/data)

- callas: the real quarry orthomosaic (0.3 m/px): an out-and-back of ~3 km at 60 m along a zig-zag through
  the quarry; learn on the way out, localise the way back (20 m to the side, heading reversed).
- naip: NAIP imagery of one place in North Dakota (5 m/px), a ~15 km out-and-back (two long lines each way) at 1,100 m with 256 × 192
  frames (frame GSD 5 m: no blurrier than the imagery). Learned on the 2012 image, localised on the way back
  over the 2018 image (the scene changed since the map was made), and, as a control, over 2012 again.
Each prints the evaluate table for skyloc's defaults (verified, refined), the papers' exact pipeline
(`Config.papers()`), SVR-multiple with CNN search but no registration, and the nearest-frame baseline, with
the median heading error against the simulator's true yaw.
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import tempfile
from pathlib import Path

import rasterio
from rasterio.warp import transform as warp_transform

from skyloc.config import Config
from skyloc.describe import make_describer
from skyloc.evaluate import evaluate, format_table, plot
from skyloc.flight import Flight
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser
from skyloc.sim.simulate import SimConfig, simulate

DATA = Path(os.environ.get("SKYLOC_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
# zig-zag through the quarry's valid area, as fractions (x, y) of the raster's width and height
NAIP_PATH = [(0.18, 0.3), (0.82, 0.3), (0.82, 0.7), (0.18, 0.7)]
CALLAS_PATH = [(0.117, 0.425), (0.469, 0.225), (0.820, 0.188), (0.918, 0.400), (0.586, 0.413),
               (0.293, 0.538), (0.215, 0.725)]


def waypoints_csv(ortho: Path, fractions: list[tuple[float, float]], out: Path) -> Path:
    """Write a lat,lon waypoint file from positions given as fractions of the raster."""
    with rasterio.open(ortho) as ds:
        xs, ys = zip(*[ds.transform * (fx * ds.width, fy * ds.height) for fx, fy in fractions])
        lons, lats = warp_transform(ds.crs, "EPSG:4326", list(xs), list(ys))
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["lat", "lon"])
        w.writerows(zip(lats, lons))
    return out


def methods() -> dict[str, Config]:
    """The configurations every scenario compares."""
    plain, nearest = Config(), Config()
    plain.estimator.refine = False
    nearest.estimator.kind, nearest.estimator.refine = "nearest", False
    return {"default": Config(), "papers": Config.papers(), "svr-multiple/cnn": plain, "nearest": nearest}


def compare(train: Flight, test: Flight, out: Path, hit_m: float) -> tuple[dict[str, dict], dict[str, Localiser]]:
    """Learn `train` into one map per configuration of `methods()` and evaluate each on `test`; a sub-map hits
    when it holds a training frame within `hit_m` of the truth (the leg's offset + 10 m: the evaluate default of
    20 m cannot be met by any sub-map when the return leg is flown 20 m aside)."""
    describer = make_describer(Config().descriptor)
    results, localisers = {}, {}
    for name, config in methods().items():
        map_dir = out / name
        if map_dir.exists():
            shutil.rmtree(map_dir)
        learn(train, map_dir, config, describer, progress=False)
        localisers[name] = Localiser(map_dir, describer)
        results[name] = evaluate(localisers[name], test, progress=False, hit_m=hit_m)
    return results, localisers


def report(title: str, results: dict[str, dict], n_train: int, path_m: float) -> None:
    print(f"\n== {title}: learnt {n_train} frames over {path_m:.0f} m; sub-map hit within "
          f"{next(iter(results.values()))['hit_m']:.0f} m ==")
    print(format_table(list(results.items())))
    for name, r in results.items():
        heading = r["heading_error_deg"].get("yaw_deg")
        if heading:
            print(f"{name}: heading error vs true yaw median {heading['median']:.2f}°, p90 {heading['p90']:.2f}° "
                  f"over {heading['n']} frames")


def callas(out: Path) -> None:
    ortho = DATA / "ortho" / "callas.tif"
    config = SimConfig(trajectory="out-and-back", waypoints=waypoints_csv(ortho, CALLAS_PATH, out / "callas-wp.csv"),
                       altitude_m=60.0, lateral_offset_m=20.0, speed_mps=8.0, brightness_std=4.0, seed=3)
    sim = simulate(ortho, out / "callas", config, progress=False)
    print(f"callas: {sim.n_written} frames written, {sim.n_dropped} dropped, {sim.path_length_m:.0f} m planned")
    train, test = read_manifest(sim.leg_csvs["out"]), read_manifest(sim.leg_csvs["back"])
    results, localisers = compare(train, test, out / "callas-maps", hit_m=config.lateral_offset_m + 10.0)
    report("callas quarry, 60 m, back leg 20 m aside", results, len(train.frames), results["default"]["path_length_m"])
    print("plot:", plot(localisers["default"], results["default"], out / "callas.png"))


def naip(out: Path) -> None:
    years = {"2012": DATA / "naip" / "m_4709963_se_14_1_20120731.tif",
             "2018": DATA / "naip" / "m_4709963_se_14_1_20180716.tif"}
    wp = waypoints_csv(years["2012"], NAIP_PATH, out / "naip-wp.csv")
    config = SimConfig(trajectory="out-and-back", waypoints=wp, altitude_m=1100.0, lateral_offset_m=100.0, speed_mps=25.0,
                       image_size=(256, 192), fov_deg=60.0, attitude_jitter_deg=0.5, seed=5)
    flights = {year: simulate(path, out / f"naip-{year}", config, progress=False) for year, path in years.items()}
    sim = flights["2012"]
    print(f"naip: {sim.n_written} frames a year, {sim.n_dropped} dropped, {sim.path_length_m:.0f} m planned, "
          f"frame GSD {sim.gsd_m:.2f} m/px")
    train = read_manifest(sim.leg_csvs["out"])
    for year in ("2018", "2012"):
        test = read_manifest(flights[year].leg_csvs["back"])
        results, localisers = compare(train, test, out / f"naip-maps-{year}", hit_m=config.lateral_offset_m + 10.0)
        report(f"NAIP, learnt on 2012, localised over {year}", results, len(train.frames),
               results["default"]["path_length_m"])
        print("plot:", plot(localisers["default"], results["default"], out / f"naip-{year}.png"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenarios", nargs="*", help="callas and/or naip (default both)")
    parser.add_argument("--out", type=Path, help="keep flights, maps and plots here (default: a temporary folder)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        for name in args.scenarios or ["callas", "naip"]:
            if name not in ("callas", "naip"):
                parser.error(f"unknown scenario {name!r}: choose callas or naip")
            {"callas": callas, "naip": naip}[name](out)


if __name__ == "__main__":
    main()
