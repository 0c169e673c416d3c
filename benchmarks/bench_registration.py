"""Registration methods (ORB, XFeat, the ORB+XFeat cascade) on real flights and stressed copies of their frames.

    .venv/bin/python benchmarks/bench_registration.py [--flights seneca,m2ea,m3t,brighton] [--methods orb,xfeat,orb+xfeat]
                     [--stressors none,higher,lower,yaw,thermal] [--naip 20]

For each flight and method: learn train.csv (defaults, but `refine_method`; cached under $TMPDIR/skyloc-bench-reg),
then localise every test.csv frame, as is and stressed, with and without the hint (`skyloc.hint.Hint`):
- higher: the frame shrunk by 1.5 into a black border of the same size (the same camera 50 % higher; the ground
  outside the real frame is missing), hint altitude = ground + 1.5 × height;
- lower: the centre 1/1.43 of the frame enlarged to full size (30 % lower), hint = ground + 0.7 × height;
- yaw: turned by a seeded uniform angle (corners cut). The hint's heading (plus that angle): DJI's
  FlightYawDegree where the frames have it (thermal, Brighton), else the nearest training frame's heading from
  its fitted factor (Seneca: its test frames lie between training frames on the same line, flown the same way);
- thermal: grey, contrast inverted (white-hot of a colour flight).
The ground and heights are the map's fitted camera poses. Prints per (flight, stressor, method, hint): registered
share, horizontal error median / p90 / max (m), ms per frame (median); the trivial answers (the track centre,
the nearest training frame to the truth) for scale. `--naip N`: N crops (300 px at 5 m/px = 1.5 km) of NAIP 2012
registered to the same place in 2018, shifted by up to 60 px: share registered to within 5 px by each method, and by
"orb-upright" (the 2012 crop's ORB keypoints described upright, the 2018 crop's steered by the known turn, 0°: what
`estimator.refine_upright` does for a query with a heading). The imagery is read as the simulator renders it (the
GeoTIFF's red, green and blue bands); OpenCV's own reader takes NAIP's fourth band, near infrared, for alpha and
multiplies the colours by it (`--naip-opencv`: as this benchmark read it before, which gave ORB 17 of 20).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from skyloc.config import Config
from skyloc.flight import flight_enu
from skyloc.heading import true_headings
from skyloc.hint import Hint
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser
from skyloc.registration import register
from skyloc.sim.render import load_ortho

DATA = Path(os.environ.get("SKYLOC_DATA") or Path(__file__).resolve().parents[2] / "shared/data")  # ../shared/data
FLIGHTS = {"seneca": "seneca", "brighton": "brighton", "m2ea": "thermal/m2ea", "m3t": "thermal/m3t"}


def stress(image: np.ndarray, kind: str, angle: float) -> np.ndarray:
    h, w = image.shape[:2]
    if kind == "higher":
        small = cv2.resize(image, (round(w / 1.5), round(h / 1.5)), interpolation=cv2.INTER_AREA)
        out = np.zeros_like(image)
        y, x = (h - small.shape[0]) // 2, (w - small.shape[1]) // 2
        out[y:y + small.shape[0], x:x + small.shape[1]] = small
        return out
    if kind == "lower":
        ch, cw = round(h * 0.7), round(w * 0.7)
        y, x = (h - ch) // 2, (w - cw) // 2
        return cv2.resize(image[y:y + ch, x:x + cw], (w, h), interpolation=cv2.INTER_LINEAR)
    if kind == "yaw":
        return cv2.warpAffine(image, cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), angle, 1.0), (w, h))
    if kind == "thermal":
        grey = 255 - cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        return np.repeat(grey[:, :, None], 3, axis=2)
    return image


def learnt_map(flight: str, method: str, root: Path) -> Path:
    map_dir = root / f"{flight}-{method.replace('+', '_')}"
    if not (map_dir / "manifest.json").is_file():
        config = Config()
        config.estimator.refine_method = method
        learn(read_manifest(DATA / FLIGHTS[flight] / "train.csv"), map_dir, config, progress=False)
    return map_dir


def run_flight(flight: str, methods: list[str], stressors: list[str], root: Path) -> None:
    test = read_manifest(DATA / FLIGHTS[flight] / "test.csv")
    rng = np.random.default_rng(0)
    angles = rng.uniform(0, 360, len(test.frames))
    compass = true_headings(test).get("FlightYawDegree")  # the nose: on the M2EA the map's headings agree with it
    for method in methods:
        loc = Localiser(learnt_map(flight, method, root))
        truth = flight_enu(test, loc.manifest.anchor)
        train = np.concatenate([s.positions for s in loc.submaps])
        grounds = [s for s in loc.verifier.frames.values() if s.poses is not None]
        ground = float(np.median([f.poses.ground_z for f in grounds])) if grounds else float("nan")
        headings = np.concatenate([[f.heading_deg(i) for i in range(len(f.track))] for f in loc.verifier.frames.values()])
        tracks = np.concatenate([f.track for f in loc.verifier.frames.values()])
        trivial = {"centre": np.linalg.norm(truth[:, :2] - train[:, :2].mean(0), axis=1),
                   "nearest train": np.array([np.linalg.norm(train[:, :2] - t[:2], axis=1).min() for t in truth])}
        if method == methods[0]:
            print(f"{flight}: {len(test.frames)} test frames; trivial medians "
                  + ", ".join(f"{k} {np.median(v):.1f} m" for k, v in trivial.items()))
        images = [loc.describer.load(f.path, loc.config.estimator.refine_image_px) for f in test.frames]
        for kind in stressors:
            for hinted in (False, True):
                errors, registered, ms = [], [], []
                for i, (image, t) in enumerate(zip(images, truth)):
                    factor = {"higher": 1.5, "lower": 0.7}.get(kind, 1.0)
                    alt = loc.manifest.anchor.alt + ground + factor * (t[2] - ground)
                    near = int(np.argmin(np.linalg.norm(tracks[:, :2] - t[:2], axis=1)))
                    known = compass[i] if compass is not None and np.isfinite(compass[i]) else headings[near]
                    heading = (known + (angles[i] if kind == "yaw" else 0.0)) % 360
                    hint = Hint(alt, heading) if hinted else None
                    start = time.perf_counter()
                    est = loc.localise(stress(image, kind, angles[i]), hint=hint)
                    ms.append((time.perf_counter() - start) * 1e3)
                    errors.append(float(np.linalg.norm(est.enu[:2] - t[:2])))
                    registered.append(est.refined)
                e = np.array(errors)
                print(f"  {kind:8s} {method:10s} hint {'yes' if hinted else 'no ':3s} registered {np.mean(registered):4.0%}"
                      f"  median {np.median(e):6.1f}  p90 {np.percentile(e, 90):6.1f}  max {e.max():7.1f} m"
                      f"  {np.median(ms):6.0f} ms/frame", flush=True)


def naip(n: int, methods: list[str], opencv: bool = False) -> None:
    def read(year: str) -> np.ndarray:
        path = next((DATA / "naip").glob(f"*_{year}*.tif"))
        if opencv:  # BGRA, premultiplied by the near-infrared band
            return np.ascontiguousarray(cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[:, :, [2, 1, 0]])
        return np.ascontiguousarray(load_ortho(path).image[:, :, :3])

    old, new = read("2012"), read("2018")
    rng = np.random.default_rng(1)
    size = 300
    methods = methods + ["orb-upright"] if "orb" in methods else methods
    hits = {m: 0 for m in methods}
    for _ in range(n):
        y, x = rng.integers(60, old.shape[0] - size - 60), rng.integers(60, old.shape[1] - size - 60)
        dy, dx = rng.integers(-60, 61, 2)
        a, b = old[y:y + size, x:x + size], new[y + dy:y + dy + size, x + dx:x + dx + size]
        for m in methods:
            if m == "orb-upright":
                r = register.Registrar("orb")
                reg = r.register(register.Registrar(upright=True).detect(a).upright, r.detect(b, steer=0.0))
            else:
                r = register.Registrar(m)
                reg = r.register(r.detect(a), r.detect(b))
            if reg is not None:  # a's pixel p is b's p − (dx, dy)
                centre = np.array([size / 2, size / 2])
                hits[m] += bool(np.linalg.norm(reg.M[:, :2] @ centre + reg.M[:, 2] - (centre - [dx, dy])) < 5)
    print(f"NAIP 2012 → 2018, {n} crops of {size} px (1.5 km): " + ", ".join(f"{m} {hits[m]}/{n}" for m in methods))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--flights", default="seneca,m2ea,m3t")
    p.add_argument("--methods", default="orb,xfeat,orb+xfeat")
    p.add_argument("--stressors", default="none,higher,lower,yaw,thermal")
    p.add_argument("--naip", type=int, default=20)
    p.add_argument("--naip-opencv", action="store_true", help="read NAIP by OpenCV (colour × near infrared)")
    p.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "skyloc-bench-reg")
    args = p.parse_args()
    methods = args.methods.split(",")
    if args.naip:
        naip(args.naip, methods, args.naip_opencv)
    for flight in filter(None, args.flights.split(",")):
        run_flight(flight, methods, args.stressors.split(","), args.cache)


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
