"""Which pass of the flight places each frame, and what the tags of two passes over the same ground disagree by.

    python benchmarks/bench_passes.py [--flights seneca-split,brighton-split] [--config FILE] [--gap 30]

Each flight's learnt part is learnt (the defaults, or `--config`) and its test part localised as `skyloc evaluate`
does (the manifest's altitude as a hint, its `yaw_deg` where it has one), recording the registrations the verifier
found (`skyloc.search.verify`). A frame is placed **from its own pass** where its best-supported registration's
training frame was taken within `--gap` seconds of it and, where both courses are known, flown within 45° of it (the
frames beside it on its line), else **from another pass** (another line, the next line flown back, or the same line
flown again). A registration's own error (`alone`) is where that one
registration places the frame, against the frame's tag: for a registration of many inliers to ground that overlaps
well, it is what the two frames' tags disagree by (through the training frame's sub-map fit).

First table: every test frame placed more than 15 m off (the p90 target) or not at all, with each registration
found: the training frame, its course where the manifest's folder has gps.csv's `gps_track_deg` (Seneca), the
time between the two frames (s, training less test), their tags' distance, inliers and `alone`.
Second table, per flight and class (own pass, another pass, unregistered): frames, median and p90 of the error.
Third: over the registrations to frames of another pass with at least `--strong` inliers, median and p90 of
`alone`: the tags' disagreement between passes that no registration removes.
Flights: `<name>-split` (../shared/data/<name>/train.csv, test.csv) or a `bench_robustness.py` scenario.
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_fallback import hints, learnt  # noqa: E402

from skyloc.config import Config  # noqa: E402
from skyloc.configure import load_config  # noqa: E402
from skyloc.describe import make_describer  # noqa: E402
from skyloc.hint import Hint  # noqa: E402
from skyloc.search import verify  # noqa: E402

TARGET_M = 15.0  # issue 15's p90 target: the frames beyond it are listed
SAME_COURSE_DEG = 45.0  # two frames within --gap seconds and this of course are on one pass


class Found:
    """Records every registration the verifier places a query by (`Verifier._register`, wrapped)."""

    def __init__(self) -> None:
        self.placed: list = []
        real = verify.Verifier._register

        def register_(v, candidates, query_for, registrar, second, placed, *a, **k):
            before = len(placed)
            real(v, candidates, query_for, registrar, second, placed, *a, **k)
            self.placed.extend((v, c, p) for c, p, _ in placed[before:])
        verify.Verifier._register = register_


def courses(folder: Path) -> dict[str, float]:
    """gps.csv's `gps_track_deg` by file name, where the flight's folder has one (empty otherwise)."""
    path = folder / "gps.csv"
    if not path.exists():
        return {}
    with open(path, newline="") as f:
        return {r["file"]: float(r["gps_track_deg"] or "nan") for r in csv.DictReader(f) if "gps_track_deg" in r}


def quantiles(errors: list[float]) -> str:
    return f"{np.median(errors):7.1f}{np.percentile(errors, 90):7.1f}" if errors else f"{'-':>7}{'-':>7}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--flights", default="seneca-split,brighton-split")
    parser.add_argument("--config", type=Path, help="a TOML file (default: the defaults)")
    parser.add_argument("--gap", type=float, default=30.0, help="seconds within which a training frame is the "
                        "test frame's own pass")
    parser.add_argument("--strong", type=int, default=30, help="inliers of a registration counted in the tags' "
                        "disagreement between passes")
    args = parser.parse_args()
    config = load_config(args.config) if args.config else Config()
    describer = make_describer(config.descriptor)
    found = Found()
    listed, classes, disagreement = [], {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.flights.split(","):
            train, test, localiser = learnt(name, Path(tmp), config, describer)
            anchor, known = localiser.manifest.anchor, hints(test)
            course = courses(Path(test.source).parent)
            tags = np.array([anchor.to_enu(f.lat, f.lon, f.alt)[:2] for f in train.frames])
            for frame in test.frames:
                yaw, roll, pitch = known.get(str(frame.path.resolve()), (float("nan"),) * 3)
                truth = anchor.to_enu(frame.lat, frame.lon, frame.alt)[:2]
                found.placed.clear()
                estimate = localiser.localise_file(frame.path, Hint(frame.alt, yaw, roll_deg=roll, pitch_deg=pitch))
                error = float(np.linalg.norm(estimate.enu[:2] - truth))
                rows = []
                for v, c, p in found.placed:  # the training frame whose tag is the candidate's track point
                    k = int(np.argmin(np.linalg.norm(tags - v.frames[c.submap].track[c.frame, :2], axis=1)))
                    trained = train.frames[k]
                    gap = (trained.time - frame.time) if trained.time is not None and frame.time is not None \
                        else float("nan")
                    rows.append((trained.path.name, course.get(trained.path.name, float("nan")), gap,
                                 float(np.linalg.norm(tags[k] - truth)), p.inliers,
                                 float(np.linalg.norm(p.en - truth))))
                here = course.get(frame.path.name, float("nan"))

                def own(row) -> bool:
                    turn = abs((row[1] - here + 180.0) % 360.0 - 180.0)
                    return abs(row[2]) <= args.gap and not turn > SAME_COURSE_DEG
                if not estimate.refined or not rows:
                    kind = "unregistered"
                else:
                    kind = "own pass" if own(max(rows, key=lambda r: r[4])) else "another pass"
                classes.setdefault((name, kind), []).append(error)
                disagreement.setdefault(name, []).extend(r[5] for r in rows if not own(r) and r[4] >= args.strong)
                if error > TARGET_M or not estimate.refined:
                    listed.append((name, frame.path.name, here, error,
                                   estimate.refined, rows))
            print(f"  {name}", flush=True)
    print(f"\nframes over {TARGET_M:.0f} m or unregistered, and the registrations that placed them:")
    for name, file, heading, error, refined, rows in listed:
        print(f"{name:<16}{file:<16}course {heading:5.0f}  error {error:6.1f} m{'' if refined else '  (unregistered)'}")
        for trained, c, gap, distance, inliers, alone in rows:
            print(f"{'':<20}{trained:<16}course {c:5.0f}  {gap:+7.0f} s  {distance:6.1f} m apart  {inliers:4d} inliers"
                  f"  alone {alone:6.1f} m")
    print(f"\n{'flight':<16}{'placed from':<15}{'n':>4}{'median':>7}{'p90':>7}")
    for (name, kind), errors in classes.items():
        print(f"{name:<16}{kind:<15}{len(errors):4d}{quantiles(errors)}")
    print(f"\nregistrations to another pass with ≥ {args.strong} inliers, their own error "
          f"(the tags' disagreement between passes):\n{'flight':<16}{'n':>4}{'median':>7}{'p90':>7}")
    for name, alone in disagreement.items():
        print(f"{name:<16}{len(alone):4d}{quantiles(alone)}")


if __name__ == "__main__":
    main()
