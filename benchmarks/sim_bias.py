#!/usr/bin/env python
"""Does a query rendered at a known pose get located where it was rendered? The simulator ↔ camera model check.

Renders a training frame A and a query B over an orthophoto at known poses (no jitter), registers B on A as the
pipeline does (ORB, CLAHE, the similarity's inliers), casts A's inlier pixels to the ground with A's *true* pose
and locates B by `camera.locate`; prints B's error in its own image axes (right, forward: metres and pixels),
for several turns of B against A. A second line per world does the same with exact correspondences (ground points
projected by the simulator's own `ground_to_image`): geometry conventions alone, no image.

    benchmarks/sim_bias.py [--world world|callas] [--height M]
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

import numpy as np
import pymap3d

from skyloc.registration import camera
from skyloc.registration.register import Registrar
from skyloc.sim.render import Camera, Pose, ground_to_image, load_ortho, render_frame
from skyloc.sim.world import ensure_world



DATA = Path(os.environ.get("SKYLOC_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def body_axes(yaw_deg: float) -> np.ndarray:
    """Rows: the image's right and forward (up) directions in ENU for a nadir camera at this yaw."""
    y = math.radians(yaw_deg)
    return np.array([[math.cos(y), -math.sin(y)], [math.sin(y), math.cos(y)]])


def run(ortho, cam: Camera, height: float, turn: float, shift=(3.0, 2.0), exact: bool = False, n: int = 1000):
    lat0, lon0 = ortho.centre
    pa = Pose(lat0, lon0, height, yaw_deg=30.0)
    lat1, lon1, _ = pymap3d.enu2geodetic(shift[0], shift[1], 0.0, lat0, lon0, 0.0)
    pb = Pose(float(lat1), float(lon1), height, yaw_deg=30.0 + turn)
    K = camera.matrix(cam.focal_px / cam.width, (cam.width, cam.height))
    size = (cam.width, cam.height)
    poses = camera.Poses(np.radians([[0.0, 0.0, pa.yaw_deg]]), np.array([[0.0, 0.0, height]]),
                         np.array([cam.focal_px / cam.width]), 0.0)
    if exact:
        rng = np.random.default_rng(0)
        xy = rng.uniform([0, 0], [cam.width - 1, cam.height - 1], (300, 2))
        ground = poses.ground(0, xy, size)
        la, lo, _ = pymap3d.enu2geodetic(ground[:, 0], ground[:, 1], 0.0, lat0, lon0, 0.0)
        qxy = ground_to_image(pb, cam, la, lo)
    else:
        reg = Registrar(n_features=n)
        a = reg.detect(render_frame(ortho, pa, cam)[0])
        b = reg.detect(render_frame(ortho, pb, cam)[0])
        r = reg.register(b, a)
        if r is None:
            return None
        ground, qxy = poses.ground(0, r.train_xy, size), r.query_xy
    q = camera.locate(qxy, ground, K)
    err = q.centre[:2] - np.array(shift)
    rf = body_axes(pb.yaw_deg).T @ err  # (right, forward) in metres
    return rf, rf / (height / cam.focal_px), q.inliers


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world", choices=["world", "callas"], default="world")
    p.add_argument("--height", type=float, default=None)
    args = p.parse_args()
    ortho = load_ortho(ensure_world() if args.world == "world" else DATA / "ortho" / "callas.tif")
    height = args.height or (80.0 if args.world == "world" else 60.0)
    cam = Camera()
    for exact in (True, False):
        for turn in (0.0, 90.0, 180.0, 270.0):
            out = run(ortho, cam, height, turn, exact=exact)
            if out is None:
                print(f"{args.world} turn {turn:5.0f}: no registration")
                continue
            rf, px, inl = out
            print(f"{args.world} {'exact' if exact else 'ORB  '} turn {turn:5.0f}: error right {rf[0]:+.3f} m "
                  f"forward {rf[1]:+.3f} m  ({px[0]:+.2f}, {px[1]:+.2f}) px, {inl} inliers")


if __name__ == "__main__":
    main()
