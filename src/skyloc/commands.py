"""What each `skyloc` command does with its parsed arguments: the typed functions of the modules, called and reported.

`skyloc.cli` parses the command line into an `argparse.Namespace` and calls one `cmd_*` here; each resolves the
configuration, calls the module that does the work (`learner.learn`, `localiser.Localiser`, `evaluate.evaluate`,
`live.fly.fly`, ...) and prints what it did. A bad value raises `SkylocError`, which `cli.main` turns into one line
and exit code 2. Modules are imported inside the command that needs them, so `skyloc --help` stays quick.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
from pathlib import Path

from tqdm import tqdm

from skyloc import configure, mapstore, strict_json
from skyloc.config import Config
from skyloc.configure import load_config
from skyloc.errors import MapError, SkylocError


def map_folder(path: Path) -> Path:
    """--map (or MAP) checked before any work: a map is a folder, so a file there is the wrong argument."""
    if path.exists() and not path.is_dir():
        raise SkylocError(f"{path}: a file, not a map (a map is the folder `skyloc learn FLIGHT --map MAP` writes)")
    if path.is_dir() and not (path / mapstore.MANIFEST).exists():
        from skyloc.io.folder import IMAGE_SUFFIXES

        flight = next((p.name for p in sorted(path.iterdir()) if p.suffix.lower() in {*IMAGE_SUFFIXES, ".csv"}), None)
        if flight is not None:  # a flight's folder, not a map (a map learnt until a crash holds only its own files)
            raise SkylocError(f"{path}: a flight's folder (it holds {flight}), not a map (a map is a folder of its "
                              "own: skyloc learn FLIGHT --map NEW)")
    return path


def output_file(path: Path | None, option: str) -> Path | None:
    """An output file's folder made before the work (as --plot does), so a bad path fails now, not at the end."""
    if path is None:
        return None
    if path.is_dir():
        raise SkylocError(f"{path}: {option} names a folder; give a file name")
    above = next(p for p in (path.parent, *path.parent.parents) if p.exists())
    if not above.is_dir():
        raise SkylocError(f"{path}: cannot write {option} there: {above} is a file, not a folder")
    output_folder(path.parent, option)
    return path


