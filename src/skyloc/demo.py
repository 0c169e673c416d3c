"""`skyloc demo`: the whole job on the bundled synthetic world, with no data of the user's: the live story.

One `fly` over the simulated flight: out over the generated world with GPS, learning sub-maps as they close;
GPS is lost at the turn; home on a leg offset to the side with the heading reversed, every frame localised
from its image alone through the sequence filter. Then the methods table: each estimator learnt on the out
leg and evaluated frame by frame on the way home (SVR-multiple with CNN and histogram sub-map search and with
refinement by registration, the SVR-single and nearest-frame baselines), plus the row of the live flight
(filtered). The plot shows the learnt sub-maps, truth, the live estimates and where GPS was lost.
"""

from __future__ import annotations

import csv
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skyloc.config import Config
from skyloc.describe import Describer, make_describer
from skyloc.evaluate import evaluate, format_table, method_name, plot
from skyloc.flight import Flight, flight_enu
from skyloc.io.source import ManifestSource
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.live.fly import FlyOptions, FlyReport, fly
from skyloc.localiser import Localiser
from skyloc.sim.simulate import SimConfig, simulate
from skyloc.sim.world import ensure_world

LIVE = f"fly:svr-multiple/{Config().search.method}+sequence"  # the table's row of the live flight (filtered)
PRIOR = "prior:from-take-off"  # the way home on a prior map of the world's raster, GPS never seen


@dataclass
class DemoReport:
    table: str
    plot: Path
    results: dict[str, dict]
    n_out: int
    n_back: int
    live: FlyReport | None = None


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


def fly_flight(flight_csv: Path, back: Flight, out: Path, describer: Describer,
               progress: bool = True) -> tuple[FlyReport, dict, Localiser]:
    """The live run: `fly` over the whole flight with GPS cut at the first frame of the way home, into a new map.
    Returns its report, its result row (the evaluate metrics, computed from positions.csv) and its localiser."""
    map_dir, live = Path(out) / "live.map", Path(out) / "live"
    for old in (map_dir, live):  # a rerun flies afresh
        if old.exists():
            shutil.rmtree(old)
    times = [f.time for f in ManifestSource(flight_csv).frames()]
    turn = back.frames[0].time - times[0]
    options = FlyOptions(gps_loss=(turn, None), status=progress)
    report = fly(ManifestSource(flight_csv), map_dir, live, Config(), options, describer)
    localiser = Localiser(map_dir, describer)
    with open(live / "positions.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["state"] == "localise" and r["east"]]
    by_name = {f.path.name: f for f in back.frames}
    names = [r["file"] for r in rows]
    truth = flight_enu(Flight([by_name[Path(n).name] for n in names], back.source), localiser.manifest.anchor)
    estimate = np.array([[float(r["east"]), float(r["north"]), float(r["up"])] for r in rows])
    train = np.concatenate([s.positions for s in localiser.submaps])
    owner = np.concatenate([[s.id] * len(s.positions) for s in localiser.submaps])
    true_submap = owner[np.argmin(np.linalg.norm(train[None] - truth[:, None], axis=2), axis=1)]
    error = np.linalg.norm(estimate - truth, axis=1)
    path_m = sum(f["path_length_m"] for f in localiser.manifest.flights)
    result = {"n": len(rows), "estimator": "svr", "search": localiser.config.search.method, "refined_share": None,
              "sequence": True,
              "submap_accuracy": float(np.mean([int(r["submap"]) == t for r, t in zip(rows, true_submap)])),
              "error_m": {"mean": float(error.mean()), "median": float(np.median(error)),
                          "rmse": float(np.sqrt(np.mean(error ** 2))), "p90": float(np.percentile(error, 90)),
                          "max": float(error.max())},
              "axis_mae_m": np.abs(estimate - truth).mean(0).tolist(), "path_length_m": path_m,
              "percent_of_path": float(error.mean() / path_m * 100), "ms_per_frame": {"total": float(np.mean(
                  [float(r["ms"]) for r in rows]))},
              "frames": [{"truth": t.tolist(), "estimate": e.tolist()} for t, e in zip(truth, estimate)]}
    return report, result, localiser


def prior_flight(world: Path, out: Path, quick: bool, describer: Describer, progress: bool = True) -> dict:
    """The way home with GPS lost from take-off, on a prior map rendered from the world's raster alone (`skyloc
    prior`, over a corridor 30 m each side of the way home), at 80 m / 1.2: the flight is 20 % higher than the
    prior, rendered darker, with less contrast and blurred. Its `evaluate` result."""
    import json
    import shutil as _shutil
    from dataclasses import replace

    from skyloc.sim.prior import PriorConfig, build_prior

    sim = simulate(world, out / "prior-flight", replace(demo_flight(quick), brightness=-40.0, contrast=0.75,
                                                        blur_sigma_px=1.2), progress=progress)
    back = read_manifest(sim.leg_csvs["back"])
    track = np.array([[f.lat, f.lon] for f in back.frames])
    step = np.gradient(track, axis=0)
    scale = np.array([1.0, np.cos(np.radians(track[0, 0]))])  # degrees → equal ground lengths
    normal = np.stack([-step[:, 1] * scale[1], step[:, 0] / scale[1]], -1)
    normal *= 30.0 / 111_320.0 / np.maximum(np.linalg.norm(normal * scale, axis=1, keepdims=True), 1e-12)
    ring = np.concatenate([track + normal, (track - normal)[::-1], track[:1] + normal[:1]])
    area = out / "prior-area.geojson"
    area.write_text(json.dumps({"type": "Polygon", "coordinates": [ring[:, ::-1].tolist()]}))
    map_dir = out / "prior.map"
    if map_dir.exists():  # a rerun builds afresh
        _shutil.rmtree(map_dir)
    build_prior(world, map_dir, PriorConfig(altitude_m=80.0 / 1.2, area=area), describer=describer, progress=progress)
    return evaluate(Localiser(map_dir, describer), back, progress=progress)


def run_demo(out: Path, quick: bool = False, progress: bool = True, world: Path | None = None) -> DemoReport:
    out = Path(out)
    world = world or ensure_world()
    sim = simulate(world, out / "flight", demo_flight(quick), progress=progress)
    outbound, back = read_manifest(sim.leg_csvs["out"]), read_manifest(sim.leg_csvs["back"])
    describer = make_describer(Config().descriptor)
    live, live_result, _ = fly_flight(sim.csv, back, out, describer, progress)
    results, localisers = compare_methods(outbound, back, out, progress, describer)
    results[LIVE] = live_result
    results[PRIOR] = prior_flight(world, out, quick, describer, progress)
    best = f"svr-multiple/{Config().search.method}"
    lost = np.array(live_result["frames"][0]["truth"])
    filtered = np.array([f["estimate"] for f in live_result["frames"]])
    figure = plot(localisers[best], results[best], out / "demo.png", lost_at=lost,
                  tracks={f"live flight through fly, filtered ({live_result['error_m']['mean']:.1f} m mean)": filtered},
                  title=f"skyloc demo: GPS lost at the turn, home on vision; SVR-multiple frame by frame "
                        f"({results[best]['error_m']['mean']:.1f} m mean)")
    return DemoReport(format_table(list(results.items())), figure, results, len(outbound.frames), len(back.frames),
                      live)
