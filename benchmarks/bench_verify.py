"""Accuracy against cost of the verification settings (`verify_k`, `verify_submaps`, `verify_enough`), per flight.

    nice .venv/bin/python benchmarks/bench_verify.py [--flights seneca,brighton,demo,thermal/m2ea,thermal/m3t]
        [--settings "k=8,submaps=8,enough=100" "k=8,submaps=8,enough=60" ...] [--no-hints] [--work DIR]

Learns each flight's train.csv (demo: the quick demo flight's way out, simulated over the demo world) once with the
defaults, then `evaluate`s its test.csv (the demo's way home) with each setting on the same map, as `skyloc
evaluate` does (hints: each frame's manifest altitude). Prints per flight and setting the horizontal median / p90
error, the registered share, the 1-σ / 2-σ coverage of `sigma_m`, and the cost: registrations and detections per
frame (counted: what the timing follows, and machine load does not change), and the verification time against the
frame's describe time (the backbone) measured in the same run (noisy on a loaded machine: read the counts).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from skyloc.config import Config
from skyloc.demo import demo_flight
from skyloc.evaluate import evaluate
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser
from skyloc.registration import register
from skyloc.sim.simulate import simulate
from skyloc.sim.world import ensure_world

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
SETTINGS = ("k=8,submaps=8,enough=100", "k=8,submaps=8,enough=60", "k=6,submaps=8,enough=60",
            "k=4,submaps=4,enough=60")


class Counted:
    """Counts and times `Registrar.register` and `Registrar.detect` calls while installed."""

    def __init__(self) -> None:
        self.calls = {"register": [0, 0.0], "detect": [0, 0.0]}
        self.original = {name: getattr(register.Registrar, name) for name in self.calls}
        for name in self.calls:
            setattr(register.Registrar, name, self._wrap(name))

    def _wrap(self, name: str):
        original, tally = self.original[name], self.calls[name]

        def counted(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                tally[0] += 1
                tally[1] += time.perf_counter() - t0
        return counted

    def reset(self) -> None:
        for tally in self.calls.values():
            tally[:] = [0, 0.0]


def flight(name: str, work: Path):
    if name == "demo":
        sim = work / "demo-sim"
        if not (sim / "out.csv").is_file():
            simulate(ensure_world(), sim, demo_flight(quick=True), progress=False)
        return read_manifest(sim / "out.csv"), read_manifest(sim / "back.csv")
    return read_manifest(DATA / name / "train.csv"), read_manifest(DATA / name / "test.csv")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--flights", default="seneca,brighton,demo,thermal/m2ea,thermal/m3t")
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS))
    parser.add_argument("--no-hints", action="store_true", help="evaluate without the manifest's altitude")
    parser.add_argument("--work", type=Path, help="keep the maps here (default: a temporary folder)")
    args = parser.parse_args()
    counted = Counted()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        for name in args.flights.split(","):
            train, test = flight(name, work)
            map_dir = work / name.replace("/", "-")
            if not (map_dir / "manifest.json").is_file():
                learn(train, map_dir, Config(), progress=False)
            localiser = Localiser(map_dir)
            for text in args.settings:
                s = {k: int(v) for k, v in (part.split("=") for part in text.split(","))}
                v = localiser.verifier
                v.k, v.n_submaps, v.enough = s.get("k", v.k), s.get("submaps", v.n_submaps), s.get("enough", v.enough)
                counted.reset()
                result = evaluate(localiser, test, progress=False, hints=not args.no_hints)
                frames = result["frames"]
                error = np.array([np.linalg.norm(np.subtract(f["truth"][:2], f["estimate"][:2])) for f in frames])
                ms = {k: np.mean([f["ms"][k] for f in frames]) for k in ("describe", "refine")}
                cover = result["sigma_coverage"]
                (n_reg, _), (n_det, _) = counted.calls["register"], counted.calls["detect"]
                print(f"{name:13s} {text:26s} median {np.median(error):6.2f} m  p90 {np.percentile(error, 90):6.2f} m  "
                      f"registered {np.mean([f['refined'] for f in frames]):4.0%}  1σ/2σ {cover['1']:.2f}/{cover['2']:.2f}"
                      f"  registrations {n_reg / len(frames):5.2f}/frame, detections {n_det / len(frames):4.2f}/frame"
                      f"  verification {ms['refine'] / ms['describe']:.2f} × describe  (n {len(frames)})", flush=True)


if __name__ == "__main__":
    main()
