#!/usr/bin/env python
"""Is a query rendered at a known pose located where it was rendered? The simulator ↔ camera model check.

Per pair: a training frame A and a query B rendered over an orthophoto at known poses (nadir, B a few metres
off and turned from A; the query's level prior a gimbal's). B is registered on A as the pipeline does (ORB,
CLAHE, the similarity's inliers), A's inlier pixels cast to the ground with A's *true* pose, B located by
`camera.locate`. Prints B's mean error in its own axes (right, forward; metres and image pixels) over pairs flown
the same way (turn 0 ± 20°) and the other way (180 ± 20°), and the same with exact correspondences (ground points
projected by the simulator's `ground_to_image`: the geometry conventions alone). An offset fixed in the image
cancels the same way and doubles the other way. `--opencv-orb`: ORB keypoints where OpenCV puts them (p·1.2^L),
not at their pixel's centre (`skyloc.registration.features.orb_centres`).

    benchmarks/sim_bias.py [--world world|callas] [--pairs N] [--opencv-orb]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import pymap3d
from rasterio.warp import transform as warp_transform

from skyloc.registration import camera
from skyloc.registration.register import Registrar
from skyloc.sim.render import WGS84, Camera, Pose, ground_to_image, load_ortho, render_frame
from skyloc.sim.world import ensure_world

DATA = Path(os.environ.get("SKYLOC_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
# where to fly: a raster fraction on the ground the robustness flights cross (bench_robustness.WORLDS' paths)
PLACES = {"world": (0.5, 0.5, 80.0), "callas": (0.30, 0.33, 60.0)}
REGISTRAR = Registrar(orb_centres=True)  # `--opencv-orb`: OpenCV's positions (the default `refine_orb_centres`)


def locate(ortho, cam: Camera, pa: Pose, pb: Pose, exact: bool) -> np.ndarray | None:
    """B's located centre less its true one, east/north metres about A's nadir point; None if B does not register."""
    size = (cam.width, cam.height)
    focal = cam.focal_px / cam.width
    poses = camera.Poses(np.radians([[pa.roll_deg, pa.pitch_deg, pa.yaw_deg]]), np.array([[0.0, 0.0, pa.height_m]]),
                         np.array([focal]), 0.0)
    if exact:
        xy = np.random.default_rng(0).uniform([0, 0], [cam.width - 1, cam.height - 1], (300, 2))
        ground = poses.ground(0, xy, size)
        lat, lon, _ = pymap3d.enu2geodetic(ground[:, 0], ground[:, 1], 0.0, pa.lat, pa.lon, 0.0)
        query_xy = ground_to_image(pb, cam, lat, lon)
    else:
        registrar = REGISTRAR
        a = registrar.detect(render_frame(ortho, pa, cam)[0])
        b = registrar.detect(render_frame(ortho, pb, cam)[0])
        r = registrar.register(b, a)
        if r is None:
            return None
        ground, query_xy = poses.ground(0, r.train_xy, size), r.query_xy
    q = camera.locate(query_xy, ground, camera.matrix(focal, size), tilt_rms=0.0)  # a gimbal's level prior
    if q is None:
        return None
    e, n, _ = pymap3d.geodetic2enu(pb.lat, pb.lon, 0.0, pa.lat, pa.lon, 0.0)
    return q.centre[:2] - [e, n]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world", choices=sorted(PLACES), default="world")
    parser.add_argument("--pairs", type=int, default=24, help="pairs per direction (same way, other way)")
    parser.add_argument("--opencv-orb", action="store_true", help="ORB keypoints at OpenCV's p·1.2^L")
    args = parser.parse_args()
    global REGISTRAR
    REGISTRAR = Registrar(orb_centres=not args.opencv_orb)
    ortho = load_ortho(ensure_world() if args.world == "world" else DATA / "ortho" / "callas.tif")
    fx, fy, height = PLACES[args.world]
    h, w = ortho.valid.shape
    x, y, _ = ortho.px_to_crs @ [fx * (w - 1), fy * (h - 1), 1.0]
    lon0, lat0 = (float(v[0]) for v in warp_transform(ortho.crs, WGS84, [x], [y]))
    cam = Camera()
    gsd = height / cam.focal_px
    rng = np.random.default_rng(1)
    for exact in (True, False):
        for way, turn0 in (("same way", 0.0), ("other way", 180.0)):
            errors = []
            for _ in range(args.pairs):
                yaw, turn = rng.uniform(0, 360), turn0 + rng.uniform(-20, 20)
                e, n = rng.uniform(-8, 8, 2)
                lat, lon, _ = pymap3d.enu2geodetic(e, n, 0.0, lat0, lon0, 0.0)
                pa = Pose(lat0, lon0, height, yaw_deg=yaw)
                pb = Pose(float(lat), float(lon), height, yaw_deg=yaw + turn)
                d = locate(ortho, cam, pa, pb, exact)
                if d is not None:
                    c, s = np.cos(np.radians(pb.yaw_deg)), np.sin(np.radians(pb.yaw_deg))
                    errors.append([d[0] * c - d[1] * s, d[0] * s + d[1] * c])  # (right, forward) of B
            m = np.mean(errors, axis=0) if errors else np.full(2, np.nan)
            rms = np.sqrt(np.mean(np.sum((np.asarray(errors) - m) ** 2, axis=1))) if errors else np.nan
            print(f"{args.world:<7}{'exact' if exact else 'ORB':<6}{way:<10} {len(errors):>3} pairs: mean error right "
                  f"{m[0]:+.3f} m forward {m[1]:+.3f} m ({m[0] / gsd:+.2f}, {m[1] / gsd:+.2f} px), scatter {rms:.3f} m")


if __name__ == "__main__":
    main()
