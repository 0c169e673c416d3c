"""The GPS tags' offset from the images (camera–GPS lag), as the map measures it, against what it predicts.

    .venv/bin/python benchmarks/bench_tag_offset.py [--scenarios a,b] [--out DIR]   (data: $SKYLOC_DATA)

For each split of `bench_robustness.py` whose test frames are flown the other way (`seneca-lines`, `thermal-m2ea`,
`thermal-m3t`, `brighton-line2`, `callas:base`), two maps: the split's training frames alone (one way: the offset is
unobservable), and the training and test frames together in time order (both ways: `skyloc.registration.offset`
measures b, where the images' headings differ: Brighton's gimbal holds one yaw on every line, so it cannot).
Printed: b (along the flight, to its right, its 1-σ, registrations, lag); the shift it predicts for the split's
test frames placed from frames flown the other way (−2·b in the test frames' own frame); the shift observed (median
error of the one-way map's estimates projected on the test frames' direction); and the split evaluated with that
b applied (`estimator.tag_offset`) — b measured with the test frames' own tags, so this says what fixing the
geotagging would give, not a result of the split. Then Seneca's own split (train.csv / test.csv, both ways in
training) evaluated with `estimator.tag_offset` off and on, median / p90, by direction of flight.
"""

from __future__ import annotations

import argparse
import csv
import json
import tempfile
from pathlib import Path

import numpy as np

from bench_robustness import DATA, build
from skyloc.config import Config
from skyloc.describe import make_describer
from skyloc.evaluate import evaluate
from skyloc.flight import Flight
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser
from skyloc.registration import offset, posefit

SPLITS = ["seneca-lines", "thermal-m2ea", "thermal-m3t", "brighton-line2", "callas:base"]


def _gps_headings() -> dict[str, float]:
    """File → direction of flight (compass degrees) from the real flights' gps.csv: the GPS track (Seneca) or DJI's
    flight yaw (the thermal flights, Brighton)."""
    out = {}
    for folder in (DATA / "seneca", DATA / "thermal" / "m2ea", DATA / "thermal" / "m3t", DATA / "brighton"):
        with (folder / "gps.csv").open(newline="") as f:
            for row in csv.DictReader(f):
                value = row.get("gps_track_deg") or row.get("flight_yaw")
                if value:
                    out[row["file"]] = float(value)
    return out


HEADINGS = _gps_headings()


def _frames(result: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per test frame: truth, error (east, north) and direction of flight (gps.csv, else from the test track)."""
    truth = np.array([f["truth"][:2] for f in result["frames"]])
    track = np.degrees(posefit.track_azimuth(np.column_stack([truth, np.zeros(len(truth))])))
    heading = np.array([HEADINGS.get(f["file"], h) for f, h in zip(result["frames"], track)])
    return truth, np.array([f["estimate"][:2] for f in result["frames"]]) - truth, heading


def _run(map_dir: Path, test: Flight, describer, correct: bool = False, tags: offset.TagOffset | None = None) -> dict:
    localiser = Localiser(map_dir, describer)
    localiser.verifier.correct = correct
    if tags is not None:
        localiser.verifier.offset = tags
    return evaluate(localiser, test, progress=False)


def _along_across(heading: np.ndarray, error: np.ndarray) -> np.ndarray:
    """Per frame, (along, right) of its error in its own direction of flight."""
    return np.array([offset.turn(h).T @ e for h, e in zip(heading, error)])


def _figures(error: np.ndarray) -> str:
    e = np.linalg.norm(error, axis=1)
    return f"{np.median(e):5.1f} / {np.percentile(e, 90):5.1f}"


def splits(names: list[str], work: Path, describer) -> None:
    print(f"{'split':14} {'b along':>8} {'across':>7} {'σ':>5} {'regs':>5} {'lag s':>6} | {'predicted':>13} | "
          f"{'observed':>13} | {'one-way map':>13} | {'b applied':>13}")
    for name in names:
        scenario = build(name, work)
        both = Flight(sorted(scenario.train.frames + scenario.test.frames,
                             key=lambda f: (f.time is None, f.time or 0.0, f.path.name)), scenario.train.source)
        learn(both, work / f"{name}-both", Config(), describer, progress=False)
        flights = json.loads((work / f"{name}-both" / "manifest.json").read_text())["flights"]
        tags = offset.TagOffset.from_json(flights[-1].get("tag_offset"))
        one = work / f"{name}-one"
        learn(scenario.train, one, Config(), describer, progress=False)
        _, error, heading = _frames(_run(one, scenario.test, describer))
        observed = np.median(_along_across(heading, error), axis=0)
        if tags is None:
            print(f"{name:14} {'not measured':>36} | {'':>13} | {observed[0]:+6.1f} {observed[1]:+6.1f} | "
                  f"{_figures(error)}")
            continue
        predicted = -2.0 * np.array([tags.along_m, tags.across_m])
        _, fixed, _ = _frames(_run(one, scenario.test, describer, correct=True, tags=tags))
        print(f"{name:14} {tags.along_m:+8.1f} {tags.across_m:+7.1f} {tags.sigma_m:5.1f} {tags.registrations:5d} "
              f"{tags.lag_s:+6.2f} | {predicted[0]:+6.1f} {predicted[1]:+6.1f} | {observed[0]:+6.1f} {observed[1]:+6.1f}"
              f" | {_figures(error)} | {_figures(fixed)}{'' if tags.significant else ' (b not significant)'}")


def seneca_split(work: Path, describer) -> None:
    folder = DATA / "seneca"
    map_dir = work / "seneca-split"
    report = learn(read_manifest(folder / "train.csv"), map_dir, Config(), describer, progress=False)
    print(f"\nSeneca's split (train.csv both ways; {report.tag_offset.summary() if report.tag_offset else 'no offset'})")
    print(f"{'tag_offset':12} {'median / p90':>18} | {'~60°: along, median':>20} | {'~240°: along, median':>20}")
    test = read_manifest(folder / "test.csv")
    for correct in (False, True):
        _, error, heading = _frames(_run(map_dir, test, describer, correct))
        heading = heading % 360.0
        parts = []
        for forward in (heading < 180.0, heading >= 180.0):
            e = error[forward]
            along = _along_across(heading[forward], e)[:, 0]
            parts.append(f"{np.median(along):+6.1f} {np.median(np.linalg.norm(e, axis=1)):5.1f} ({forward.sum():2d})")
        print(f"{str(correct).lower():12} {_figures(error):>18} | {parts[0]:>20} | {parts[1]:>20}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenarios", default=",".join(SPLITS + ["seneca-split"]))
    parser.add_argument("--out", type=Path, help="keep flights and maps here (default: a temporary folder)")
    args = parser.parse_args()
    names = args.scenarios.split(",")
    describer = make_describer(Config().descriptor)
    with tempfile.TemporaryDirectory() as tmp:
        work = args.out or Path(tmp)
        if work.exists() and any(work.iterdir()):
            raise SystemExit(f"{work}: not empty (learning would append to its maps)")
        work.mkdir(parents=True, exist_ok=True)
        splits([n for n in names if n in SPLITS], work, describer)
        if "seneca-split" in names:
            seneca_split(work, describer)


if __name__ == "__main__":
    main()
