"""The height of a registered frame: the estimator's learnt height, the PnP pose's, or `auto` (`estimator.height`).

    .venv/bin/python benchmarks/bench_height.py [--scenarios a,b] [--no-hints] [--out DIR]
                                                                     (data: $SKYLOC_DATA or ../shared/data)

Per scenario and rule: frames, registered share, median horizontal error, and the vertical error |Δ up| (median,
p90, mean, max) over the registered frames (the rule changes only theirs), and the share of them whose height
`auto` took from the pose. One map per training flight, learnt with the defaults; each rule localises the same
test flight with it. Scenarios: brighton, seneca (their train.csv / test.csv), demo (`skyloc demo`'s flight: 80 m,
the way back 15 m aside), callas (the robustness benchmark's Callas flight, `bench_robustness.py`: 60 m, the way
back 10 m aside) at the learnt height (`callas`), 50 % higher (`callas+50%`) and 30 % lower (`callas-30%`).
Each frame goes with the manifest's altitude as its height hint (`skyloc evaluate`'s default: the query is scaled
to each candidate's ground resolution before registering), or with none (`--no-hints`: the scale search finds it).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from skyloc.config import Config
from skyloc.describe import make_describer
from skyloc.evaluate import evaluate
from skyloc.flight import Flight
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser

from bench_robustness import simulated
from prepare_bench_flights import prepare

DATA = Path(os.environ.get("SKYLOC_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
RULES = ("learnt", "pose", "auto")
SCENARIOS = ("brighton", "seneca", "demo", "callas", "callas+50%", "callas-30%")
CALLAS = {"callas": "base", "callas+50%": "high+50%", "callas-30%": "low-30%"}


def build(name: str, work: Path) -> tuple[str, Flight, Flight]:
    """(training key: one map per key, training flight, test flight)."""
    if name in ("brighton", "seneca"):
        return name, read_manifest(DATA / name / "train.csv"), read_manifest(DATA / name / "test.csv")
    if name == "demo":
        folder = work / "demo" if (work / "demo" / "test.csv").is_file() else prepare("demo", work, DATA)
        return name, read_manifest(folder / "train.csv"), read_manifest(folder / "test.csv")
    scenario = simulated("callas", CALLAS[name], work)
    return scenario.train_key, scenario.train, scenario.test


def summary(results: dict) -> dict:
    frames = [f for f in results["frames"] if f["refined"] and np.isfinite(f["estimate"]).all()]
    up = np.array([abs(f["estimate"][2] - f["truth"][2]) for f in frames]) if frames else np.full(1, np.nan)
    return {"n": results["n"], "registered": len(frames) / results["n"], "horizontal": results["error_m"]["median"],
            "median": float(np.median(up)), "p90": float(np.percentile(up, 90)), "mean": float(up.mean()),
            "max": float(up.max()), "z": {f["file"]: f["estimate"][2] for f in frames}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenarios", default=",".join(SCENARIOS), help=f"comma-separated subset of "
                        f"{', '.join(SCENARIOS).replace('%', '%%')}")
    parser.add_argument("--no-hints", action="store_true", help="localise without the manifest's altitude")
    parser.add_argument("--out", type=Path, help="keep flights and maps here (default: a temporary folder)")
    args = parser.parse_args()
    names = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    unknown = [s for s in names if s not in SCENARIOS]
    if unknown:
        parser.error(f"unknown scenario(s) {', '.join(unknown)}; choose from {', '.join(SCENARIOS)}")
    describer = make_describer(Config().descriptor)
    header = (f"{'scenario':<12}{'rule':<8}{'n':>5}{'registered':>11}{'horiz. median m':>16}{'vertical median m':>18}"
              f"{'p90 m':>8}{'mean m':>8}{'max m':>8}{'from pose':>10}")
    print(header)
    print("-" * len(header))
    with tempfile.TemporaryDirectory() as tmp:
        work = args.out or Path(tmp)
        maps: dict[str, Localiser] = {}
        for name in names:
            key, train, test = build(name, work)
            if key not in maps:
                folder = work / "maps" / key
                shutil.rmtree(folder, ignore_errors=True)
                learn(train, folder, Config(), describer, progress=False)
                maps[key] = Localiser(folder, describer)
            localiser, rows = maps[key], {}
            for rule in RULES:
                started = time.perf_counter()
                localiser.config.estimator.height = rule
                rows[rule] = s = summary(evaluate(localiser, test, progress=False, hints=not args.no_hints))
                learnt = rows["learnt"]["z"]
                posed = "-" if rule != "auto" else f"{np.mean([z != learnt.get(f) for f, z in s['z'].items()]):.2f}"
                print(f"{name:<12}{rule:<8}{s['n']:>5}{s['registered']:>11.2f}{s['horizontal']:>16.2f}"
                      f"{s['median']:>18.2f}{s['p90']:>8.2f}{s['mean']:>8.2f}{s['max']:>8.2f}{posed:>10}   "
                      f"({time.perf_counter() - started:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
