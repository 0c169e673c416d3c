"""A prior map from orthophotos (`skyloc prior`): flights localised with GPS lost from take-off, and its cost.

    nice .venv/bin/python benchmarks/bench_prior.py [--parts callas,naip,learn,scale,area] [--out DIR]
                                                    [--method orb|xfeat] [--matching lighterglue]
                                                    [--area KM2] [--height M]
                                                    [--raster FILE] [--workers N] [--ray ADDRESS] [--reuse]
                                                    [--radius M] [--copies K] [--quick] [--maps A,B]

- callas: a prior of ../shared/data/ortho/callas.tif at 80 m; simulated flights over the same mosaic with GPS
  never seen (`evaluate`, frame by frame; the nominal flight also through `fly --gps-loss 0`, filtered), each
  under one stressor: 25 % higher, 25 % lower, a diagonal heading, dusk, blur. Target median <= 3 m, p90 <= 10 m.
- naip: a prior of NAIP 2012 (and, second, 2009-2016 together) at 1,300 m (a frame spans 1.5 km), flights
  rendered from 2018 and from 2020. Target median <= 15 m, registered >= 80 %.
- learn: Callas, the out leg learnt with GPS into (a) the prior, (b) a map of its own; the way back (15 m to the
  side, dusk) localised on the prior alone, the flown map alone, and both. Target: both at least as good as either.
- scale: build time, views, MB per km² at 80 m (Callas) and 200 m (the demo world, 3 km²); opening time and
  memory; sub-map search cost with thousands of sub-maps (the real keyframes, replicated). Targets: opening a
  10 km² prior < 2 s (extrapolated from the sub-maps per km² measured), search < 2 ms.
- area: a prior of `--area` km² (default 10: a square about the raster's centre) of `--raster` (default NAIP
  2012) at `--height` m (default 200) built for real (`--workers`, `--ray`): frames, build time, MB per km²;
  opening it in a fresh process, lazily (the map's index; what a map from before the index costs at its first
  opening) and reading every sub-map file (`Localiser(lazy=False)`, as every map opened before), the memory it
  holds after opening and after localising; search and verification ms per frame with that many sub-maps, over
  frames rendered from the raster (10 % higher, any heading, darker, blurred), and that both openings give the
  same estimates. With `--radius R`, also opened by area (`search.radius_m`): about the filter's position (each
  frame's true one) and with no position known; with `--copies K`, the same on a synthetic map of K × K copies
  of it side by side (`tile_map`), for how opening and memory grow with the area. `--quick`: each opening once.
- callas `--fly-radius R`: the nominal `fly --gps-loss 0` also on the prior opened by area (radius R).
- opens: `--maps A,B,...` opened in fresh processes, whole and by area (`--radius`), `--repeat` times in turn.
- naip `--hint-error ATT,HEADING`: each flight also with gaussian errors of these σ degrees on its roll/pitch
  and heading hints (`--naip-priors 2012` for one prior).
- naip `--matching lighterglue` (with `--method xfeat`): the prior maps match XFeat keypoints by LighterGlue.
Errors are 3-D (what `evaluate` reports) and horizontal ("h"). Timing figures on shared cores are noisy.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from skyloc import mapstore
from skyloc.config import Config
from skyloc.flight import Anchor
from skyloc.evaluate import evaluate
from skyloc.io.source import ManifestSource
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.live.fly import FlyOptions, fly
from skyloc.localiser import Localiser
from skyloc.search.keyframe import Recogniser
from skyloc.sim.prior import PriorConfig, build_prior
from skyloc.sim.render import Camera, Pose, load_ortho, photometric, render_frame
from skyloc.sim.simulate import SimConfig, simulate
from skyloc.sim.world import ensure_world

DATA = Path(os.environ.get("SKYLOC_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data")  # ../shared/data
CALLAS = DATA / "ortho" / "callas.tif"
NAIP = DATA / "naip"


def errors(result: dict) -> dict[str, float]:
    truth = np.array([r["truth"] for r in result["frames"]])
    estimate = np.array([r["estimate"] for r in result["frames"]])
    h = np.linalg.norm((estimate - truth)[:, :2], axis=1)
    return {"n": result["n"], "median": result["error_m"]["median"], "p90": result["error_m"]["p90"],
            "h_median": float(np.median(h)), "h_p90": float(np.percentile(h, 90)),
            "registered": result["refined_share"] or 0.0, "ms": result["ms_per_frame"]["total"]}


def row(name: str, e: dict[str, float], target: str) -> str:
    return (f"| {name} | {e['n']} | {e['median']:.1f} | {e['p90']:.1f} | {e['h_median']:.1f} | {e['h_p90']:.1f} | "
            f"{100 * e['registered']:.0f} % | {e['ms']:.0f} | {target} |")


HEADER = ("| run | frames | median m | p90 m | h median m | h p90 m | registered | ms/frame | target |\n"
          "|---|---|---|---|---|---|---|---|---|")


def callas(root: Path, method: str, fly_radius: float = 0.0) -> list[str]:
    """`fly_radius` > 0: the nominal flight through `fly --gps-loss 0` also on the prior opened by area
    (`search.radius_m` set in a copy's manifest)."""
    map_dir = root / "callas-80.map"
    t0 = time.perf_counter()
    report = build_prior(CALLAS, map_dir, PriorConfig(altitude_m=80.0), base_config_cells(method, 80.0),
                         progress=False)
    lines = [f"callas prior: {report.views} views, {report.cells} cells in {time.perf_counter() - t0:.0f} s", "",
             HEADER]
    centre = load_ortho(CALLAS).centre
    d = 300.0 / 111_320.0
    diagonal = root / "diagonal.csv"
    diagonal.write_text(f"lat,lon\n{centre[0] - 0.6 * d:.7f},{centre[1] - 0.5 * d / math.cos(math.radians(centre[0])):.7f}\n"
                        f"{centre[0] + 0.6 * d:.7f},{centre[1] + 0.5 * d / math.cos(math.radians(centre[0])):.7f}\n")
    flights = {"nominal 80 m": SimConfig(), "25 % higher (100 m)": SimConfig(altitude_m=100.0),
               "25 % lower (60 m)": SimConfig(altitude_m=60.0),
               "diagonal heading": SimConfig(trajectory="waypoints", waypoints=diagonal),
               "dusk": SimConfig(brightness=-60.0, contrast=0.55, hue_shift_deg=8.0),
               "blur 2 px + noise": SimConfig(blur_sigma_px=2.0, noise_std=4.0)}
    localiser = Localiser(map_dir)
    for i, (name, sim) in enumerate(flights.items()):
        sim.speed_mps, sim.seed = 20.0, 10 + i
        out = simulate(CALLAS, root / f"callas-{i}", sim, progress=False)
        e = errors(evaluate(localiser, read_manifest(out.csv), progress=False))
        lines.append(row(f"callas, {name}", e, "median <= 3, p90 <= 10"))
        if i == 0:
            live = root / "callas-live"
            shutil.copytree(map_dir, root / "callas-fly.map")
            fr = fly(ManifestSource(out.csv), root / "callas-fly.map", live, Config(),
                     FlyOptions(gps_loss=(0.0, None), speed="max", status=False))
            err = np.array(fr.errors_m)
            lines.append(f"| callas, nominal, fly --gps-loss 0 (filtered) | {len(err)} | {np.median(err):.1f} | "
                         f"{np.percentile(err, 90):.1f} | | | | | median <= 3, p90 <= 10 |")
            if fly_radius > 0:
                by_area = root / "callas-fly-area.map"
                shutil.copytree(map_dir, by_area)
                manifest = mapstore.read_manifest(by_area)
                manifest.config["search"]["radius_m"] = fly_radius
                mapstore.write_manifest(by_area, manifest)
                held = len(Localiser(by_area).submaps)
                fr = fly(ManifestSource(out.csv), by_area, root / "callas-live-area", Config(),
                         FlyOptions(gps_loss=(0.0, None), speed="max", status=False))
                err = np.array(fr.errors_m)
                lines.append(f"| callas, nominal, fly --gps-loss 0, opened by area ({fly_radius:g} m: {held} of "
                             f"{len(manifest.submaps)} sub-maps held at first) | {len(err)} | {np.median(err):.2f} | "
                             f"{np.percentile(err, 90):.2f} | | | | | median <= 3, p90 <= 10 |")
    return lines


def base_config_cells(method: str, altitude: float, matching: str | None = None) -> Config:
    from skyloc.sim.prior import _default_config

    config = _default_config(PriorConfig(altitude_m=altitude))
    config.estimator.refine_method = method
    if matching:
        config.estimator.refine_matching = matching
    return config


NAIP_PRIORS = {"2012": (2012,), "2009-2016": (2009, 2010, 2012, 2014, 2015, 2016)}


def naip(root: Path, method: str, priors: str = "2012,2009-2016", attitude_error: tuple[float, float] = (0.0, 0.0),
         matching: str | None = None) -> list[str]:
    """`attitude_error`: (roll/pitch σ, heading σ) degrees of gaussian error on the attitude and heading hints
    the flights' manifests give (`noisy_hints`); where not zero, each flight is localised with the exact hints
    and again with these errors (the frames are rendered at the true attitude)."""
    rasters = {int(p.stem.split("_")[-1][:4]): p for p in sorted(NAIP.glob("m_*.tif"))}
    height = 1300.0  # 2 h tan 30° = 1,501 m across
    lines = ["", HEADER]
    flights = {}
    for year in (2018, 2020):
        sim = SimConfig(altitude_m=height, speed_mps=100.0, lateral_offset_m=200.0, seed=year)
        csv = simulate(rasters[year], root / f"naip-{year}", sim, progress=False).csv
        flights[f"{year}"] = read_manifest(csv)
        if any(attitude_error):
            flights[f"{year}, hint error {attitude_error[0]:g}° / {attitude_error[1]:g}°"] = \
                read_manifest(noisy_hints(csv, *attitude_error, seed=year))
    for name in priors.split(","):
        years = NAIP_PRIORS[name]
        map_dir = root / f"naip-{name}.map"
        t0 = time.perf_counter()
        for year in years:
            build_prior(rasters[year], map_dir, PriorConfig(altitude_m=height),
                        base_config_cells(method, height, matching), progress=False)
        built = time.perf_counter() - t0
        localiser = Localiser(map_dir)
        for year, flight in flights.items():
            e = errors(evaluate(localiser, flight, progress=False))
            lines.append(row(f"naip prior {name} ({built:.0f} s), fly {year} at {height:.0f} m", e,
                             "median <= 15, registered >= 80 %"))
    return lines


def noisy_hints(csv: Path, attitude_deg: float, heading_deg: float, seed: int = 0) -> Path:
    """A copy of a simulated flight's manifest whose roll and pitch (what `evaluate` gives the localiser as the
    attitude hint) carry gaussian errors of σ `attitude_deg`, and its yaw (the heading hint) of σ `heading_deg`:
    an autopilot's attitude is a few tenths of a degree off, its compass heading a few degrees. The images, and
    the true positions judged against, are the true attitude's."""
    import csv as csvlib

    with open(csv, newline="") as f:
        rows = list(csvlib.DictReader(f))
    rng = np.random.default_rng(seed)
    for r in rows:
        for column, sigma in (("roll_deg", attitude_deg), ("pitch_deg", attitude_deg), ("yaw_deg", heading_deg)):
            value = float(r[column]) + rng.normal(0.0, sigma)
            r[column] = f"{value % 360.0 if column == 'yaw_deg' else value:.4f}"
    out = csv.with_name(f"{csv.stem}-hint-error.csv")
    with open(out, "w", newline="") as f:
        writer = csvlib.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return out


def learn_part(root: Path, method: str) -> list[str]:
    prior = root / "learn-prior.map"
    config = base_config_cells(method, 80.0)
    build_prior(CALLAS, prior, PriorConfig(altitude_m=80.0), config, progress=False)
    first = simulate(CALLAS, root / "learn-first", SimConfig(speed_mps=10.0, seed=21), progress=False)
    second = simulate(CALLAS, root / "learn-second", SimConfig(speed_mps=10.0, seed=22, brightness=-35.0,
                                                               contrast=0.75, attitude_jitter_deg=2.0),
                      progress=False)
    out_leg, back = read_manifest(first.leg_csvs["out"]), read_manifest(second.leg_csvs["back"])
    both = root / "learn-both.map"
    shutil.copytree(prior, both)
    learn(out_leg, both, config, progress=False)
    flown = root / "learn-flown.map"
    learn(out_leg, flown, config, progress=False)
    lines = ["", HEADER]
    results = {}
    for name, map_dir in (("prior alone", prior), ("flown out leg alone", flown), ("prior + flown out leg", both)):
        results[name] = errors(evaluate(Localiser(map_dir), back, progress=False))
        lines.append(row(f"callas way back (dusk), {name}", results[name], "both <= either"))
    return lines


def scale(root: Path, method: str) -> list[str]:
    lines = ["", "A large area has 1e6 / spacing² places per km² (edges aside); per-km² and 10 km² figures scale the "
             "measured per-view figures by it.", "",
             "| prior | views | cells | build s | ms/view | MB | kB/view | views/km² | MB/km² | build s/km² | "
             "open s (first, cached) | RSS MB | 10 km²: MB, open s | target |", "|" + "---|" * 14]
    maps = {}
    for name, raster, height in (("callas 80 m", CALLAS, 80.0), ("demo world 200 m", ensure_world(), 200.0)):
        map_dir = root / f"scale-{height:.0f}.map"
        if map_dir.exists():
            shutil.rmtree(map_dir)
        r = build_prior(raster, map_dir, PriorConfig(altitude_m=height), base_config_cells(method, height),
                        progress=False)
        mb = mapstore.map_bytes(map_dir) / 1e6
        opened, held = [], 0.0
        for _ in range(2):  # the first opening calibrates the map's own matches and stores them; then cached
            seconds, held = open_cost(map_dir)
            opened.append(seconds)
        per_km2 = r.views / r.covered_km2  # views per km² of a large area: headings × 1e6 / spacing²
        per_view = r.seconds / r.views
        lines.append(f"| {name} | {r.views} | {r.cells} | {r.seconds:.0f} | {1e3 * per_view:.0f} | {mb:.0f} | "
                     f"{1e3 * mb / r.views:.0f} | {per_km2:.0f} | {mb / r.views * per_km2:.0f} | "
                     f"{per_view * per_km2:.0f} | {opened[0]:.1f}, {opened[1]:.1f} | {held:.0f} | "
                     f"{10 * mb / r.views * per_km2:.0f}, {10 * opened[1] / r.views * per_km2:.1f} | open < 2 s |")
        maps[name] = (map_dir, per_km2)
    lines += ["", "| sub-maps | keyframe samples | search ms (median of 200) | target |", "|---|---|---|---|"]
    localiser = Localiser(maps["callas 80 m"][0])
    rng = np.random.default_rng(0)
    queries = [s.features[i] for s in localiser.submaps for i in range(0, len(s.features), 7)][:200]
    for n in (1000, 3000, 10000):
        recogniser = Recogniser("cnn")
        for k in range(n):
            s = localiser.submaps[k % len(localiser.submaps)]
            f = s.features[s.keyframes]
            recogniser.add(k, s.keyframe_histograms, f + rng.normal(0, 0.05 * f.std(), f.shape).astype(np.float32))
        recogniser.search(None, queries[0])
        times = []
        for q in queries:
            t0 = time.perf_counter()
            recogniser.top_submaps(None, q, localiser.config.estimator.verify_submaps)
            times.append((time.perf_counter() - t0) * 1e3)
        samples = sum(len(localiser.submaps[k % len(localiser.submaps)].keyframes) for k in range(n))
        lines.append(f"| {n} | {samples} | {np.median(times):.2f} | < 2 ms |")
    return lines


def open_cost(map_dir: Path, radius_m: float = 0.0) -> tuple[float, float]:
    """Seconds to open the map in a fresh process (backbone loaded first) and the resident memory it adds, MB;
    `radius_m` > 0: by area, about the anchor."""
    code = ("import time, sys; sys.path[:0] = {path!r}; from skyloc.localiser import Localiser; "
            "from skyloc.describe import make_describer; from skyloc.config import Config; "
            "from bench_live import rss_mb; d = make_describer(Config().descriptor); r = rss_mb(); "
            "t = time.perf_counter(); l = Localiser({map!r}, d, radius_m={radius!r}); "
            "print(time.perf_counter() - t, rss_mb() - r)")
    out = subprocess.run([sys.executable, "-c", code.format(path=[str(Path(__file__).parent)], map=str(map_dir),
                                                            radius=radius_m)],
                         capture_output=True, text=True, check=True).stdout.split()
    return float(out[-2]), float(out[-1])


def opens(args: argparse.Namespace) -> list[str]:
    """Opening the maps of `--maps` in fresh processes, whole (lazily, from the index) and by area (`--radius`),
    taking turns, `--repeat` times each: open s and the RSS it adds."""
    lines = ["| map | views | opening | open s | RSS MB |", "|---|---|---|---|---|"]
    maps = [Path(m) for m in args.maps.split(",")]
    runs: dict[tuple[Path, float], list[tuple[float, float]]] = {}
    for _ in range(args.repeat):
        for m in maps:
            for radius in (0.0, args.radius):
                runs.setdefault((m, radius), []).append(open_cost(m, radius))
    for (m, radius), got in runs.items():
        views = sum(r.n_frames for r in mapstore.read_manifest(m).submaps)
        lines.append(f"| {m.name} | {views} | {'whole, lazy' if not radius else f'by area, {radius:g} m'} | "
                     f"{', '.join(f'{t:.2f}' for t, _ in got)} | {', '.join(f'{r:.0f}' for _, r in got)} |")
    return lines


def area_part(root: Path, method: str, args: argparse.Namespace) -> list[str]:
    """A prior of `args.area` km² built for real; its opening, memory, search and verification (module docstring)."""
    raster, height = args.raster, args.height
    root.mkdir(parents=True, exist_ok=True)
    map_dir = root / f"area-{args.area:g}km2-{height:g}m.map"
    reuse = args.reuse and (map_dir / mapstore.MANIFEST).exists()
    if map_dir.exists() and not reuse:
        shutil.rmtree(map_dir)
    ortho = load_ortho(raster)
    anchor = Anchor(ortho.centre[0], ortho.centre[1], 0.0)
    half = 500.0 * math.sqrt(args.area)
    square = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]])
    area_csv = root / "area.csv"
    area_csv.write_text("lat,lon\n" + "".join(f"{la:.8f},{lo:.8f}\n" for la, lo, _ in anchor.to_geodetic(square)))
    prior = PriorConfig(altitude_m=height, area=area_csv, workers=args.workers, ray=args.ray)
    if reuse:  # the map of an earlier run: its build's figures are not measured again
        entry = mapstore.read_manifest(map_dir).flights[-1]
        views, seconds, km2 = entry["views"], float("nan"), entry["views"] * entry["spacing_m"] ** 2 / 1e6
    else:
        r = build_prior(raster, map_dir, prior, base_config_cells(method, height), progress=False)
        views, seconds, km2 = r.views, r.seconds, r.covered_km2
    manifest = mapstore.read_manifest(map_dir)
    mapstore.open_index(map_dir, manifest.submaps)
    mb = mapstore.map_bytes(map_dir) / 1e6
    index_mb = (map_dir / mapstore.INDEX).stat().st_size / 1e6
    keypoints = list(_keypoint_counts(map_dir, manifest))
    queries = root / "queries.npz"
    truth = _area_queries(ortho, anchor, half - 150.0, height * 1.1, args.queries, queries)
    lines = [f"prior of {raster.name}, {args.area:g} km² at {height:g} m ({method}, {args.workers} worker(s)"
             + (f", Ray {args.ray}" if args.ray else "") + ")", "",
             "| views | cells (sub-maps) | build s | ms/view | ground km² | MB | MB/km² | index MB | "
             "ORB keypoints/view (median) |", "|---|---|---|---|---|---|---|---|---|",
             f"| {views} | {len(manifest.submaps)} | {seconds:.0f} | {1e3 * seconds / views:.0f} | "
             f"{km2:.1f} | {mb:.0f} | {mb / km2:.1f} | {index_mb:.0f} | "
             f"{np.median(keypoints):.0f} |", "",
             "Per frame, ms median: the first pass over the frames / the second (lazy: the first reads the sub-maps "
             "it needs from their files). Estimate: the sub-map's model (read on first use when lazy).", "",
             *PROBE_HEADER]
    near, far = f"near:{args.radius:g}", f"global:{args.radius:g}"
    modes = [("every sub-map file read (lazy=False)", "eager"), ("lazy, no index yet (a map from before it)", "first"),
             ("lazy, index", "lazy"), ("lazy, index (again)", "lazy"), ("every sub-map file read (again)", "eager"),
             (f"by area, {args.radius:g} m about the filter's position", near),
             (f"by area, {args.radius:g} m, no position known (whole map's keyframes)", far)]
    if args.quick:
        modes = [m for m in modes if m[1] != "first" and "again" not in m[0]]
    runs = {}
    for name, mode in modes:
        if mode == "first":
            (map_dir / mapstore.INDEX).unlink()
        runs.setdefault(mode, []).append(p := probe_in_process(map_dir, "lazy" if mode == "first" else mode, queries))
        lines.append(_probe_row(name, p, truth))
    eager = runs["eager"][0]
    inside = np.hypot(*(np.array(eager["en"]) - truth).T) <= args.radius / 2  # placed within the window's reach
    same = {}
    for mode in runs:
        equal = np.array([[a == b and s == t for a, b, s, t in zip(q["en"], eager["en"], q["submap"], eager["submap"])]
                          for q in runs[mode]]).all(0)
        same[mode] = f"{equal.sum()}/{len(equal)} ({equal[inside].sum()}/{inside.sum()} of those placed within " \
                     f"{args.radius / 2:g} m)"
    ratio = np.median([q["open_s"] for q in runs["eager"]]) / np.median([q["open_s"] for q in runs["lazy"]])
    lines += ["", "Same position and sub-map as with every file read: " + "; ".join(f"{m} {v}" for m, v in same.items())
              + f". Lazy opening {ratio:.1f}× faster than reading every file. By area the frames are far apart, so "
              "the window moves at every frame (window ms: reading its sub-maps and computing its own matches). "
              "Targets (a 10 km² prior): open < 2 s, search < 2 ms."]
    if args.copies > 1:
        lines += ["", *tiled(map_dir, root, args, queries, truth)]
    return lines


