"""Fly a virtual nadir camera over a geo-referenced orthophoto: frames plus a manifest with the true pose.

Why: skyloc learns places from GPS-tagged frames; a simulator gives flights of any length, altitude and
return offset over real orthophotos (or the generated world), with exact ground truth.

Model and conventions
- Ground: a flat plane at altitude `ground_alt` (same datum as the manifest's `alt`), textured by the ortho.
- Geometry is in true ground metres for any CRS (see `skyloc.sim.render`).
- Camera: pinhole, `fov_deg` horizontal, principal point at the image centre, no distortion; mounted on the
  body looking straight down, image "up" = the body's nose. Attitude roll/pitch/yaw is the body's, aerospace
  ZYX convention in North-East-Down: yaw is the compass azimuth of the nose (clockwise from true north),
  pitch > 0 is nose up, roll > 0 is right wing down. `heading_deg` is the direction of travel; `yaw_deg` is
  heading plus the yaw jitter.
- Each frame is rendered by one homography of the ortho (`skyloc.sim.render.render_frame`).
- A frame is dropped when more than `max_invalid_fraction` of its pixels fall outside the ortho's valid area
  (nodata, alpha = 0 or off the raster), or when its view reaches the horizon.

Output (in `out/`): images/000000.jpg …, flight.csv (`file,lat,lon,alt,time` + `true_lat,true_lon,true_alt,
roll_deg,pitch_deg,yaw_deg,heading_deg,fov_deg`, and `leg` for out-and-back, whose legs also go to out.csv and
back.csv), sim.json (config, counts, ortho). The manifest is written last, atomically.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from skyloc import __version__
from skyloc.errors import SkylocError
from skyloc.flight import Anchor
from skyloc.sim import trajectory
from skyloc.sim.render import (
    Camera,
    Ortho,
    Pose,
    load_ortho,
    photometric,
    render_frame,
    sees_only_ground,
)

TRAJECTORIES = ("out-and-back", "lawnmower", "waypoints")
YAW_MODES = ("heading", "uniform")
COLUMNS = ["file", "lat", "lon", "alt", "time", "true_lat", "true_lon", "true_alt",
           "roll_deg", "pitch_deg", "yaw_deg", "heading_deg", "fov_deg"]


@dataclass
class SimConfig:
    """Every option of a simulated flight; the defaults make a 512×384, 60° nadir flight at 80 m, 10 m/s, 1 Hz."""

    trajectory: str = "out-and-back"  # "out-and-back", "lawnmower" or "waypoints" (fly the waypoints once)
    waypoints: Path | None = None  # CSV with columns lat,lon[,alt] (WGS-84 degrees; alt in metres, same datum as
    # the output alt, i.e. ground_alt + height above ground); None: out-and-back plans a gentle S across the valid area
    region: tuple[float, float, float, float] | None = None  # lawnmower area (lon_min, lat_min, lon_max, lat_max);
    # None: the valid area shrunk so footprints stay inside
    line_spacing_m: float | None = None  # lawnmower line spacing; None: 70 % of the footprint width
    lateral_offset_m: float = 15.0  # out-and-back: the back leg is this far to the right of the out leg
    return_height_factor: float = 1.0  # out-and-back: the back leg flies this many times higher (an RTH altitude: 1.5)
    altitude_m: float = 80.0  # camera height above the ground plane
    ground_alt: float = 0.0  # altitude of the ground plane; alt = ground_alt + altitude_m
    speed_mps: float = 10.0
    frame_rate_hz: float = 1.0
    fov_deg: float = 60.0  # horizontal field of view
    image_size: tuple[int, int] = (512, 384)  # width, height in pixels
    attitude_jitter_deg: float = 1.0  # std of per-frame gaussian roll, pitch and yaw-about-heading (a gimbal-less
    # multirotor in calm air; 0 gives exact nadir frames)
    yaw_mode: str = "heading"  # "heading": the nose along the direction of travel (plus jitter); "uniform": any yaw,
    # drawn uniformly per frame (a multirotor that does not turn its nose)
    gps_noise_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # std of the GPS error (east, north, up), per frame
    brightness: float = 0.0  # added to every pixel (0-255 scale)
    contrast: float = 1.0  # pixel values scaled about the frame's mean
    hue_shift_deg: float = 0.0  # hue rotation
    blur_sigma_px: float = 0.0  # gaussian blur (defocus, motion)
    noise_std: float = 0.0  # gaussian pixel noise (0-255 scale)
    gain: float = 1.0  # pixel values multiplied by this (exposure: dusk 0.5), then
    gamma: float = 1.0  # raised to this power on a 0-1 scale (dusk 1.4: darker shadows), before blur and noise
    grey: bool = False  # one grey channel (repeated three times): a thermal camera's look
    invert: bool = False  # contrast inverted (255 - v), with `grey` a thermal-like rendering (warm ground bright)
    brightness_std: float = 0.0  # per-frame random variation of brightness,
    contrast_std: float = 0.0  # of contrast (a factor exp(N(0, std))),
    hue_std_deg: float = 0.0  # and of the hue shift
    max_invalid_fraction: float = 0.0  # share of invalid pixels a frame may show (filled black) before it is dropped
    jpeg_quality: int = 90
    start_time: float = 1_700_000_000.0  # POSIX time of the first frame
    seed: int = 0  # numpy default_rng seed: the same config and seed give byte-identical output


@dataclass
class SimReport:
    """What a simulation wrote."""

    out: Path
    csv: Path  # flight.csv
    leg_csvs: dict[str, Path]  # {"out": out.csv, "back": back.csv} for out-and-back, else empty
    n_written: int
    n_dropped: int
    path_length_m: float  # planned flight path, all legs
    gsd_m: float  # ground sample distance of a nadir frame, metres per pixel
    seconds: float


def _plan(ortho: Ortho, config: SimConfig, camera: Camera, anchor: Anchor) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Legs as (name, ENU polyline (N, 2), heights above ground (N,))."""
    h = config.altitude_m * (max(config.return_height_factor, 1.0) if config.trajectory == "out-and-back" else 1.0)
    half_diag = h * math.tan(math.radians(config.fov_deg) / 2) * math.hypot(1, camera.height / camera.width)
    margin = half_diag + h * math.tan(math.radians(min(3 * config.attitude_jitter_deg, 30))) + 2.0
    if config.trajectory == "lawnmower":
        region = None
        if config.region is not None:
            lon0, lat0, lon1, lat1 = config.region
            corners = anchor.to_enu([lat0, lat0, lat1, lat1], [lon0, lon1, lon0, lon1], config.ground_alt)
            region = np.concatenate([corners[:, :2].min(axis=0), corners[:, :2].max(axis=0)])
        spacing = config.line_spacing_m or 0.7 * 2 * h * math.tan(math.radians(config.fov_deg) / 2)
        line = trajectory.lawnmower(trajectory.grid(ortho, margin), region, spacing)
        return [("survey", line, np.full(len(line), h))]
    if config.waypoints is not None:
        latlon, heights = trajectory.read_waypoints(config.waypoints, config.ground_alt)
        line = anchor.to_enu(latlon[:, 0], latlon[:, 1], config.ground_alt)[:, :2]
        heights = heights if heights is not None else np.full(len(line), config.altitude_m)
    else:
        line = trajectory.gentle_s(trajectory.grid(ortho, margin + abs(config.lateral_offset_m)))
        heights = np.full(len(line), config.altitude_m)
    if config.trajectory == "waypoints":
        return [("out", line, heights)]
    back, back_heights = trajectory.offset_reversed(line, heights, config.lateral_offset_m)
    return [("out", line, heights), ("back", back, back_heights * config.return_height_factor)]


