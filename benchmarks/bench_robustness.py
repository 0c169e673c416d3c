"""Robustness: real flights split the hard way and simulated flights home that differ from the flight out.

    .venv/bin/python benchmarks/bench_robustness.py [--scenarios a,b] [--config default --config FILE …]
        [--json FILE] [--export DIR] [--out DIR]          (data: $SKYLOC_DATA or ../shared/data)

One table: per scenario and configuration the median, p90 and max horizontal error (m; as `skyloc evaluate`'s
`error_m`), the registered share, the share
of frames whose truth lies within 1 and 2 `sigma_m`, the precision and recall of `outside_map` against the
footprint truth (`skyloc.evaluate.map_overlap`) and the share flagged, and ms per frame; each figure that
misses its target (printed beside it) is marked `!`. `--config` (repeatable) takes a TOML file, `default`, or
a registration method name (`orb`, `sift`, `akaze`, … : the defaults with `estimator.refine_method` set to it).
`--json` keeps every frame (with the terms `sigma_m` was computed from: `docs/confidence.md`), `--export`
writes each scenario's train.csv / test.csv for `skyloc benchmark DIR/*`. Scenarios: `docs/robustness.md`.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from skyloc.config import Config
from skyloc.configure import load_config
from skyloc.describe import make_describer
from skyloc.errors import SkylocError
from skyloc.evaluate import evaluate
from skyloc.flight import Flight, Frame
from skyloc.io.sources import parse_time, read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser
from skyloc.search.outside import OVERLAP
from skyloc.sim.simulate import SimConfig, simulate
from skyloc.sim.world import ensure_world

from bench_scenarios import waypoints_csv

DATA = Path(os.environ.get("SKYLOC_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
TARGETS = {"median": 5.0, "p90": 15.0, "naip_median": 15.0, "cov1": (0.6, 0.8), "cov2": 0.9, "outside": 0.9}


@dataclass
class Scenario:
    train: Flight
    test: Flight
    train_key: str  # scenarios with the same key learn the same flight: one map serves them
    mapped: bool = True  # every test frame is meant to be over mapped ground (accuracy targets apply)
    naip: bool = False  # across years: the median target is NAIP's
    outside_target: bool = False  # the outside_map precision / recall targets apply


# ---- real flights

def _gps_rows(folder: Path) -> list[dict[str, str]]:
    with (folder / "gps.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def _frames(folder: Path, rows: list[dict[str, str]]) -> Flight:
    frames = [Frame(folder / "images" / r["file"], float(r["lat"]), float(r["lon"]), float(r["alt"]),
                    parse_time(r.get("datetime") or r.get("time") or "")) for r in rows]
    return Flight(frames, folder / "gps.csv")


def lines_by_heading(headings: list[float]) -> list[int]:
    """A line number per frame: a new line starts where the heading turns by more than 90° from the last frame."""
    line, out = 0, []
    for i, h in enumerate(headings):
        if i and abs((h - headings[i - 1] + 180.0) % 360.0 - 180.0) > 90.0:
            line += 1
        out.append(line)
    return out


def _direction_split(folder: Path, column: str) -> tuple[list[dict], list[dict], list[int]]:
    """Frames on lines flown along the dominant direction, frames on lines flown the other way (±45°; turns
    left out), and the line number of every frame."""
    rows = [r for r in _gps_rows(folder) if r.get(column)]
    heading = [float(r[column]) % 360.0 for r in rows]
    axis = math.degrees(np.angle(np.sum(np.exp(2j * np.radians(heading))))) / 2.0  # the lines' axis, mod 180°
    forward = np.mean([abs((h - axis + 180) % 360 - 180) < 90 for h in heading]) >= 0.5
    axis = axis if forward else axis + 180.0
    lines = lines_by_heading(heading)
    one, other = [], []
    for r, h in zip(rows, heading):
        off = abs((h - axis + 180.0) % 360.0 - 180.0)
        (one if off < 45.0 else other if off > 135.0 else []).append(r)
    return one, other, lines


def real_csv(name: str) -> Scenario:
    folder = DATA / "thermal" / name
    return Scenario(read_manifest(folder / "train.csv"), read_manifest(folder / "test.csv"), name,
                    outside_target=True)


def seneca() -> Scenario:
    """Learn the lines flown one way, localise the lines between them flown the other way."""
    folder = DATA / "seneca"
    one, other, _ = _direction_split(folder, "gps_track_deg")
    return Scenario(_frames(folder, one), _frames(folder, other), "seneca-lines", outside_target=True)


def brighton() -> Scenario:
    """Learn lines 1 and 3, fly line 2 (lines from DJI's flight yaw)."""
    folder = DATA / "brighton"
    rows = _gps_rows(folder)
    lines = lines_by_heading([float(r["flight_yaw"]) for r in rows])
    train = [r for r, k in zip(rows, lines) if k != 1]
    return Scenario(_frames(folder, train), _frames(folder, [r for r, k in zip(rows, lines) if k == 1]),
                    "brighton-13", outside_target=True)


# ---- simulated flights

# world: ortho, straight line as raster fractions, base flight (the way out is learnt; `offset_m` is the near return)
WORLDS = {
    "callas": dict(path=[(0.14, 0.42), (0.46, 0.24)], altitude_m=60.0, speed_mps=8.0, far_m=160.0),
    "world": dict(path=[(0.25, 0.45), (0.60, 0.45)], altitude_m=80.0, speed_mps=14.0, far_m=220.0),
}
# variant: (changes to the flight home, changes to the flight out)
VARIANTS = {
    "base": ({}, {}),
    "high+50%": ({"return_height_factor": 1.5}, {}),
    "low-30%": ({"return_height_factor": 0.7}, {}),
    "yaw-any": ({"yaw_mode": "uniform"}, {}),
    "aside-40m": ({"lateral_offset_m": 40.0}, {}),
    "dusk": ({"gain": 0.5, "gamma": 1.4}, {}),
    "blur+noise": ({"blur_sigma_px": 1.5, "noise_std": 8.0}, {}),
    "thermal-look": ({"grey": True, "invert": True}, {}),
    "gps-noise-3m": ({}, {"gps_noise_m": (3.0, 3.0, 0.0)}),
    "no-common": ({}, {}),  # the near return and a leg `far_m` aside, with no ground in common, in one test flight
}


def _ortho(world: str) -> Path:
    return DATA / "ortho" / "callas.tif" if world == "callas" else ensure_world()


def _sim(world: str, changes: dict, work: Path, seed: int = 11) -> dict[str, Flight]:
    w = WORLDS[world]
    key = "-".join(f"{k}={v}" for k, v in sorted(changes.items())) or "base"
    folder = work / "sim" / world / key.replace("/", "_").replace(" ", "")
    ortho = _ortho(world)
    if not (folder / "flight.csv").is_file():
        config = SimConfig(trajectory="out-and-back", waypoints=waypoints_csv(ortho, w["path"], work / f"{world}-wp.csv"),
                           altitude_m=w["altitude_m"], speed_mps=w["speed_mps"], lateral_offset_m=10.0,
                           image_size=(384, 288), brightness_std=3.0, seed=seed)
        simulate(ortho, folder, replace(config, **changes), progress=False)
    return {leg: read_manifest(folder / f"{leg}.csv") for leg in ("out", "back")}


def simulated(world: str, variant: str, work: Path) -> Scenario:
    home, out = VARIANTS[variant]
    train = _sim(world, out, work)["out"]
    test = _sim(world, home, work)["back"]
    key = f"{world}-" + ("gps-noise" if out else "base")
    if variant != "no-common":
        return Scenario(train, test, key)
    far = _sim(world, {"lateral_offset_m": WORLDS[world]["far_m"]}, work)["back"]
    both = Flight(test.frames + far.frames, test.source)
    return Scenario(train, both, key, mapped=False, outside_target=True)


def naip(work: Path) -> Scenario:
    """Learn over NAIP 2012, fly home over NAIP 2018 at 1,350 m: a 320 × 240 frame of 60° spans 1,560 m on the
    ground (312 NAIP pixels of 5 m; frame pixels 4.9 m), the way home 150 m aside."""
    years = {y: DATA / "naip" / f"m_4709963_se_14_1_{d}.tif" for y, d in (("2012", "20120731"), ("2018", "20180716"))}
    wp = waypoints_csv(years["2012"], [(0.3, 0.5), (0.7, 0.5)], work / "naip-wp.csv")
    config = SimConfig(trajectory="out-and-back", waypoints=wp, altitude_m=1350.0, lateral_offset_m=150.0,
                       speed_mps=40.0, image_size=(320, 240), attitude_jitter_deg=0.5, seed=5)
    legs = {}
    for year, tif in years.items():
        folder = work / "sim" / f"naip-{year}"
        if not (folder / "flight.csv").is_file():
            simulate(tif, folder, config, progress=False)
        legs[year] = {leg: read_manifest(folder / f"{leg}.csv") for leg in ("out", "back")}
    return Scenario(legs["2012"]["out"], legs["2018"]["back"], "naip-2012", naip=True)


def scenarios() -> list[str]:
    return (["thermal-m2ea", "thermal-m3t", "seneca-lines", "brighton-line2"]
            + [f"{w}:{v}" for w in WORLDS for v in VARIANTS] + ["naip-years"])


def build(name: str, work: Path) -> Scenario:
    if name.startswith("thermal-"):
        return real_csv(name.split("-", 1)[1])
    if name == "seneca-lines":
        return seneca()
    if name == "brighton-line2":
        return brighton()
    if name == "naip-years":
        return naip(work)
    world, variant = name.split(":")
    return simulated(world, variant, work)


# ---- configurations and the table

def parse_config(value: str) -> tuple[str, Config]:
    if value == "default":
        return "default", Config()
    path = Path(value)
    if path.suffix == ".toml" or path.exists():
        return path.stem, load_config(path)
    config = Config()
    config.estimator.refine_method = value
    return value, config.validate()


def horizontal_errors(r: dict, scenario: Scenario) -> np.ndarray:
    """East/north error (m) of the placed frames; over mapped ground only where the scenario mixes in frames
    that are not (no-common: its accuracy is the near leg's, its outside_map figures are over both)."""
    rows = [f for f in r["frames"] if np.isfinite(f["estimate"]).all()]
    if not scenario.mapped and any(f["map_overlap"] is not None for f in rows):
        rows = [f for f in rows if f["map_overlap"] is not None and f["map_overlap"] >= OVERLAP] or rows
    return np.array([np.hypot(f["estimate"][0] - f["truth"][0], f["estimate"][1] - f["truth"][1]) for f in rows])


def summarise(r: dict, scenario: Scenario) -> dict:
    cov, out = r["sigma_coverage"], r["outside_map_truth"] or {}
    ms = r["ms_per_frame"]["total"]
    error = horizontal_errors(r, scenario)
    return {"n": r["n"], "median": float(np.median(error)), "p90": float(np.percentile(error, 90)),
            "max": float(error.max()),
            "registered": r["refined_share"] if r["refined_share"] is not None else float("nan"),
            "cov1": cov["1"], "cov2": cov["2"], "out_p": out.get("precision", float("nan")),
            "out_r": out.get("recall", float("nan")), "flagged": r["outside_map_share"], "ms": ms,
            "mapped": scenario.mapped, "naip": scenario.naip, "outside_target": scenario.outside_target}


def _mark(value: float, ok: bool | None, fmt: str) -> str:
    if not np.isfinite(value):
        return "-"
    return format(value, fmt) + ("!" if ok is not None and not ok else "")


def row_text(name: str, config: str, s: dict) -> str:
    t = TARGETS
    median_target = t["naip_median"] if s["naip"] else t["median"]
    accuracy = s["mapped"]
    cells = [
        _mark(s["median"], s["median"] <= median_target if accuracy else None, ".1f"),
        _mark(s["p90"], s["p90"] <= t["p90"] if accuracy and not s["naip"] else None, ".1f"),
        _mark(s["max"], None, ".0f"),
        _mark(s["registered"], None, ".0%"),
        _mark(s["cov1"], t["cov1"][0] <= s["cov1"] <= t["cov1"][1], ".0%"),
        _mark(s["cov2"], s["cov2"] >= t["cov2"], ".0%"),
        _mark(s["out_p"], s["out_p"] >= t["outside"] if s["outside_target"] else None, ".2f"),
        _mark(s["out_r"], s["out_r"] >= t["outside"] if s["outside_target"] else None, ".2f"),
        _mark(s["flagged"], None, ".0%"),
        _mark(s["ms"], None, ".0f"),
    ]
    return f"{name:<24}{config:<10}{s['n']:>4}" + "".join(f"{c:>9}" for c in cells)


HEADER = (f"{'scenario':<24}{'config':<10}{'n':>4}" + "".join(f"{c:>9}" for c in (
    "median", "p90", "max", "reg", "1σ", "2σ", "out P", "out R", "flagged", "ms")))
LEGEND = (f"targets: median ≤ {TARGETS['median']:g} m and p90 ≤ {TARGETS['p90']:g} m over mapped ground (NAIP "
          f"across years: median ≤ {TARGETS['naip_median']:g} m); 1σ coverage {TARGETS['cov1'][0]:.0%}–"
          f"{TARGETS['cov1'][1]:.0%}, 2σ ≥ {TARGETS['cov2']:.0%}; outside_map precision and recall ≥ "
          f"{TARGETS['outside']:g} on the real flights and no-common (- : undefined, nothing flagged or nothing "
          "truly outside); ! marks a miss")


def export(name: str, scenario: Scenario, folder: Path) -> None:
    """train.csv / test.csv (absolute image paths) for `skyloc benchmark`."""
    target = folder / name.replace(":", "-")
    target.mkdir(parents=True, exist_ok=True)
    for part, flight in (("train", scenario.train), ("test", scenario.test)):
        with (target / f"{part}.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["file", "lat", "lon", "alt", "time"])
            w.writerows([(str(fr.path.resolve()), f"{fr.lat:.9f}", f"{fr.lon:.9f}", f"{fr.alt:.3f}",
                          "" if fr.time is None else f"{fr.time:.3f}") for fr in flight.frames])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenarios", help=f"comma-separated subset of: {', '.join(scenarios()).replace('%', '%%')} "
                                            "(world:* or callas:* take a world's every variant)")
    parser.add_argument("--config", action="append", help="TOML file, 'default' or a refine method (repeatable)")
    parser.add_argument("--json", type=Path, help="write every result, frames included, here")
    parser.add_argument("--export", type=Path, help="write each scenario's train.csv / test.csv under this folder")
    parser.add_argument("--out", type=Path, help="keep flights and maps here (default: a temporary folder)")
    args = parser.parse_args()
    names = scenarios()
    if args.scenarios:
        wanted = [s.strip() for s in args.scenarios.split(",") if s.strip()]
        chosen = []
        for w in wanted:
            matched = [n for n in names if n == w or (w.endswith(":*") and n.startswith(w[:-1]))]
            if not matched:
                parser.error(f"unknown scenario {w!r}; choose from {', '.join(names)}")
            chosen += [m for m in matched if m not in chosen]
        names = chosen
    configs = [parse_config(c) for c in (args.config or ["default"])]
    describer = make_describer(Config().descriptor)
    results: dict[str, dict] = {}
    print(LEGEND)
    print(HEADER)
    print("-" * len(HEADER))
    with tempfile.TemporaryDirectory() as tmp:
        work = args.out or Path(tmp)
        maps: dict[tuple[str, str], Localiser] = {}
        for name in names:
            scenario = build(name, work)
            if args.export:
                export(name, scenario, args.export)
            for label, config in configs:
                started = time.perf_counter()
                try:
                    key = (scenario.train_key, label)
                    if key not in maps:
                        folder = work / "maps" / f"{scenario.train_key}-{label}"
                        shutil.rmtree(folder, ignore_errors=True)
                        learn(scenario.train, folder, config, describer, progress=False)
                        maps[key] = Localiser(folder, describer)
                    r = evaluate(maps[key], scenario.test, progress=False)
                except SkylocError as exc:
                    print(f"{name:<24}{label:<10} failed: {exc}")
                    continue
                s = summarise(r, scenario)
                print(row_text(name, label, s) + f"   ({time.perf_counter() - started:.0f} s)", flush=True)
                results[f"{name}|{label}"] = {"summary": s, "result": r}
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=float))
        print(f"results: {args.json}")


if __name__ == "__main__":
    main()