PROBE_HEADER = ["| opening (fresh process) | open s | RSS MB after opening | after localising (anonymous) | "
                "sub-maps read (held in the window) | window ms | search ms | verification ms | estimate ms | "
                "registered | h median m |", "|---|---|---|---|---|---|---|---|---|---|---|"]


def _probe_row(name: str, p: dict, truth: np.ndarray) -> str:
    h = np.hypot(*(np.array(p["en"]) - truth).T)
    twice = {k: f"{np.median(p[k + '_ms']):.2f} / {np.median(p[k + '_ms_again']):.2f}"
             for k in ("window", "search", "refine", "estimate")}
    held = f"{p['held']} ({p['window']})" if p["window"] else f"{p['held']}"
    return (f"| {name} | {p['open_s']:.2f} | {p['rss_open_mb']:.0f} | {p['rss_after_mb']:.0f} "
            f"({p['anon_after_mb']:.0f}) | {held} | "
            f"{twice['window']} | {twice['search']} | {twice['refine']} | {twice['estimate']} | "
            f"{100 * np.mean(p['refined']):.0f} % | {np.median(h):.1f} |")


def tiled(map_dir: Path, root: Path, args: argparse.Namespace, queries: Path, truth: np.ndarray) -> list[str]:
    """The same openings on a synthetic map of `args.copies`² copies of the built one side by side (`tile_map`):
    how opening and memory grow with the area, whole and by area."""
    big = root / f"{map_dir.stem}-x{args.copies}.map"
    if not (big / mapstore.MANIFEST).exists():
        t0 = time.perf_counter()
        tile_map(map_dir, big, args.copies)
        print(f"tiled map written in {time.perf_counter() - t0:.0f} s", flush=True)
    manifest = mapstore.read_manifest(big)
    views = sum(r.n_frames for r in manifest.submaps)
    km2 = args.copies ** 2 * args.area
    lines = [f"Synthetic map: {args.copies} × {args.copies} copies of it side by side, ~{km2:g} km², {views} views, "
             f"{len(manifest.submaps)} sub-maps, {mapstore.map_bytes(big) / 1e6:.0f} MB, index "
             f"{(big / mapstore.INDEX).stat().st_size / 1e6:.0f} MB. The frames are in the first copy. Its copies' "
             "views are identical, so the whole map's keyframes cannot tell the copies apart (accuracy only with "
             "the filter's position).", "", *PROBE_HEADER]
    for name, mode in (("whole map, lazy, index", "lazy"),
                       (f"by area, {args.radius:g} m about the filter's position", f"near:{args.radius:g}"),
                       (f"by area, {args.radius:g} m, no position known", f"global:{args.radius:g}")):
        lines.append(_probe_row(name, probe_in_process(big, mode, queries), truth))
    return lines


