"""The `skyloc` command: thin argument parsing over the typed functions of the modules."""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

from tqdm import tqdm

from skyloc import __version__, configure, mapstore, strict_json
from skyloc.config import Config
from skyloc.configure import load_config
from skyloc.errors import SkylocError
from skyloc.estimators import ESTIMATORS
from skyloc.search import SEARCHES


def resolve_config(args: argparse.Namespace) -> Config:
    """Defaults ← the existing map's config (when appending) or --config FILE ← command-line options."""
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
    for (part, key), value in overrides.items():
        if value is not None:
            setattr(getattr(config, part), key, value)
    return configure.validate(config)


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

    localiser = Localiser(args.map, search=args.search, radius_m=checked_radius(args))
    fields = ["file", "x", "y", "z", "lat", "lon", "alt", "submap", "score", "ms", "heading_deg", "refined", "inliers",
              "sigma_m", "outside_map"]
    rows, failed = [], []
    for path in tqdm(args.images, desc="localise", unit="image", disable=args.quiet or len(args.images) < 2):
        try:
            e = localiser.localise_file(path)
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

    localiser = Localiser(args.map, search=args.search, radius_m=checked_radius(args))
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

    if args.workers < 1:
        raise SkylocError(f"--workers must be at least 1, not {args.workers}")
    config = load_config(args.config)
    pairs = flight_pairs(args.flights, args.altitude)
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
    out = args.out or Path(f"{args.map}.fly")
    report = fly(source, args.map, out, config, options)
    print(report.summary())
    print(f"positions: {out / 'positions.csv'}, track: {out / 'track.geojson'}")
    report_skips(report.unreadable)


def floats(n: int):
    """argparse type: 'a,b,c' (or one value for all n) → a tuple of n floats (n = 0: of any number)."""
    def parse(text: str) -> tuple[float, ...]:
        values = [float(v) for v in text.split(",")]
        if n == 0:  # any number
            return tuple(values)
        if len(values) == 1:
            values *= n
        if len(values) != n:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}")
        return tuple(values)
    return parse


