"""A shortened `skyloc demo`: the generated world, an out-and-back flight, learning and localising, the table.

The return leg is flown 15 m to the side of the learnt track with the heading reversed. Each test computes the
trivial answers on the same frames (always the centre of the outbound track, always its first frame) and
asserts the method beats them by a margin set from the measured figure given beside it.
"""

from pathlib import Path

import numpy as np
import pytest

from skyloc.cli import main
from skyloc.sim.world import generate_world

from conftest import drawn, trivial_errors


def leg_enu(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """ENU of the outbound and return legs a simulation wrote, anchored at the first outbound frame (as a map is)."""
    from skyloc.flight import Anchor, flight_enu
    from skyloc.io.sources import read_manifest

    out, back = read_manifest(folder / "out.csv"), read_manifest(folder / "back.csv")
    first = out.frames[0]
    anchor = Anchor(first.lat, first.lon, first.alt)
    return flight_enu(out, anchor), flight_enu(back, anchor)


def table_rows(text: str) -> dict[str, list[str]]:
    """The demo's table as {method: cells}."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("method"))
    rows = {}
    for line in lines[start + 2:]:
        if not line.strip():
            break
        cells = line.split()
        rows[cells[0]] = cells
    return rows


@pytest.mark.slow
def test_quick_demo_runs_end_to_end(tmp_path: Path, capsys, monkeypatch, figures):
    monkeypatch.setenv("SKYLOC_CACHE", str(tmp_path / "cache"))
    assert main(["demo", "--out", str(tmp_path / "demo"), "--quick", "--quiet"]) == 0
    rows = table_rows(capsys.readouterr().out)
    assert {"svr-multiple/cnn", "svr-multiple/histogram", "single", "nearest"} <= set(rows)
    outbound, back = leg_enu(tmp_path / "demo" / "flight")
    trivial = trivial_errors(back, outbound)
    mean = {name: float(cells[3]) for name, cells in rows.items()}
    assert all(int(cells[1]) == len(back) for cells in rows.values())
    assert mean["svr-multiple/cnn"] < 0.3 * trivial["centre"].mean(), (mean, trivial["centre"].mean())
    assert mean["svr-multiple/cnn"] < 0.15 * trivial["first"].mean()
    assert mean["svr-multiple/cnn"] < 0.85 * mean["single"]  # measured 35.7 vs 146.4 m: the papers' finding
    # the plot shows the return leg's truth and the estimates whose mean error the table gives
    fig = figures[-1]
    truth_lines = drawn(fig, back)
    assert truth_lines
    estimates = [line.get_xydata() for ax in fig.axes for line in ax.lines
                 if len(line.get_xydata()) == len(back) and line not in truth_lines]
    errors = [np.linalg.norm(e - back[:, :2], axis=1).mean() for e in estimates]
    assert any(abs(e - mean["svr-multiple/cnn"]) < 0.5 for e in errors)
    live = "fly:svr-multiple/cnn+sequence"  # the live flight through fly, filtered
    assert live in rows and mean[live] < 0.3 * trivial["centre"].mean()
    prior = "prior:from-take-off"  # the way home on a prior map of the world's raster, GPS never seen
    assert prior in rows and float(rows[prior][4]) < 0.05 * np.median(trivial["centre"])  # median; measured 1.0 m
    assert list((tmp_path / "cache").glob("world-*.tif"))


def test_demo_learns_on_the_way_out_and_localises_on_the_way_back(tmp_path: Path):
    """On a small world: the return leg's frames are localised far better than the trivial answers, SVR-multiple
    beats SVR-single, and refinement by registration moves frames off the learnt track, onto the truth."""
    from skyloc.demo import compare_methods, demo_flight
    from skyloc.io.sources import read_manifest
    from skyloc.sim.simulate import simulate

    world = generate_world(tmp_path / "world.tif", size_px=(1400, 700), gsd_m=0.5)
    config = demo_flight(quick=True)
    report = simulate(world, tmp_path / "flight", config, progress=False)
    out, back = read_manifest(report.leg_csvs["out"]), read_manifest(report.leg_csvs["back"])
    assert len(out.frames) > 10 and len(back.frames) > 10
    results, _ = compare_methods(out, back, tmp_path, progress=False)
    assert set(results) == {"svr-multiple/cnn", "svr-multiple/histogram", "single", "nearest", "svr-multiple/cnn+refine"}
    outbound, truth = leg_enu(tmp_path / "flight")
    trivial = trivial_errors(truth, outbound)
    svr, refined = results["svr-multiple/cnn"]["error_m"], results["svr-multiple/cnn+refine"]
    # measured (29 return frames): mean 21.6 m; the track's centre 142.7 m, its first frame 264.4 m; single 33.6 m
    assert svr["mean"] < 0.3 * trivial["centre"].mean()
    assert svr["mean"] < 0.15 * trivial["first"].mean()
    assert svr["mean"] < 0.85 * results["single"]["error_m"]["mean"]
    # measured: 86 % of the frames register; median 2.1 m with refinement, 18.4 m without (the leg is 15 m aside)
    assert refined["refined_share"] > 0.5
    assert refined["error_m"]["median"] < 0.5 * svr["median"]
    assert refined["error_m"]["median"] < 0.5 * config.lateral_offset_m


def test_demo_live_flight_learns_out_and_flies_home_through_fly(tmp_path: Path, describer):
    """The live part of the demo: one `fly` over the whole flight, GPS cut at the turn, the filtered row."""
    import numpy as np

    from skyloc.demo import demo_flight, fly_flight
    from skyloc.evaluate import format_table, plot
    from skyloc.io.sources import read_manifest
    from skyloc.sim.simulate import simulate

    world = generate_world(tmp_path / "world.tif", size_px=(1400, 700), gsd_m=0.5)
    sim = simulate(world, tmp_path / "flight", demo_flight(quick=True), progress=False)
    back = read_manifest(sim.leg_csvs["back"])
    report, result, localiser = fly_flight(sim.csv, back, tmp_path, describer, progress=False)
    assert report.localised == result["n"] == len(back.frames) and report.drops == {"learn": 0, "localise": 0}
    assert [t.good for t in report.transitions] == [False]
    truth = np.array([f["truth"] for f in result["frames"]])
    centre = np.linalg.norm(truth - truth.mean(0), axis=1)
    assert result["error_m"]["median"] < 0.5 * np.median(centre)  # better than answering the track's centre
    assert "live" in format_table([("live", result)])
    assert plot(localiser, result, tmp_path / "p.png", lost_at=truth[0]).stat().st_size > 10_000