def tile_map(source: Path, out: Path, copies: int) -> None:
    """A synthetic map: `copies` × `copies` copies of `source`'s cells side by side (positions and camera poses
    shifted by its extent, cells and ids renumbered), its index, and its own matches (MAP/outside.npz) as the
    source's, copy by copy (computing them for the whole map is O(samples²): what a first opening of so large a
    map would cost, once). The models are the source's (an unregistered frame is placed in the first copy)."""
    manifest = mapstore.read_manifest(source)
    cells = np.array([r.cell for r in manifest.submaps])
    width = int((cells.max(0) - cells.min(0)).max()) + 1
    cell_m = manifest.submaps[0].cell_m
    own = np.load(source / "outside.npz")
    records, light, best, best_owner, counts = [], [], [], [], []
    out.mkdir(parents=True)
    next_id = 0
    for i in range(copies):
        for j in range(copies):
            renumber = {}
            for r in manifest.submaps:
                s = mapstore.load_submap(source, r)
                shift = np.array([i * width * cell_m, j * width * cell_m, 0.0])
                s.positions = s.positions + shift
                s.refine["pose_centres"] = s.refine["pose_centres"] + shift
                renumber[r.id] = s.id = next_id
                next_id += 1
                data = mapstore._submap_bytes(s)  # written as `save_submap` does, the manifest once at the end
                name = f"submaps/{s.id:06d}.npz"
                mapstore.atomic_write(out / name, data)
                records.append(mapstore._record(s, name, data, [f"{i}-{j}/{f}" for f in r.frames], r.path_length_m,
                                                r.train_ms, [r.cell[0] + i * width, r.cell[1] + j * width], cell_m, 0))
                light.append(mapstore.light(s))
            best.append(own["best"])
            best_owner.append(np.vectorize(renumber.get)(own["best_owner"]))
            counts.append(own["counts"])
    manifest.submaps = records
    mapstore.write_manifest(out, manifest)
    mapstore.write_index(out, records, light)
    arrays = {"version": own["version"], "ids": np.array([r.id for r in records], np.int64),
              "sha256": np.array([r.sha256 for r in records]), "best": np.concatenate(best),
              "best_owner": np.concatenate(best_owner), "counts": np.concatenate(counts)}
    mapstore.atomic_write(out / "outside.npz", mapstore.npz_bytes(arrays))