def _check_config(c: SimConfig) -> None:
    def bad(name, why):
        raise SkylocError(f"simulation config: {name} {why}, got {getattr(c, name)!r}")

    if c.trajectory not in TRAJECTORIES:
        bad("trajectory", f"must be one of {', '.join(TRAJECTORIES)}")
    if c.trajectory == "waypoints" and c.waypoints is None:
        bad("waypoints", "must name a CSV file for the waypoints trajectory")
    if c.yaw_mode not in YAW_MODES:
        bad("yaw_mode", f"must be one of {', '.join(YAW_MODES)}")
    for name in ("altitude_m", "speed_mps", "frame_rate_hz", "contrast", "return_height_factor", "gain", "gamma"):
        if not getattr(c, name) > 0:
            bad(name, "must be > 0")
    for name in ("attitude_jitter_deg", "blur_sigma_px", "noise_std", "brightness_std", "contrast_std", "hue_std_deg"):
        if not getattr(c, name) >= 0:
            bad(name, "must be >= 0")
    if not 1 <= c.fov_deg <= 150:
        bad("fov_deg", "must be in [1, 150]")
    if len(c.image_size) != 2 or min(c.image_size) < 8:
        bad("image_size", "must be (width, height), each >= 8")
    if len(c.gps_noise_m) != 3 or min(c.gps_noise_m) < 0:
        bad("gps_noise_m", "must be three stds >= 0 (east, north, up)")
    if c.line_spacing_m is not None and not c.line_spacing_m > 0:
        bad("line_spacing_m", "must be > 0")
    if c.region is not None and (len(c.region) != 4 or c.region[0] >= c.region[2] or c.region[1] >= c.region[3]):
        bad("region", "must be (lon_min, lat_min, lon_max, lat_max)")
    if not 0 <= c.max_invalid_fraction < 1:
        bad("max_invalid_fraction", "must be in [0, 1)")
    if not 1 <= c.jpeg_quality <= 100:
        bad("jpeg_quality", "must be in [1, 100]")