def output_folder(path: Path, option: str) -> Path:
    """An output folder made (with its parents) before the work; SkylocError where it cannot be."""
    if path.exists() and not path.is_dir():
        raise SkylocError(f"{path}: {option} names a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SkylocError(f"{path}: cannot create the folder for {option} ({exc.strerror})") from None
    if not os.access(path, os.W_OK):
        raise SkylocError(f"{path}: cannot write into the folder for {option} (permission denied)")
    return path


def resolve_config(args: argparse.Namespace) -> Config:
    """Defaults ← the existing map's config (when appending) or --config FILE ← command-line options."""
    map_folder(args.map)
    if args.config is None and (args.map / mapstore.MANIFEST).exists():
        config = configure.from_dict(mapstore.read_manifest(args.map).config, where=str(args.map))
    else:
        config = load_config(args.config)
    overrides = {("search", "method"): args.search, ("estimator", "kind"): args.estimator,
                 ("submap", "length_m"): args.submap_length, ("submap", "min_frames"): args.min_frames,
                 ("submap", "keyframes"): args.keyframes, ("submap", "kind"): args.submaps,
                 ("submap", "cell_m"): args.cell, ("descriptor", "backbone"): args.backbone,
                 ("descriptor", "weights"): args.weights and str(args.weights.resolve()),
                 ("descriptor", "runtime"): args.runtime, ("estimator", "refine"): args.refine}
    given = []
    for (part, key), value in overrides.items():
        if value is not None:
            setattr(getattr(config, part), key, value)
            given.append(f"{part}.{key} = {value!r}")
    # the file's or map's settings were checked as read: what fails now is the options' doing
    return configure.validate(config, where="the command line's " + ", ".join(given) if given else "config")


def cmd_learn(args: argparse.Namespace) -> None:
    from skyloc.io.sources import read_flight
    from skyloc.learner import learn

    config = resolve_config(args)
    flight = read_flight(args.flight, altitude=args.altitude)
    report = learn(flight, args.map, config, progress=not args.quiet)
    ids = [r.id for r in report.new_submaps]
    new = f"{len(ids)} new sub-maps" + (f" ({ids[0]}–{ids[-1]})" if ids else "")
    refits = f", {report.refits} refits of revisited cells" if report.refits else ""
    closer = f", {report.too_close} not learnt: within submap.min_spacing_m" if report.too_close else ""
    print(f"learnt {report.frames_used} frames ({report.path_length_m:.0f} m{closer}) into {args.map}: {new}{refits}, "
          f"{report.describe_ms:.1f} ms/frame to describe, "
          f"max {max(report.train_ms):.1f} ms from sub-map close to models on disk")
    if report.tag_offset is not None:
        print(report.tag_offset.summary())
    elif config.estimator.refine:
        print("GPS tags' offset from the images: not measured (the map holds no ground flown both ways)")
    report_skips(report.skipped)


def report_skips(skipped: list[tuple[str, str]]) -> None:
    if skipped:
        print(f"skipped {len(skipped)} frame(s):", file=sys.stderr)
        for name, why in skipped:
            print(f"  {why}" if name in why else f"  {name}: {why}", file=sys.stderr)


def checked_radius(args: argparse.Namespace) -> float | None:
    """`--radius`, checked: None where not given (the map's own setting)."""
    if args.radius is not None and not args.radius >= 0:
        raise SkylocError(f"--radius must be 0 (the whole map) or a positive number of metres, not {args.radius}")
    return args.radius


def cmd_localise(args: argparse.Namespace) -> None:
    from skyloc.localiser import Localiser

    output_file(args.csv, "--csv")
    localiser = Localiser(map_folder(args.map), search=args.search, radius_m=checked_radius(args))
    fields = ["file", "x", "y", "z", "lat", "lon", "alt", "submap", "score", "ms", "heading_deg", "refined", "inliers",
              "sigma_m", "outside_map"]
    rows, failed = [], []
    for path in tqdm(args.images, desc="localise", unit="image", disable=args.quiet or len(args.images) < 2):
        try:
            e = localiser.localise_file(path)
        except MapError:
            raise  # the map is damaged: no later image would do better
        except SkylocError as exc:
            failed.append((str(path), str(exc)))
            continue
        rows.append({"file": str(path), "x": f"{e.enu[0]:.2f}", "y": f"{e.enu[1]:.2f}", "z": f"{e.enu[2]:.2f}",
                     "lat": f"{e.lat:.8f}", "lon": f"{e.lon:.8f}", "alt": f"{e.alt:.2f}",
                     "submap": "" if e.submap is None else e.submap, "score": f"{e.score:.4g}", "ms": f"{e.ms['total']:.1f}",
                     "heading_deg": "" if e.heading_deg != e.heading_deg else f"{e.heading_deg:.1f}",
                     "refined": int(e.refined), "inliers": e.inliers,
                     "sigma_m": "" if e.sigma_m != e.sigma_m else f"{e.sigma_m:.2f}",
                     "outside_map": int(e.outside_map)})
    if not rows:
        more = f" (and {len(failed) - 1} more images)" if len(failed) > 1 else ""
        raise SkylocError(failed[0][1] + more)
    out = open(args.csv, "w", newline="") if args.csv else sys.stdout
    try:
        writer = csv.DictWriter(out, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    finally:
        if args.csv:
            out.close()
    report_skips(failed)


def cmd_evaluate(args: argparse.Namespace) -> None:
    from skyloc.evaluate import evaluate, format_table, method_name, plot
    from skyloc.io.sources import read_flight
    from skyloc.localiser import Localiser

    output_file(args.json, "--json")
    output_file(args.plot, "--plot")
    localiser = Localiser(map_folder(args.map), search=args.search, radius_m=checked_radius(args))
    test = read_flight(args.test_flight, altitude=args.altitude)
    results = evaluate(localiser, test, progress=not args.quiet, hints=not args.no_hints)
    table = [(method_name(results), results)]
    if args.sequence:
        filtered = evaluate(localiser, test, progress=not args.quiet, sequence=True)
        table.append((method_name(filtered), filtered))
        results["filtered"] = filtered
    print(format_table(table))
    print(f"outside the map: {results['outside_map_share']:.0%} of frames "
          f"(calibration: worst own match {localiser.calibration.worst:.3f})" + _outside_truth(results))
    coverage = results["sigma_coverage"]
    if coverage["n"]:
        print(f"sigma_m: truth within 1σ on {coverage['1']:.0%}, within 2σ on {coverage['2']:.0%} of {coverage['n']} "
              f"frames (calibrated: about 68 % / 95 %)")
    ms = results["ms_per_frame"]
    refined = "" if results["refined_share"] is None else f", {results['refined_share']:.0%} of frames refined"
    print("ms/frame: " + ", ".join(f"{k} {v:.1f}" for k, v in ms.items()) + f"  ({results['n_submaps']} sub-maps, "
          f"training path {results['path_length_m']:.0f} m{refined})")
    if args.json:
        args.json.write_text(strict_json.dumps(results))
        print(f"metrics: {args.json}")
    if args.plot:
        print(f"plot: {plot(localiser, results, args.plot)}")
    report_skips([(s["file"], s["reason"]) for s in results["skipped"]])


def _outside_truth(results: dict) -> str:
    """', truly outside (footprint): n; precision p, recall r' when the map has camera poses."""
    truth = results.get("outside_map_truth")
    if not truth:
        return ""
    return (f"; truly outside by footprint: {truth['truly_outside']}, flag precision {truth['precision']:.2f}, "
            f"recall {truth['recall']:.2f}")


def cmd_benchmark(args: argparse.Namespace) -> None:
    from skyloc.bench.benchmark import flight_pairs, run_benchmark
    from skyloc.bench.methods import parse_methods
    from skyloc.io.sources import read_flight

    if args.workers < 1:
        raise SkylocError(f"--workers must be at least 1, not {args.workers}")
    config = load_config(args.config)
    pairs = flight_pairs(args.flights, args.altitude)
    for pair in pairs:  # a bad flight is one error now, not a failure in every run of the table
        read_flight(pair.train, pair.altitude)
        read_flight(pair.test, pair.altitude)
    output_folder(args.out, "--out")
    report = run_benchmark(pairs, parse_methods(args.methods), args.out, config, args.workers, args.ray,
                           quiet=args.quiet)
    print(report.files["markdown"].read_text())
    failed = sum(r["status"] != "ok" for r in report.rows)
    print(f"tables: {report.files['markdown']}, {report.files['json']}; summary figure: {report.files['figure']}; "
          f"{len(report.plots)} trajectory plots in {args.out / 'plots'}" + (f"; {failed} run(s) failed" if failed else ""))


def cmd_fly(args: argparse.Namespace) -> None:
    from skyloc.io.source import open_source
    from skyloc.live.fly import FlyOptions, fly, parse_gps_loss
    from skyloc.live.gps import GpsConfig
    from skyloc.live.hints import HintConfig
    from skyloc.live.mavlink import MavlinkConfig
    from skyloc.search.sequence import FilterConfig

    config = resolve_config(args)
    if args.mavlink_rate <= 0 or args.gps_id not in (0, 1, 2):
        raise SkylocError("--mavlink-rate must be positive and --gps-id 0, 1 or 2")
    for option, value, least in (("--fps", args.fps, 0), ("--max-speed", args.max_speed, 0),
                                 ("--gps-timeout", args.gps_timeout, 0), ("--max-coast", args.max_coast, 0),
                                 ("--max-sigma", args.max_sigma, 0), ("--regain-fixes", args.regain_fixes, 0),
                                 ("--satellites", args.satellites, -1)):
        if not value > least:
            raise SkylocError(f"{option} must be {'positive' if least == 0 else 'at least 0'}, not {value}")
    radius_m = checked_radius(args)  # before the source is opened (a camera, a link)
    gps = args.gps or (f"mavlink:{args.mavlink}" if args.camera and args.mavlink else None)  # one link, both ways
    source = open_source(args.source, camera=args.camera, gps=gps, image_topic=args.image_topic,
                         fix_topic=args.fix_topic, rate_hz=args.fps, altitude=args.altitude)
    mavlink = MavlinkConfig(args.mavlink or "", rate_hz=args.mavlink_rate, gps_input=args.gps_input != "off",
                            gps_id=args.gps_id, satellites=args.satellites, extnav=args.extnav,
                            switch_source=args.switch_source, max_coast_s=args.max_coast, max_sigma_m=args.max_sigma,
                            home_alt_msl=args.home_alt_msl, geoid_separation=args.geoid_separation)
    options = FlyOptions(speed=args.speed, gps_loss=parse_gps_loss(args.gps_loss) if args.gps_loss else None,
                         gps=GpsConfig(timeout_s=args.gps_timeout, max_speed_mps=args.max_speed,
                                       regain_fixes=args.regain_fixes),
                         filter=FilterConfig(max_speed_mps=args.max_speed), status=not args.quiet,
                         mavlink=mavlink if args.mavlink or args.nmea else None, nmea=args.nmea,
                         hints=HintConfig(not args.no_hints, not args.no_held_altitude, not args.no_track_heading,
                                          camera_mount=args.camera_mount), radius_m=radius_m)
    out = output_folder(args.out or Path(f"{args.map}.fly"), "--out")
    report = fly(source, args.map, out, config, options)
    print(report.summary())
    print(f"positions: {out / 'positions.csv'}, track: {out / 'track.geojson'}")
    report_skips(report.unreadable)


def cmd_simulate(args: argparse.Namespace) -> None:
    from skyloc.sim.simulate import SimConfig, simulate

    config = SimConfig(trajectory=args.trajectory, waypoints=args.waypoints, lateral_offset_m=args.offset,
                       altitude_m=args.altitude, speed_mps=args.speed, frame_rate_hz=args.fps, fov_deg=args.fov,
                       image_size=args.size, attitude_jitter_deg=args.jitter, ground_alt=args.ground_alt,
                       brightness_std=args.brightness_std, hue_std_deg=args.hue_std, gps_noise_m=args.gps_noise,
                       brightness=args.brightness, contrast=args.contrast, hue_shift_deg=args.hue,
                       blur_sigma_px=args.blur, noise_std=args.noise, line_spacing_m=args.line_spacing,
                       seed=args.seed)
    report = simulate(args.ortho, output_folder(args.out, "--out"), config, progress=not args.quiet)
    legs = "".join(f", {leg} leg: {path}" for leg, path in report.leg_csvs.items())
    print(f"wrote {report.n_written} frames ({report.path_length_m:.0f} m planned, {report.gsd_m:.2f} m/px) to "
          f"{report.csv}{legs}; dropped {report.n_dropped} whose view left the orthophoto's valid area")


def cmd_prior(args: argparse.Namespace) -> None:
    from skyloc.sim.prior import PriorConfig, build_prior

    map_folder(args.map)
    config = load_config(args.config) if args.config else None
    if config is not None:
        config.submap.kind = "cells"  # its cell_m as the file says
    for raster in args.rasters:
        prior = PriorConfig(altitude_m=args.altitude, fov_deg=args.fov, image_size=args.size, spacing_m=args.spacing,
                            headings_deg=args.headings, ground_alt=args.ground_alt, area=args.area, dem=args.dem,
                            workers=args.workers, ray=args.ray)
        r = build_prior(raster, args.map, prior, config, progress=not args.quiet)
        resumed = f" ({r.skipped_cells} cells already built)" if r.skipped_cells else ""
        print(f"{raster}: {r.views} views at {prior.altitude_m:g} m every {r.spacing_m:.1f} m into {r.cells} cells "
              f"of {args.map}{resumed} in {r.seconds:.1f} s")


def cmd_demo(args: argparse.Namespace) -> None:
    from skyloc.demo import run_demo

    report = run_demo(output_folder(args.out, "--out"), quick=args.quick, progress=not args.quiet)
    print(f"\nlearnt {report.n_out} frames on the way out with GPS; localised {report.n_back} frames "
          f"on the way back from the image alone:\n")
    print(report.table)
    if report.live is not None:
        print(f"\nlive (fly): {report.live.summary()}")
    print(f"\ntrajectory plot: {report.plot}")