def _keypoint_counts(map_dir: Path, manifest: mapstore.Manifest):
    """Keypoints per view, over 20 of the sub-maps."""
    for record in manifest.submaps[::max(1, len(manifest.submaps) // 20)]:
        refine = mapstore.load_submap(map_dir, record).refine
        yield from (np.diff(refine["offsets"]).tolist() if "offsets" in refine else [])


def _area_queries(ortho, anchor: Anchor, half: float, height: float, n: int, out: Path) -> np.ndarray:
    """Frames rendered inside the square (any heading, 10 % higher, darker, blurred), saved for the probes; their
    true east/north."""
    rng = np.random.default_rng(16)
    images, truth = [], []
    while len(images) < n:
        en = rng.uniform(-half, half, 2)
        lat, lon, _ = anchor.to_geodetic(np.array([en[0], en[1], 0.0]))
        image, valid = render_frame(ortho, Pose(float(lat), float(lon), height, rng.normal(0, 1), rng.normal(0, 1),
                                                rng.uniform(0, 360)), Camera())
        if valid.all():
            images.append(photometric(image[..., :3], brightness=-20, contrast=0.85, blur_sigma_px=0.8))
            truth.append(anchor.to_enu(np.array([lat]), np.array([lon]), 0.0)[0, :2])
    np.savez(out, images=np.stack(images), truth=np.array(truth))
    return np.array(truth)


STAGES = ("search", "refine", "estimate", "window")  # the Estimate.ms the probes report


def probe(map_dir: str, mode: str, queries: str) -> None:
    """In a fresh process: open the map (`mode` "lazy", "eager", "near:R": by area, radius R m, about the first
    frame, each frame given its true position as the filter's prediction (σ 10 m), or "global:R": by area with no
    position known), localise the saved frames; print JSON."""
    from bench_live import rss_mb
    from skyloc.describe import make_describer

    describer = make_describer(Config().descriptor)
    saved = np.load(queries)
    images, truth = saved["images"], saved["truth"]
    kind, _, radius = mode.partition(":")
    base, anon = rss_mb(), anon_mb()
    t0 = time.perf_counter()
    localiser = Localiser(Path(map_dir), describer, lazy=mode != "eager", radius_m=float(radius or 0),
                          around=truth[0])
    out = {"open_s": time.perf_counter() - t0, "rss_open_mb": rss_mb() - base}
    near = [(t, 10.0) if kind == "near" else None for t in truth]
    estimates = [localiser.localise(image, near=n) for image, n in zip(images, near)]  # sub-maps read on first use
    again = [localiser.localise(image, near=n) for image, n in zip(images, near)]  # what they already read
    anchor = localiser.manifest.anchor
    out.update(rss_after_mb=rss_mb() - base, anon_after_mb=anon_mb() - anon, refined=[e.refined for e in estimates],
               submap=[e.submap for e in estimates], held=len(localiser._held._by_file),
               window=len(localiser.submaps) if localiser.tiles is not None else 0, moves=localiser.revision,
               **{f"{k}_ms": [e.ms.get(k, 0.0) for e in estimates] for k in STAGES},
               **{f"{k}_ms_again": [e.ms.get(k, 0.0) for e in again] for k in STAGES},
               en=[anchor.to_enu(np.array([e.lat]), np.array([e.lon]), 0.0)[0, :2].tolist() for e in estimates])
    print(json.dumps(out))


def anon_mb() -> float:
    """The process's anonymous resident memory, MB: RSS less the pages of mapped files (the index's, when memory-
    mapped), which the kernel drops under pressure and reads again."""
    with open("/proc/self/status") as f:
        return next((int(line.split()[1]) / 1024 for line in f if line.startswith("RssAnon:")), float("nan"))


def probe_in_process(map_dir: Path, mode: str, queries: Path) -> dict:
    code = (f"import sys; sys.path[:0] = {[str(Path(__file__).parent)]!r}; import bench_prior; "
            f"bench_prior.probe({str(map_dir)!r}, {mode!r}, {str(queries)!r})")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(run.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--parts", default="callas,naip,learn,scale")
    parser.add_argument("--out", type=Path, help="keep maps and flights here (default: a temp folder)")
    parser.add_argument("--method", default="orb", help="estimator.refine_method of the prior maps (default orb)")
    parser.add_argument("--area", type=float, default=10.0, help="area part: km² of the prior (default 10)")
    parser.add_argument("--height", type=float, default=200.0, help="area part: the prior's height, m (default 200)")
    parser.add_argument("--raster", type=Path, default=NAIP / "m_4709963_se_14_1_20120731.tif",
                        help="area part: the raster (default NAIP 2012)")
    parser.add_argument("--workers", type=int, default=1, help="area part: processes building cells (default 1)")
    parser.add_argument("--ray", metavar="ADDRESS", help="area part: build cells on this Ray cluster")
    parser.add_argument("--queries", type=int, default=30, help="area part: frames localised (default 30)")
    parser.add_argument("--matching", help="naip part: estimator.refine_matching of the prior maps (e.g. lighterglue "
                        "with --method xfeat; default the config's)")
    parser.add_argument("--naip-priors", default="2012,2009-2016", help="naip part: which priors (2012, 2009-2016)")
    parser.add_argument("--hint-error", default="0,0", metavar="ATT,HEADING",
                        help="naip part: σ degrees of gaussian error on the roll/pitch and heading hints "
                        "(default 0,0)")
    parser.add_argument("--radius", type=float, default=600.0, help="area part: the radius of the openings by "
                        "area, m (default 600)")
    parser.add_argument("--copies", type=int, default=1, help="area part: also open a synthetic map of this many × "
                        "this many copies of the built one side by side (default 1: none)")
    parser.add_argument("--quick", action="store_true", help="area part: each opening once, no opening without index")
    parser.add_argument("--fly-radius", type=float, default=0.0, help="callas part: also fly the nominal flight "
                        "on the prior opened by area, this radius (m)")
    parser.add_argument("--maps", help="opens part: the maps to open, comma-separated")
    parser.add_argument("--repeat", type=int, default=3, help="opens part: openings of each (default 3)")
    parser.add_argument("--reuse", action="store_true", help="area part: open the map an earlier run left in --out "
                        "instead of building it again")
    args = parser.parse_args()
    hint_error = tuple(float(v) for v in args.hint_error.split(","))
    parts = {"callas": lambda root, method: callas(root, method, args.fly_radius),
             "naip": lambda root, method: naip(root, method, args.naip_priors, hint_error, args.matching),
             "learn": learn_part, "scale": scale,
             "area": lambda root, method: area_part(root, method, args), "opens": lambda root, method: opens(args)}
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        for name in args.parts.split(","):
            t0 = time.perf_counter()
            lines = parts[name](root / name, args.method)
            print(f"\n## {name} ({args.method}, {time.perf_counter() - t0:.0f} s)\n")
            print("\n".join(lines), flush=True)


if __name__ == "__main__":
    main()
