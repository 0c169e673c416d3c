"""The tag check (`skyloc.registration.tagcheck`, `estimator.tag_check`) per flight: its statistic and its decisions.

    python benchmarks/bench_tagcheck.py [--flights seneca-split,brighton-split,thermal-m2ea,...]

Each flight's learnt part is learnt with the defaults (the check on). Printed per flight:
- the residuals the check measured: every closing sub-map's frame registered to earlier sub-maps' frames flown the
  same way nearby, placed by their tags and factors, less its own tag (metres; n, p50, p90, max). A right tag's
  residual is the tags' disagreement between passes plus the factors' error;
- the frames whose sub-map nearly or wholly contradicts their tag (every misfit over 0.3; contradicted, over
  `factorfit.GPS_MISFIT` = 0.5: `tagcheck.misfits`), each with its residuals and the flight's median residual at
  that point (the threshold that vouches for a tag): **flagged** (left unposed) where contradicted and every
  residual is over it, *vouched* where one is within it, *no evidence* where none was measured, *not
  contradicted* under 0.5.
Flights: `<name>-split` (../shared/data/<name>/train.csv) or a `bench_robustness.py` scenario (its learnt part).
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
from skyloc.describe import make_describer  # noqa: E402
from skyloc.config import Config  # noqa: E402
from skyloc.flight import Flight  # noqa: E402
from skyloc.io.sources import read_manifest  # noqa: E402
from skyloc.registration import posefit, tagcheck  # noqa: E402

NEAR_MISFIT = 0.3  # frames whose smallest misfit is over this are listed (contradicted: over factorfit.GPS_MISFIT)
FLIGHTS = ("seneca-split,brighton-split,thermal-m2ea,thermal-m3t,seneca-lines,brighton-line2,callas:base,"
           "callas:gps-noise-3m")


class Recording(learner.Learner):
    """The default learner, noting what its tag check measured and decided at each sub-map close."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.decisions: list[str] = []

    def _write(self, group: learner.Group, cell=None):
        check = self._tags
        if check is not None:
            track = np.array([f.enu for f in group.frames])
            before = float(np.median(check.history)) if len(check.history) >= tagcheck.MIN_HISTORY else float("nan")
            courses = posefit.track_azimuth(track, self.config.estimator.prior_straight_deg)
            for k, frame in enumerate(group.frames):
                m = tagcheck.misfits(track, group.offsets, k)
                if len(m) >= 2 and min(m) > NEAR_MISFIT:
                    r = check.residuals(frame.enu, frame.keypoints, float(courses[k]))
                    verdict = ("not contradicted" if min(m) <= tagcheck.factorfit.GPS_MISFIT else
                               "no evidence" if not r or not np.isfinite(before) else
                               "FLAGGED" if min(r) > before else "vouched")
                    self.decisions.append(f"{frame.name} {verdict} (misfits {', '.join(f'{x:.2f}' for x in m)}; "
                                          f"residuals {', '.join(f'{x:.1f}' for x in r) or '-'} m; median "
                                          f"{before:.1f} m)")
        return super()._write(group, cell)


def flight(name: str, work: Path) -> Flight:
    """`<name>-split`: ../shared/data/<name>/train.csv; a .csv: that manifest; else a `bench_robustness.py`
    scenario's learnt part."""
    if name.endswith(".csv"):
        return read_manifest(Path(name))
    if name.endswith("-split"):
        return read_manifest(robustness.DATA / name[: -len("-split")] / "train.csv")
    return robustness.build(name, work).train


def run(train: Flight, map_dir: Path, kind: type[learner.Learner] = Recording) -> learner.Learner:
    """`skyloc.learner.learn`'s loop, with a measuring learner (`kind`: the recording one by default)."""
    config = Config()
    describer = make_describer(config.descriptor)
    with mapstore.locked(map_dir):
        measuring = kind(map_dir, config, describer, train.frames[0], train.altitude_datum)
        for frame in train.frames:
            if measuring.wants(frame):
                measuring.add(frame, describer.load(frame.path, config.estimator.refine_image_px))
        measuring.finish()
    return measuring


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--flights", default=FLIGHTS)
    args = parser.parse_args()
    print(f"{'flight':<22}{'n':>5}{'p50':>6}{'p90':>6}{'max':>6}  frames their sub-map (nearly) contradicts")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.flights.split(","):
            r = run(flight(name, Path(tmp)), Path(tmp) / f"map-{name.replace(':', '-')}")
            h = r._tags.history
            figures = "".join(f"{x:6.1f}" for x in (*np.percentile(h, [50, 90]), max(h))) if h else f"{'-':>6}" * 3
            print(f"{name:<22}{len(h):>5}{figures}  {'; '.join(r.decisions) or 'none'}", flush=True)


if __name__ == "__main__":
    main()