def _write_atomic(path: Path, text: str) -> None:
    """Write a file under a temporary name and rename it: readers see the old file or the whole new one."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text, newline="")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _csv_text(rows: list[dict], columns: list[str]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def split_legs(csv_path: Path) -> tuple[Path, Path]:
    """Write out.csv and back.csv beside an out-and-back flight.csv (same format, rows of one leg each)."""
    csv_path = Path(csv_path)
    with csv_path.open(newline="") as f:
        reader = csv.DictReader(f)
        rows, columns = list(reader), list(reader.fieldnames or [])
    if "leg" not in columns:
        raise SkylocError(f"{csv_path}: no leg column (not an out-and-back flight)")
    paths = []
    for leg in ("out", "back"):
        path = csv_path.with_name(f"{leg}.csv")
        _write_atomic(path, _csv_text([r for r in rows if r["leg"] == leg], columns))
        paths.append(path)
    return paths[0], paths[1]


def _clear_outputs(out: Path) -> None:
    """Remove what an earlier simulation left in `out` (its manifest first), so nothing stale survives."""
    for name in ("flight.csv", "out.csv", "back.csv", "sim.json"):
        (out / name).unlink(missing_ok=True)
    for p in (out / "images").glob("*.jpg"):
        if re.fullmatch(r"\d{6}\.jpg", p.name):
            p.unlink()


def simulate(ortho: Path, out: Path, config: SimConfig, progress: bool = True) -> SimReport:
    """Fly `config` over the orthophoto `ortho`, writing frames and the manifest to `out`."""
    started = time.perf_counter()
    _check_config(config)
    ortho, out = Path(ortho), Path(out)
    scene = load_ortho(ortho)
    camera = Camera(config.image_size[0], config.image_size[1], config.fov_deg)
    anchor = Anchor(scene.centre[0], scene.centre[1], config.ground_alt)
    step = config.speed_mps / config.frame_rate_hz

    frames, t, path_length = [], config.start_time, 0.0
    for leg, line, heights in _plan(scene, config, camera, anchor):
        if frames:  # transit to the next leg's start
            t += max(float(np.linalg.norm(line[0] - frames[-1][1])), step) / config.speed_mps
        en, hs, headings, length = trajectory.sample(line, heights, step)
        for i in range(len(en)):
            frames.append((leg, en[i], hs[i], headings[i], t + i / config.frame_rate_hz))
        t = frames[-1][4]
        path_length += length

    n = len(frames)
    rng = np.random.default_rng(config.seed)
    attitude = rng.normal(0.0, 1.0, (n, 3)) * config.attitude_jitter_deg
    gps = rng.normal(0.0, 1.0, (n, 3)) * np.asarray(config.gps_noise_m, float)
    light = rng.normal(0.0, 1.0, (n, 3)) * [config.brightness_std, config.contrast_std, config.hue_std_deg]
    pixel_seeds = rng.integers(0, 2**63 - 1, n)
    if config.yaw_mode == "uniform":  # drawn after the other draws: the "heading" mode's flights stay byte-identical
        attitude[:, 2] = rng.uniform(0.0, 360.0, n)
    en = np.array([f[1] for f in frames])
    hs = np.array([f[2] for f in frames])
    zero = np.zeros(n)
    true = anchor.to_geodetic(np.stack([en[:, 0], en[:, 1], zero], -1))
    noisy = anchor.to_geodetic(np.stack([en[:, 0] + gps[:, 0], en[:, 1] + gps[:, 1], zero], -1))

    (out / "images").mkdir(parents=True, exist_ok=True)
    _clear_outputs(out)
    rows, dropped = [], {"outside": 0, "horizon": 0}
    encode = [cv2.IMWRITE_JPEG_QUALITY, int(config.jpeg_quality)]
    for i in tqdm(range(n), desc="simulate", unit="frame", disable=not progress):
        leg, _, _, heading, t = frames[i]
        roll, pitch, yaw_jitter = attitude[i]
        pose = Pose(true[i, 0], true[i, 1], hs[i], roll, pitch, float(np.mod(heading + yaw_jitter, 360.0)))
        if not sees_only_ground(pose, camera):
            dropped["horizon"] += 1
            continue
        image, valid = render_frame(scene, pose, camera)
        if 1.0 - valid.mean() > config.max_invalid_fraction:
            dropped["outside"] += 1
            continue
        image[~valid] = 0
        image = photometric(image, config.brightness + light[i, 0], config.contrast * math.exp(light[i, 1]),
                            config.hue_shift_deg + light[i, 2], config.blur_sigma_px, config.noise_std,
                            np.random.default_rng(pixel_seeds[i]), config.gain, config.gamma)
        image = _palette(image, config.grey, config.invert)
        name = f"images/{len(rows):06d}.jpg"
        _, jpeg = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), encode)
        (out / name).write_bytes(jpeg.tobytes())
        row = {"file": name, "lat": f"{noisy[i, 0]:.9f}", "lon": f"{noisy[i, 1]:.9f}",
               "alt": f"{config.ground_alt + hs[i] + gps[i, 2]:.3f}", "time": f"{t:.3f}",
               "true_lat": f"{true[i, 0]:.9f}", "true_lon": f"{true[i, 1]:.9f}",
               "true_alt": f"{config.ground_alt + hs[i]:.3f}", "roll_deg": f"{roll:.4f}",
               "pitch_deg": f"{pitch:.4f}", "yaw_deg": f"{pose.yaw_deg:.4f}", "heading_deg": f"{heading:.4f}",
               "fov_deg": f"{config.fov_deg:g}"}
        if config.trajectory == "out-and-back":
            row["leg"] = leg
        rows.append(row)
    n_dropped = n - len(rows)
    if not rows:
        raise SkylocError(f"{ortho}: all {n} planned frames left the valid area of the orthophoto")

    columns = COLUMNS + (["leg"] if config.trajectory == "out-and-back" else [])
    gsd = config.altitude_m / camera.focal_px
    meta = {"skyloc_version": __version__, "ortho": str(ortho.resolve()), "ortho_crs": scene.crs.to_string(),
            "ortho_gsd_m": scene.gsd_m, "config": _jsonable(asdict(config)), "seed": config.seed,
            "n_planned": n, "n_written": len(rows), "n_dropped": n_dropped, "dropped": dropped,
            "path_length_m": path_length, "gsd_m": gsd,
            "anchor": {"lat": anchor.lat, "lon": anchor.lon, "alt": anchor.alt}}
    _write_atomic(out / "sim.json", json.dumps(meta, indent=2) + "\n")
    leg_csvs = {}
    if config.trajectory == "out-and-back":
        for leg in ("out", "back"):
            leg_csvs[leg] = out / f"{leg}.csv"
            _write_atomic(leg_csvs[leg], _csv_text([r for r in rows if r["leg"] == leg], columns))
    _write_atomic(out / "flight.csv", _csv_text(rows, columns))
    return SimReport(out, out / "flight.csv", leg_csvs, len(rows), n_dropped, path_length, gsd,
                     time.perf_counter() - started)


def _palette(image: np.ndarray, grey: bool, invert: bool) -> np.ndarray:
    """Grey (three equal channels) and/or inverted: a thermal-like look."""
    if grey:
        image = np.repeat(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)[:, :, None], 3, axis=2)
    return 255 - image if invert else image


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value
