"""`skyloc demo`: the whole job on the bundled synthetic world, with no data of the user's: the live story.

One `fly` over the simulated flight: out over the generated world with GPS, learning sub-maps as they close;
GPS is lost at the turn; home on a leg offset to the side with the heading reversed, every frame localised
from its image alone through the sequence filter. Then the methods table: each estimator learnt on the out
leg and evaluated frame by frame on the way home (SVR-multiple with CNN and histogram sub-map search and with
refinement by registration, the SVR-single and nearest-frame baselines), plus the row of the live flight
(filtered). The plot draws the way home: the truth, the default pipeline frame by frame, the live filtered
track and, faded, the papers' SVR-multiple, over the learnt sub-maps and where GPS was lost, with a close-up of
one stretch where the 15 m between the learnt track and the way home shows. The methods it draws are one list,
`DRAWN`: a new row of the table joins the plot by joining it.
"""

from __future__ import annotations

import csv
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from skyloc.config import Config
from skyloc.describe import Describer, make_describer
from skyloc.evaluate import errors, evaluate, format_table, method_name
from skyloc.flight import Flight, flight_enu
from skyloc.io.source import ManifestSource
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.live.fly import FlyOptions, FlyReport, fly
from skyloc.localiser import Localiser
from skyloc.sim.simulate import SimConfig, simulate
from skyloc.sim.world import ensure_world

LIVE = f"fly:svr-multiple/{Config().search.method}+sequence"  # the table's row of the live flight (filtered)
PRIOR = "prior:from-take-off"  # the way home on a prior map of the world's raster, GPS never seen (table only:
# its positions are in the prior map's own ENU frame, not the learnt map's the plot draws)
DEFAULT = f"svr-multiple/{Config().search.method}+refine"  # the default pipeline, frame by frame
PAPERS_SVR = f"svr-multiple/{Config().search.method}"  # the papers' estimator (SVRs, no registration)


@dataclass(frozen=True)
class Drawn:
    """A row of the demo's table as the plot draws it: its method name, legend text and matplotlib style."""

    method: str
    label: str
    style: dict[str, Any] = field(default_factory=dict)


