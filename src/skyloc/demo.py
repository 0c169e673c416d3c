"""`skyloc demo`: the whole job on the bundled synthetic world, with no data of the user's.

Fly out over the generated world with GPS while learning online, lose GPS, fly back on a leg offset to the
side with the heading reversed, localise every return frame from its image alone, and compare SVR-multiple
(CNN and histogram sub-map search, and with refinement by registration) with the SVR-single and nearest-frame
baselines.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

from skyloc.config import Config
from skyloc.describe import Describer, make_describer
from skyloc.evaluate import evaluate, format_table, method_name, plot
from skyloc.flight import Flight
from skyloc.learner import learn
from skyloc.localiser import Localiser
from skyloc.sim.simulate import SimConfig, simulate
from skyloc.io.sources import read_manifest
from skyloc.sim.world import ensure_world


@dataclass
class DemoReport:
    table: str
    plot: Path
    results: dict[str, dict]
    n_out: int
    n_back: int


def demo_flight(quick: bool = False) -> SimConfig:
    """Out and back across the world at 80 m, 10 m/s, a frame a second; the way back 15 m to the side.

    Light varies a little from frame to frame; `quick` flies twice as fast (half the frames) for tests.
    """
    return SimConfig(trajectory="out-and-back", altitude_m=80.0, lateral_offset_m=15.0,
                     speed_mps=20.0 if quick else 10.0, brightness_std=4.0, contrast_std=0.03, seed=1)


def compare_methods(train: Flight, test: Flight, out: Path, progress: bool = True,
                    describer: Describer | None = None) -> tuple[dict[str, dict], dict[str, Localiser]]:
    """Learn `train` with each estimator (one map each in `out`) and evaluate on `test`: SVR-multiple with both
    sub-map searches, SVR-single, nearest, and SVR-multiple refined by registration. Returns results and
    localisers by method name."""
    config = Config()
    describer = describer or make_describer(config.descriptor)
    results: dict[str, dict] = {}
    localisers: dict[str, Localiser] = {}
    for kind, refine in (("svr", False), ("single", False), ("nearest", False), ("svr", True)):
        config.estimator.kind, config.estimator.refine = kind, refine
        map_dir = Path(out) / f"{kind}{'-refine' if refine else ''}.map"
        if (map_dir / "manifest.json").exists():  # a rerun learns afresh: a map only ever appends
            shutil.rmtree(map_dir)
        learn(train, map_dir, config, describer, progress=progress)
        for search in (("cnn", "histogram") if kind == "svr" and not refine else (None,)):
            localiser = Localiser(map_dir, describer, search=search)
            result = evaluate(localiser, test, progress=progress)
            results[method_name(result)], localisers[method_name(result)] = result, localiser
    return results, localisers


def run_demo(out: Path, quick: bool = False, progress: bool = True, world: Path | None = None) -> DemoReport:
    out = Path(out)
    world = world or ensure_world()
    sim = simulate(world, out / "flight", demo_flight(quick), progress=progress)
    outbound, back = read_manifest(sim.leg_csvs["out"]), read_manifest(sim.leg_csvs["back"])
    results, localisers = compare_methods(outbound, back, out, progress)
    best = f"svr-multiple/{Config().search.method}"
    figure = plot(localisers[best], results[best], out / "demo.png",
                  title=f"skyloc demo: return leg without GPS, SVR-multiple ({results[best]['error_m']['mean']:.1f} m mean)")
    return DemoReport(format_table(list(results.items())), figure, results, len(outbound.frames), len(back.frames))
