"""Which registrations to accept: every CNN candidate of every test frame registered by XFeat, by outcome.

    nice .venv/bin/python benchmarks/bench_acceptance.py MAP TEST.csv [--step N] [--train TRAIN.csv]

MAP is a map learnt with XFeat keypoints (`refine_method` xfeat or orb+xfeat; e.g. `bench_robustness.py
--scenarios naip-years --config xfeat --out DIR` leaves DIR/maps/naip-2012-xfeat and DIR/sim/naip-2018/back.csv,
`bench_prior.py --parts naip --method xfeat --out DIR` a prior map). TEST.csv must have the simulator's
`yaw_deg` (the heading hint). Each query is prepared as `skyloc.search.verify` prepares it (turned to the
candidate's heading, scaled by the altitude), matched mutually, and a similarity fitted by RANSAC (3 px); the
inlier counts are printed by whether its turn and scale are the predicted ones (`register._as_predicted`) and
whether it places the frame right (< 100 m) or wrong (> 300 m). `--train` (the learnt flight's manifest, with
`yaw_deg`) also prints each sub-map's fitted metres per pixel and heading against the simulator's.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import cv2
import numpy as np

from skyloc.evaluate import flight_enu
from skyloc.io.sources import read_manifest
from skyloc.localiser import Localiser
from skyloc.registration import register
from skyloc.search.prepare import Prepared


def outcomes(localiser: Localiser, test_csv: Path, step: int) -> np.ndarray:
    """(inliers, as predicted, placement error m) per registration of a test frame to one of its candidates."""
    test = read_manifest(test_csv)
    yaw = [float(r["yaw_deg"]) for r in csv.DictReader(test_csv.open(newline=""))]
    truth = flight_enu(test, localiser.manifest.anchor)
    verifier, registrar = localiser.verifier, localiser.registrar
    rows = []
    for i in range(0, len(test.frames), step):
        frame = test.frames[i]
        image = localiser.describer.load(frame.path, localiser.config.estimator.refine_image_px)
        feature = localiser.describer.describe(image).feature
        prepared = Prepared(verifier.frames, registrar.second_stage(), image,
                            registrar.detect(image, first_only=True), registrar.cascade,
                            frame.alt - localiser.manifest.anchor.alt, yaw[i])
        for c in verifier.candidates(feature):
            frames = verifier.frames[c.submap]
            reference = frames.keypoints[c.frame].second or frames.keypoints[c.frame]
            query = prepared.keypoints(c)
            pa, pb = registrar._matches(query, reference, "xfeat")
            if len(pa) < 3:
                continue
            M, inliers = cv2.estimateAffinePartial2D(pa, pb, method=cv2.RANSAC, ransacReprojThreshold=3.0)
            if M is None:
                continue
            scale = float(np.sqrt(abs(np.linalg.det(M[:, :2])))) / query.scale
            placement = register.place(register.Registration(M, int(inliers.sum())), query, reference,
                                       frames.factors[c.frame], frames.track[c.frame])
            if placement is None or not np.isfinite(query.turn_deg):
                continue
            rows.append((int(inliers.sum()), register._as_predicted(M[:, :2], scale, query.turn_deg),
                         float(np.linalg.norm(placement.en - truth[i][:2]))))
    return np.array(rows, float).reshape(-1, 3)


def factors(localiser: Localiser, train_csv: Path) -> list[str]:
    """Per sub-map: its frames' fitted metres per pixel and heading, against the simulator's yaw."""
    train = read_manifest(train_csv)
    yaw = np.array([float(r["yaw_deg"]) for r in csv.DictReader(train_csv.open(newline=""))])
    enu = flight_enu(train, localiser.manifest.anchor)
    lines = []
    for sid, frames in localiser.verifier.frames.items():
        nearest = [int(np.argmin(np.linalg.norm(enu[:, :2] - t[:2], axis=1))) for t in frames.track]
        m_px = np.abs(frames.factors)
        turn = [(frames.heading_deg(i) - yaw[j] + 180) % 360 - 180 for i, j in enumerate(nearest)]
        lines.append(f"sub-map {sid}: {len(frames.track)} frames, m/px {np.nanmin(m_px):.2f}–{np.nanmax(m_px):.2f}, "
                     f"heading − true yaw {np.nanmin(turn):+.0f}° to {np.nanmax(turn):+.0f}°")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("map", type=Path)
    parser.add_argument("test", type=Path)
    parser.add_argument("--step", type=int, default=1, help="every N-th test frame")
    parser.add_argument("--train", type=Path, help="the learnt flight's manifest: print the sub-maps' factors")
    args = parser.parse_args()
    localiser = Localiser(args.map)
    r = outcomes(localiser, args.test, args.step)
    print(f"{len(r)} registrations (XFeat, mutual, 3 px similarity RANSAC) of {args.test}")
    for label, chosen in (("as predicted", r[:, 1] == 1), ("not as predicted", r[:, 1] == 0)):
        for kind, near in (("right (< 100 m)", r[:, 2] < 100), ("wrong (> 300 m)", r[:, 2] > 300)):
            x = r[chosen & near, 0].astype(int)
            counts = " ".join(f">={t}: {np.sum(x >= t)}" for t in (10, 12, 15, 20, 50))
            print(f"{label:<17} {kind:<16} n {len(x):4d}  inliers max {x.max() if len(x) else '-':>3} "
                  f"median {int(np.median(x)) if len(x) else '-':>3}  {counts}")
    if args.train:
        print("\n".join(factors(localiser, args.train)))


if __name__ == "__main__":
    main()
