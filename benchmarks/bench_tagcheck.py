"""Can a frame's wrong GPS tag be told from the map's earlier passes? The statistic a tag check would use, per flight.

    python benchmarks/bench_tagcheck.py [--flights seneca-split,brighton-split,thermal-m2ea,...] [--k 2]

Each flight's train.csv is learnt with the defaults. As each sub-map closes, every frame of it is registered to the
earlier sub-maps' frames within half a footprint of its tag (the 8 nearest). The earlier frame's tag and fitted
factor (pixels → metres) place the new frame; the **residual** is that placement less the frame's own tag. Only
registrations with at least 2 × `register.MIN_INLIERS` inliers count, split by the two frames' flight directions
(`camera.track_azimuth`, straight runs): *same* (within 45°: a camera–GPS lag cancels) and *opposite* (over
135°: the lag counts twice). A right tag's residual is the two tags' noise plus the earlier factor's error; a
wrong tag adds its error. The table gives each flight's residual percentiles, and the frames a check would flag:
every one of two or more same-direction residuals over `k` × the median of the residuals seen before it in the
flight (as frames arrive; nothing retrained). Flights: `<name>-split` (../shared/data/<name>/train.csv) or a
`bench_robustness.py` scenario (its learnt part).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import bench_robustness as robustness  # noqa: E402

from skyloc import learner, mapstore  # noqa: E402
from skyloc.config import Config  # noqa: E402
from skyloc.flight import Flight  # noqa: E402
from skyloc.io.sources import read_manifest  # noqa: E402
from skyloc.registration import camera, register  # noqa: E402

FLIGHTS = "seneca-split,brighton-split,thermal-m2ea,thermal-m3t,seneca-lines,brighton-line2,callas:base,callas:gps-noise-3m"
NEAREST = 8
SAME_DEG, OPPOSITE_DEG = 45.0, 135.0


class Checking(learner.Learner):
    """A learner that, at each sub-map close, measures its frames' tag residuals against earlier sub-maps."""

    def __init__(self, *args, k: float, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.k = k
        self.seen: list[tuple[str, np.ndarray, register.Keypoints, complex, float]] = []  # name, enu, kp, factor, course
        self.same: list[float] = []
        self.opposite: list[float] = []
        self.flagged: list[tuple[str, list[float], float]] = []

    def _write(self, group: learner.Group, cell=None) -> mapstore.SubmapRecord:
        track = np.array([f.enu for f in group.frames])
        course = camera.track_azimuth(track, self.config.estimator.prior_straight_deg)
        if self.seen:
            widths = [abs(s[3]) * s[2].size[0] for s in self.seen if np.isfinite(s[3])]
            reach = 0.5 * float(np.median(widths)) if widths else 0.0
            earlier = np.array([s[1][:2] for s in self.seen])
            for k, frame in enumerate(group.frames):
                same = self._residuals(frame, course[k], earlier, reach)
                if len(same) >= 2 and len(self.same) >= 10 and min(same) > self.k * np.median(self.same):
                    self.flagged.append((frame.name, same, self.k * float(np.median(self.same))))
                self.same.extend(same)
        record = super()._write(group, cell)
        factors = register.unpack(mapstore.load_submap(self.map_dir, record).refine)[1]
        self.seen += [(f.name, f.enu, f.keypoints, factors[k], course[k]) for k, f in enumerate(group.frames)]
        return record

    def _residuals(self, frame: learner.LearntFrame, course: float, earlier: np.ndarray, reach: float) -> list[float]:
        """The frame's same-direction residuals (opposite ones go to `self.opposite`)."""
        gap = np.linalg.norm(earlier - frame.enu[:2], axis=1)
        same = []
        for i in np.argsort(gap)[:NEAREST]:
            name, enu, keypoints, factor, other = self.seen[i]
            turn = abs(np.degrees(np.angle(np.exp(1j * (course - other)))))
            if gap[i] > reach or not np.isfinite(factor) or not np.isfinite(turn) or SAME_DEG < turn < OPPOSITE_DEG:
                continue
            r = self._registrar.register(frame.keypoints, keypoints)
            if r is None or r.inliers < 2 * register.MIN_INLIERS:
                continue
            offset = register.relation(r, frame.keypoints, keypoints)[0]  # the frame's centre in the earlier one
            residual = abs(complex(*enu[:2]) + factor * offset - complex(*frame.enu[:2]))
            (same if turn <= SAME_DEG else self.opposite).append(round(float(residual), 1))
        return same


def flight(name: str, work: Path) -> Flight:
    if name.endswith("-split"):
        return read_manifest(robustness.DATA / name[: -len("-split")] / "train.csv")
    return robustness.build(name, work).train


def run(train: Flight, map_dir: Path, k: float) -> Checking:
    """`skyloc.learner.learn`'s loop, with the checking learner."""
    config = Config()
    describer = learner.make_describer(config.descriptor)
    with mapstore.locked(map_dir):
        checking = Checking(map_dir, config, describer, train.frames[0], train.altitude_datum, k=k)
        for frame in train.frames:
            if checking.wants(frame):
                checking.add(frame, describer.load(frame.path, config.estimator.refine_image_px))
        checking.finish()
    return checking


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--flights", default=FLIGHTS)
    parser.add_argument("--k", type=float, default=2.0, help="flag over k × the flight's median residual so far")
    args = parser.parse_args()
    print(f"{'flight':<22}{'same n':>7}{'p50':>6}{'p90':>6}{'max':>6}{'opp n':>7}{'p50':>6}{'p90':>6}  flagged")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.flights.split(","):
            c = run(flight(name, Path(tmp)), Path(tmp) / f"map-{name.replace(':', '-')}", args.k)

            def pct(v: list[float]) -> str:
                return "".join(f"{x:6.1f}" for x in np.percentile(v, [50, 90])) if v else f"{'-':>6}{'-':>6}"
            top = f"{max(c.same):6.1f}" if c.same else f"{'-':>6}"
            flagged = ", ".join(f"{n} {r} > {t:.1f}" for n, r, t in c.flagged) or "none"
            print(f"{name:<22}{len(c.same):>7}{pct(c.same)}{top}{len(c.opposite):>7}{pct(c.opposite)}  {flagged}",
                  flush=True)


if __name__ == "__main__":
    main()