DRAWN = [  # drawn in this order (later on top); rows the run did not produce are left out
    Drawn(PAPERS_SVR, "papers' SVR-multiple, frame by frame (for comparison)",
          {"ls": "none", "marker": "o", "ms": 4, "color": "tab:red", "alpha": 0.25, "mec": "none"}),
    Drawn(DEFAULT, "skyloc default (registration + camera model), frame by frame",
          {"ls": "none", "marker": "x", "ms": 5, "mew": 1.2, "color": "tab:red"}),
    Drawn(LIVE, "live flight through skyloc fly, filtered track", {"ls": "-", "lw": 1.8, "color": "tab:blue"}),
]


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
    figures = errors(estimate, truth)
    path_m = sum(f["path_length_m"] for f in localiser.manifest.flights)
    result = {"n": len(rows), "estimator": "svr", "search": localiser.config.search.method, "refined_share": None,
              "sequence": True,
              "submap_accuracy": float(np.mean([int(r["submap"]) == t for r, t in zip(rows, true_submap)])),
              **figures, "axis_mae_m": np.abs(estimate - truth).mean(0).tolist(), "path_length_m": path_m,
              "percent_of_path": float(figures["error_3d_m"]["mean"] / path_m * 100),
              "ms_per_frame": {"total": float(np.mean([float(r["ms"]) for r in rows]))},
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
    figure = plot_demo(results, [s.track for s in localisers[PAPERS_SVR].submaps], out / "demo.png",
                       demo_flight(quick).lateral_offset_m)
    return DemoReport(format_table(list(results.items())), figure, results, len(outbound.frames), len(back.frames),
                      live)


def plot_demo(results: dict[str, dict], tracks: list[np.ndarray], out: Path, offset_m: float,
              zoom_m: float = 120.0) -> Path:
    """The way home against its truth for each row of `DRAWN` in `results`, over the learnt sub-maps' `tracks`
    (ENU, one per sub-map), where GPS was lost, and a close-up `zoom_m` wide at the middle of the way home
    (flown `offset_m` beside the learnt track)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(d, results[d.method]) for d in DRAWN if d.method in results]
    truth = np.array([f["truth"] for f in rows[0][1]["frames"]])
    everything = np.concatenate(tracks + [truth])[:, :2]
    low, high = everything.min(0) - 25.0, everything.max(0) + 25.0
    wide = float(np.clip((high[0] - low[0]) / (high[1] - low[1]), 1.0, 6.0))  # the whole flight's aspect
    fig = plt.figure(figsize=(13, 13 / wide + 6.2))
    grid = fig.add_gridspec(2, 2, height_ratios=[13 / wide, 5.4], width_ratios=[1.0, 1.4], hspace=0.25, wspace=0.05)
    whole, close, key = fig.add_subplot(grid[0, :]), fig.add_subplot(grid[1, 0]), fig.add_subplot(grid[1, 1])
    centre = truth[len(truth) // 2, :2]
    for ax in (whole, close):
        for i, track in enumerate(tracks):
            ax.plot(track[:, 0], track[:, 1], "-", color="0.55" if i % 2 else "0.78", lw=6, solid_capstyle="butt",
                    label="learnt on the way out, with GPS (one grey shade per sub-map)" if i == 0 else None)
        ax.plot(truth[:, 0], truth[:, 1], "-", color="k", lw=2.6, label="truth of the way home, flown without GPS")
        for drawn, result in rows:
            estimate = np.array([f["estimate"] for f in result["frames"]])
            e = result["error_m"]
            ax.plot(estimate[:, 0], estimate[:, 1], **drawn.style,
                    label=f"{drawn.label}: mean {e['mean']:.1f} m, median {e['median']:.1f} m")
        ax.plot(*truth[0, :2], "*", color="orange", mec="k", ms=16, zorder=5, label="GPS lost here, at the turn")
        ax.grid(alpha=0.3)
        ax.set_xlabel("east of the first frame (m)")
        ax.set_ylabel("north (m)")
    whole.set_xlim(low[0], high[0])
    whole.set_ylim(low[1], high[1])
    whole.set_aspect("equal", adjustable="box")
    whole.add_patch(plt.Rectangle(centre - zoom_m / 2, zoom_m, zoom_m, fill=False, ec="tab:green", lw=1.8))
    whole.set_title("the whole flight: out along the grey track with GPS, home along the black one on the camera alone",
                    fontsize=10)
    close.set_xlim(centre[0] - zoom_m / 2, centre[0] + zoom_m / 2)
    close.set_ylim(centre[1] - zoom_m / 2, centre[1] + zoom_m / 2)
    close.set_aspect("equal", adjustable="box")
    close.set_title(f"close-up of the green square: home flown {offset_m:g} m beside the learnt track", fontsize=10)
    for spine in close.spines.values():
        spine.set_edgecolor("tab:green")
    handles, labels = whole.get_legend_handles_labels()
    key.axis("off")
    key.legend(handles, labels, loc="lower left", bbox_to_anchor=(0.0, 0.42), fontsize=9.5, frameon=False,
               borderaxespad=0.0)
    key.text(0.0, 0.36, f"The papers' SVRs answer positions they learnt: their frames land on or between the grey\n"
                        f"track, {offset_m:g} m from where the UAV is. The default registers each frame to its most\n"
                        f"similar training frames and places it by a camera model fitted in flight: on the black\n"
                        f"truth. The live flight filters those fixes frame to frame.",
             transform=key.transAxes, va="top", fontsize=9.5, color="0.25")
    fig.suptitle(f"skyloc demo: a UAV learns the ground with GPS on the way out, loses GPS at the turn and flies "
                 f"home ({len(truth)} frames) on its camera alone", fontsize=12)
    fig.subplots_adjust(left=0.06, right=0.98, top=0.93, bottom=0.06)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
