"""A shortened `skyloc demo`: the generated world, an out-and-back flight, learning and localising, the table."""

from pathlib import Path

import pytest

from skyloc.cli import main
from skyloc.sim.world import generate_world


@pytest.mark.slow
def test_quick_demo_runs_end_to_end(tmp_path: Path, capsys, monkeypatch):
    monkeypatch.setenv("SKYLOC_CACHE", str(tmp_path / "cache"))
    assert main(["demo", "--out", str(tmp_path / "demo"), "--quick", "--quiet"]) == 0
    out = capsys.readouterr().out
    for method in ("svr-multiple/cnn", "svr-multiple/histogram", "single", "nearest"):
        assert method in out
    assert (tmp_path / "demo" / "demo.png").stat().st_size > 10_000
    assert list((tmp_path / "cache").glob("world-*.tif"))


def test_demo_learns_on_the_way_out_and_localises_on_the_way_back(tmp_path: Path):
    """On a small world: the return leg's frames are localised, with SVR-multiple far better than chance."""
    from skyloc.demo import compare_methods, demo_flight
    from skyloc.sim.simulate import simulate
    from skyloc.io.sources import read_manifest

    world = generate_world(tmp_path / "world.tif", size_px=(1400, 700), gsd_m=0.5)
    config = demo_flight(quick=True)
    report = simulate(world, tmp_path / "flight", config, progress=False)
    out, back = read_manifest(report.leg_csvs["out"]), read_manifest(report.leg_csvs["back"])
    assert len(out.frames) > 10 and len(back.frames) > 10
    results, _ = compare_methods(out, back, tmp_path, progress=False)
    assert set(results) == {"svr-multiple/cnn", "svr-multiple/histogram", "single", "nearest", "svr-multiple/cnn+refine"}
    path = results["nearest"]["path_length_m"]
    assert results["svr-multiple/cnn"]["error_m"]["median"] < path / 10
