"""The `skyloc` command: thin argument parsing over the typed functions of the modules.

`build_parser` defines every sub-command and option; each sub-command's work is a `cmd_*` function of
`skyloc.commands`. `main` runs one and turns a `SkylocError` into one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from skyloc import __version__
from skyloc.commands import (cmd_benchmark, cmd_demo, cmd_evaluate, cmd_fly, cmd_learn, cmd_localise, cmd_prior,
                             cmd_simulate)
from skyloc.errors import SkylocError
from skyloc.estimators import ESTIMATORS
from skyloc.search import SEARCHES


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