def pixels(text: str) -> tuple[int, int]:
    """argparse type: 'WIDTHxHEIGHT' → (width, height)."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 512x384, got {text!r}") from None
    if width < 16 or height < 16:
        raise argparse.ArgumentTypeError(f"image size {text!r} is too small (at least 16x16)")
    return width, height


def cmd_simulate(args: argparse.Namespace) -> None:
    from skyloc.sim.simulate import SimConfig, simulate

    config = SimConfig(trajectory=args.trajectory, waypoints=args.waypoints, lateral_offset_m=args.offset,
                       altitude_m=args.altitude, speed_mps=args.speed, frame_rate_hz=args.fps, fov_deg=args.fov,
                       image_size=args.size, attitude_jitter_deg=args.jitter, ground_alt=args.ground_alt,
                       brightness_std=args.brightness_std, hue_std_deg=args.hue_std, gps_noise_m=args.gps_noise,
                       brightness=args.brightness, contrast=args.contrast, hue_shift_deg=args.hue,
                       blur_sigma_px=args.blur, noise_std=args.noise, line_spacing_m=args.line_spacing,
                       seed=args.seed)
    report = simulate(args.ortho, args.out, config, progress=not args.quiet)
    legs = "".join(f", {leg} leg: {path}" for leg, path in report.leg_csvs.items())
    print(f"wrote {report.n_written} frames ({report.path_length_m:.0f} m planned, {report.gsd_m:.2f} m/px) to "
          f"{report.csv}{legs}; dropped {report.n_dropped} whose view left the orthophoto's valid area")


def cmd_prior(args: argparse.Namespace) -> None:
    from skyloc.sim.prior import PriorConfig, build_prior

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

    report = run_demo(args.out, quick=args.quick, progress=not args.quiet)
    print(f"\nlearnt {report.n_out} frames on the way out with GPS; localised {report.n_back} frames "
          f"on the way back from the image alone:\n")
    print(report.table)
    if report.live is not None:
        print(f"\nlive (fly): {report.live.summary()}")
    print(f"\ntrajectory plot: {report.plot}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="skyloc", description="A UAV's position from a single camera image, "
                                     "learnt in flight from GPS-tagged frames.")
    parser.add_argument("--version", action="version", version=f"skyloc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--quiet", action="store_true", help="no progress bars")

    def radius(p: argparse.ArgumentParser) -> None:
        p.add_argument("--radius", type=float, metavar="M",
                       help="open the map by area: hold only the sub-maps within M metres of the aircraft, as the "
                            "sequence filter predicts it (a large prior; default the map's search.radius_m, 0: the "
                            "whole map; docs/prior.md)")

    p = sub.add_parser("learn", help="learn a flight (CSV manifest or image folder) into a map, in flight order")
    p.add_argument("flight", type=Path, help="manifest CSV (file,lat,lon,alt[,time]) or a folder of GPS-tagged images")
    p.add_argument("--map", type=Path, required=True, help="map directory (created, or appended to)")
    p.add_argument("--config", type=Path, help="TOML file with [submap], [descriptor], [search], [estimator]")
    p.add_argument("--search", choices=list(SEARCHES), help="sub-map search (default cnn): "
                   + "; ".join(f"{name}: {about}" for name, (_, _, about) in SEARCHES.items()))
    p.add_argument("--estimator", choices=list(ESTIMATORS), help="position estimator (default svr, one per sub-map): "
                   + "; ".join(f"{name}: {about}" for name, (_, about) in ESTIMATORS.items()))
    p.add_argument("--submap-length", type=float, metavar="M", help="close a sub-map after M metres (default 100)")
    p.add_argument("--min-frames", type=int, metavar="N", help="... and at least N frames (default 5)")
    p.add_argument("--keyframes", type=int, metavar="K", help="keyframes per sub-map (default 3)")
    p.add_argument("--submaps", choices=["track", "cells"], help="cut sub-maps along the track (default, the "
                   "papers') or into square cells of the ground that revisits join (surveys)")
    p.add_argument("--cell", type=float, metavar="M", help="side of a cell in metres (default 100)")
    p.add_argument("--backbone", help="CNN backbone: efficientnet-lite0 (default) or resnet18 (needs --weights)")
    p.add_argument("--weights", type=Path, help="backbone weights file (e.g. torchvision resnet18 state dict)")
    p.add_argument("--runtime", choices=["auto", "onnx", "torch"], help="backbone runtime (default auto)")
    p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=None,
                   help="keep keypoints; verify the sub-map and refine each position by registering the image to "
                        "its most similar training frames (on by default; --no-refine for the papers' estimators)")
    p.add_argument("--altitude", choices=["gps", "relative"], default="gps",
                   help="image folders: EXIF GPS altitude (MSL, default) or DJI take-off-relative altitude")
    common(p)
    p.set_defaults(func=cmd_learn)

    p = sub.add_parser("localise", aliases=["localize"], help="position of each image from the map (CSV out)")
    p.add_argument("map", type=Path)
    p.add_argument("images", type=Path, nargs="+")
    p.add_argument("--csv", type=Path, help="write rows here instead of stdout")
    p.add_argument("--search", choices=list(SEARCHES), help="override the map's sub-map search")
    radius(p)
    common(p)
    p.set_defaults(func=cmd_localise)

    p = sub.add_parser("evaluate", help="localise a test flight with GPS and report the errors")
    p.add_argument("map", type=Path)
    p.add_argument("test_flight", type=Path)
    p.add_argument("--json", type=Path, help="write all metrics and per-frame results here")
    p.add_argument("--plot", type=Path, help="write a trajectory plot (PNG) here")
    p.add_argument("--search", choices=list(SEARCHES), help="override the map's sub-map search")
    p.add_argument("--altitude", choices=["gps", "relative"], default="gps")
    p.add_argument("--sequence", action="store_true",
                   help="also run the flight through the sequence filter (Kalman + sub-map prior) and compare")
    p.add_argument("--no-hints", action="store_true",
                   help="localise from the images alone: no altitude or heading from the manifest (skyloc.hint)")
    radius(p)
    common(p)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("benchmark", help="learn and evaluate every method on flight pairs: the papers' tables")
    p.add_argument("flights", type=Path, nargs="+", metavar="TRAIN TEST | FOLDER",
                   help="pairs of training and test flights, or folders holding train.csv and test.csv")
    p.add_argument("--methods", default="all",
                   help="'all' (default: the papers' methods as published and ours over every estimator), 'papers', "
                        "'skyloc', or a comma-separated list of estimators (each per-sub-map one with every search) "
                        "and estimator/search, 'papers:' before one for the papers' pipeline, e.g. "
                        "papers:svr/histogram,svr/cnn,single,orb")
    p.add_argument("--out", type=Path, default=Path("benchmark"), help="output folder (default ./benchmark)")
    p.add_argument("--config", type=Path, help="TOML base configuration for every method")
    p.add_argument("--workers", type=int, default=1, help="runs at a time in local processes (default 1)")
    p.add_argument("--ray", metavar="ADDRESS", help="run on the Ray cluster at ADDRESS (pip install 'skyloc[ray]')")
    p.add_argument("--altitude", choices=["gps", "relative"], default="gps")
    common(p)
    p.set_defaults(func=cmd_benchmark)

    p = sub.add_parser("fly", help="live: learn while GPS is good, localise on vision when it is lost")
    p.add_argument("source", type=Path, nargs="?",
                   help="manifest CSV, image folder, ROS 1/2 bag, or video with its DJI .SRT beside it")
    p.add_argument("--map", type=Path, required=True, help="map directory (created, or used and appended to)")
    p.add_argument("--out", type=Path, help="output folder for positions.csv and track.geojson (default MAP.fly)")
    p.add_argument("--mavlink", metavar="URL", help="the autopilot link, both ways: GPS_INPUT (and --extnav) out, "
                   "its GPS in (pymavlink URL: tcp:HOST:PORT, udpout:HOST:PORT, /dev/ttyUSB0[,BAUD], ...)")
    p.add_argument("--mavlink-rate", type=float, default=5.0, metavar="HZ",
                   help="fixes streamed per second (default 5: ArduPilot wants a GPS at 5 Hz)")
    p.add_argument("--gps-id", type=int, default=1, metavar="N",
                   help="the autopilot's GPS instance skyloc is: 0 GPS1, 1 GPS2 beside its receiver (default 1)")
    p.add_argument("--gps-input", choices=["on", "off"], default="on", help="send GPS_INPUT (default on)")
    p.add_argument("--extnav", choices=["none", "vision", "px4"], default="none",
                   help="external navigation: vision (ArduPilot VISION_POSITION_ESTIMATE), px4 (ODOMETRY)")
    p.add_argument("--switch-source", action="store_true",
                   help="ArduPilot 4.1+: EKF source set 2 when GPS is lost, 1 when regained")
    p.add_argument("--satellites", type=int, default=10, help="satellites_visible of a vision fix (default 10)")
    p.add_argument("--max-coast", type=float, default=10.0, metavar="S",
                   help="no fix claimed once the last vision fix is older than this (default 10)")
    p.add_argument("--max-sigma", type=float, default=20.0, metavar="M",
                   help="no fix claimed above this 1-sigma horizontal uncertainty (default 20, docs/confidence.md)")
    p.add_argument("--home-alt-msl", type=float, metavar="M", help="take-off altitude above MSL (relative sources)")
    p.add_argument("--geoid-separation", type=float, metavar="M", help="ellipsoid minus MSL height (ellipsoid sources)")
    p.add_argument("--nmea", metavar="TARGET",
                   help="NMEA GGA/RMC/GSA/VTG out: tcp:HOST:PORT, udp:HOST:PORT or DEVICE[,BAUD]")
    p.add_argument("--gps-loss", metavar="T0[:T1]", help="cut GPS from T0 to T1 s after the start (open-ended)")
    p.add_argument("--speed", choices=["realtime", "max"], default="realtime",
                   help="replay at the recorded pace (default) or as fast as possible")
    p.add_argument("--gps", metavar="mavlink:URL", help="GPS from the autopilot over MAVLink (with --camera)")
    p.add_argument("--camera", metavar="INDEX|FILE|URL", help="frames from an OpenCV camera, file or RTSP stream")
    p.add_argument("--image-topic", help="ROS bag image topic (default: the only one)")
    p.add_argument("--fix-topic", help="ROS bag NavSatFix topic (default: the only one)")
    p.add_argument("--fps", type=float, default=1.0, help="video/camera: frames kept per second (default 1)")
    p.add_argument("--max-speed", type=float, default=30.0, metavar="M/S",
                   help="the UAV's top speed: GPS jumps and vision fixes beyond it are rejected (default 30)")
    p.add_argument("--gps-timeout", type=float, default=2.0, metavar="S", help="a fix older than this is stale")
    p.add_argument("--regain-fixes", type=int, default=3, metavar="N", help="good fixes in a row to regain GPS")
    p.add_argument("--config", type=Path, help="TOML config for a new map")
    p.add_argument("--altitude", choices=["gps", "relative"], default="gps", help="image folders' altitude")
    p.add_argument("--no-hints", action="store_true",
                   help="localise from the images alone: no altitude or heading hint (docs/live.md)")
    p.add_argument("--no-held-altitude", action="store_true",
                   help="without an altitude from MAVLink, do not assume the last GPS fix's altitude is held")
    p.add_argument("--no-track-heading", action="store_true",
                   help="without a yaw from MAVLink or the source, do not take the direction of travel as heading")
    p.add_argument("--camera-mount", choices=["gimbal", "fixed"], default="gimbal",
                   help="fixed: the camera is fixed to the airframe looking down, so MAVLink ATTITUDE's roll and pitch"
                        " are its own and the query's pose is pulled to them (default gimbal: they are not)")
    radius(p)
    common(p)
    p.set_defaults(func=cmd_fly, search=None, estimator=None, submap_length=None, min_frames=None, keyframes=None,
                   submaps=None, cell=None, backbone=None, weights=None, runtime=None, refine=None)

    p = sub.add_parser("simulate", help="fly a virtual camera over a GeoTIFF orthophoto: frames + manifest")
    p.add_argument("ortho", type=Path, help="GeoTIFF in any CRS")
    p.add_argument("--out", type=Path, required=True, help="output folder (images/, flight.csv, sim.json)")
    p.add_argument("--trajectory", choices=["out-and-back", "lawnmower", "waypoints"], default="out-and-back")
    p.add_argument("--waypoints", type=Path, help="CSV lat,lon[,alt] (the path for waypoints and out-and-back)")
    p.add_argument("--offset", type=float, default=15.0, help="out-and-back: return leg offset, m (default 15)")
    p.add_argument("--line-spacing", type=float, help="lawnmower line spacing, m (default 70%% of the footprint)")
    p.add_argument("--altitude", type=float, default=80.0, help="height above ground, m (default 80)")
    p.add_argument("--speed", type=float, default=10.0, help="m/s (default 10)")
    p.add_argument("--fps", type=float, default=1.0, help="frames per second (default 1)")
    p.add_argument("--fov", type=float, default=60.0, help="horizontal field of view, degrees (default 60)")
    p.add_argument("--size", type=pixels, default=(512, 384), metavar="WxH", help="image size (default 512x384)")
    p.add_argument("--ground-alt", type=float, default=0.0, help="altitude of the flat ground, m (default 0)")
    p.add_argument("--jitter", type=float, default=1.0, help="roll/pitch/yaw jitter std, degrees (default 1)")
    p.add_argument("--gps-noise", type=floats(3), default=(0.0, 0.0, 0.0), metavar="M[,M,M]",
                   help="GPS noise std east,north,up in m (default 0)")
    p.add_argument("--brightness", type=float, default=0.0, help="added to pixel values (0-255)")
    p.add_argument("--contrast", type=float, default=1.0, help="contrast factor")
    p.add_argument("--hue", type=float, default=0.0, help="hue shift, degrees")
    p.add_argument("--brightness-std", type=float, default=0.0, help="per-frame random brightness change, std")
    p.add_argument("--hue-std", type=float, default=0.0, help="per-frame random hue change, std in degrees")
    p.add_argument("--blur", type=float, default=0.0, help="gaussian blur sigma, px")
    p.add_argument("--noise", type=float, default=0.0, help="pixel noise std (0-255)")
    p.add_argument("--seed", type=int, default=0)
    common(p)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("prior", help="a prior map from orthophotos / satellite rasters: rendered nadir views "
                       "learnt into cells, so a flight is localised from take-off")
    p.add_argument("rasters", type=Path, nargs="+", metavar="RASTER", help="GeoTIFF, VRT, ... in any CRS")
    p.add_argument("--map", type=Path, required=True, help="map directory (created, or the rasters added to it)")
    p.add_argument("--altitude", type=float, default=80.0, help="planned height above ground, m (default 80)")
    p.add_argument("--fov", type=float, default=60.0, help="the camera's horizontal field of view (default 60)")
    p.add_argument("--size", type=pixels, default=(512, 384), metavar="WxH", help="view size (default 512x384)")
    p.add_argument("--spacing", type=float, metavar="M", help="between views (default 40%% of the footprint)")
    p.add_argument("--headings", type=floats(0), metavar="DEG[,DEG..]",
                   help="views' headings at each place (default: 0 when the map learns every quarter turn, else "
                        "0,90)")
    p.add_argument("--area", type=Path, help="GeoJSON polygon(s) or CSV lat,lon of the area (default: the raster)")
    p.add_argument("--ground-alt", type=float, default=0.0, help="altitude of the flat ground, m (default 0)")
    p.add_argument("--dem", type=Path, help="DEM/DSM raster for the ground height (else flat at --ground-alt)")
    p.add_argument("--workers", type=int, default=1, help="processes rendering cells at once (default 1)")
    p.add_argument("--ray", metavar="ADDRESS", help="render cells on the Ray cluster at ADDRESS (pip install "
                   "'skyloc[ray]'; the rasters' paths must be readable there)")
    p.add_argument("--config", type=Path, help="TOML config for a new map (sub-maps are cells)")
    common(p)
    p.set_defaults(func=cmd_prior)

    p = sub.add_parser("demo", help="learn a flight out over the bundled synthetic world, fly home on vision alone")
    p.add_argument("--out", type=Path, default=Path("skyloc-demo"), help="working folder (default ./skyloc-demo)")
    p.add_argument("--quick", action="store_true", help="half the frames (for tests)")
    common(p)
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except SkylocError as exc:
        print(f"skyloc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("skyloc: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
