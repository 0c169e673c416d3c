"""The command line: clear one-line errors for bad input, and the whole job end to end on a real flight."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from skyloc.cli import main

from conftest import DATA, colour_pixels, geodetic_distance, need_data, trivial_errors


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "skyloc.cli", *args], capture_output=True, text=True, timeout=600)


def one_line_error(capsys, code: int, *parts: str) -> str:
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.startswith("skyloc: error:") and "\n" not in err and "Traceback" not in err
    for part in parts:
        assert part in err
    return err


def test_missing_flight(tmp_path, capsys):
    code = main(["learn", str(tmp_path / "nope.csv"), "--map", str(tmp_path / "m"), "--quiet"])
    one_line_error(capsys, code, "nope.csv")


def test_manifest_naming_a_missing_file(tmp_path, capsys):
    (tmp_path / "f.csv").write_text("file,lat,lon,alt\nghost.jpg,46.0,7.0,500\n")
    code = main(["learn", str(tmp_path / "f.csv"), "--map", str(tmp_path / "m"), "--quiet"])
    one_line_error(capsys, code, "ghost.jpg")
    assert not (tmp_path / "m" / "manifest.json").exists()


def test_nan_coordinates_are_a_frame_without_fix_skipped_and_counted(tmp_path, capsys, line_flight):
    from skyloc import mapstore

    train, _ = line_flight
    rows = train.read_text().splitlines()
    rows[3] = ",".join(rows[3].split(",")[:1] + ["nan"] + rows[3].split(",")[2:])
    train.write_text("\n".join(rows) + "\n")
    assert main(["learn", str(train), "--map", str(tmp_path / "m"), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "skipped 1 frame(s)" in err and "line 4: no GPS fix" in err and "train_0002.jpg" in err
    assert sum(s.n_frames for s in mapstore.read_manifest(tmp_path / "m").submaps) == 99


def test_empty_flight(tmp_path, capsys):
    (tmp_path / "f.csv").write_text("file,lat,lon,alt\n")
    one_line_error(capsys, main(["learn", str(tmp_path / "f.csv"), "--map", str(tmp_path / "m")]), "no frames")


def test_not_a_map(tmp_path, capsys):
    one_line_error(capsys, main(["localise", str(tmp_path), str(tmp_path / "x.jpg")]), "not a skyloc map")


def test_a_radius_is_a_distance(tmp_path, capsys):
    for command in (["localise", str(tmp_path), str(tmp_path / "x.jpg")], ["evaluate", str(tmp_path), "t.csv"],
                    ["fly", str(tmp_path / "x.csv"), "--map", str(tmp_path / "m")]):
        one_line_error(capsys, main([*command, "--radius", "-5"]), "--radius", "-5")


def test_bad_config(tmp_path, capsys, line_flight):
    (tmp_path / "c.toml").write_text("[estimator]\nkind = 'no-such-estimator'\n")
    code = main(["learn", str(line_flight[0]), "--map", str(tmp_path / "m"), "--config", str(tmp_path / "c.toml")])
    one_line_error(capsys, code, "estimator.kind")


@pytest.mark.slow
def test_brighton_end_to_end(tmp_path):
    """learn on train.csv, localise and evaluate test.csv, through the real command and the real backbone."""
    from skyloc import mapstore
    from skyloc.io.sources import read_manifest

    data = need_data(DATA / "brighton" / "train.csv").parent
    map_dir = tmp_path / "map"
    learnt = run_cli("learn", str(data / "train.csv"), "--map", str(map_dir), "--quiet")
    assert learnt.returncode == 0, learnt.stderr
    assert "learnt 14 frames" in learnt.stdout
    manifest = mapstore.read_manifest(map_dir)
    track = np.concatenate([mapstore.load_submap(map_dir, r).track for r in manifest.submaps])

    out = tmp_path / "pos.csv"
    frames = read_manifest(data / "train.csv").frames + read_manifest(data / "test.csv").frames
    located = run_cli("localise", str(map_dir), *(str(f.path) for f in frames), "--csv", str(out), "--quiet")
    assert located.returncode == 0, located.stderr
    rows = list(csv.DictReader(out.open()))
    assert [r["file"] for r in rows] == [str(f.path) for f in frames]
    metres = np.array([geodetic_distance(float(r["lat"]), float(r["lon"]), float(r["alt"]), f.lat, f.lon, f.alt)
                       for r, f in zip(rows, frames)])
    # a training image is in the map: measured 0.17 m for 13 of 14 (29 m for one the SVRs cannot fit)
    assert np.mean(metres[:14] < 1.0) > 0.8
    truth = np.array([manifest.anchor.to_enu(f.lat, f.lon, f.alt) for f in frames[14:]])
    trivial = trivial_errors(truth, track)
    assert metres[14:].mean() < 0.9 * trivial["centre"].mean()  # measured 20.7 m vs 26.6 m

    metrics, plot = tmp_path / "m.json", tmp_path / "p.png"
    evaluated = run_cli("evaluate", str(map_dir), str(data / "test.csv"), "--json", str(metrics), "--plot", str(plot),
                        "--quiet")
    assert evaluated.returncode == 0, evaluated.stderr
    r = json.loads(metrics.read_text())
    row = next(line for line in evaluated.stdout.splitlines() if line.startswith("svr-multiple/cnn"))
    assert f"{r['error_m']['mean']:.1f}" in row.split() and f"{r['error_m']['median']:.1f}" in row.split()
    assert r["n"] == 4 and r["error_3d_m"]["mean"] == pytest.approx(metres[14:].mean(), abs=0.01)
    # measured: mean 20.7 m; always the track's centre 26.6 m, always the first frame 46.4 m
    assert r["error_m"]["mean"] < 0.9 * trivial["centre"].mean()
    assert r["error_m"]["mean"] < 0.6 * trivial["first"].mean()
    assert r["error_m"]["median"] <= r["error_m"]["p90"] <= r["error_m"]["max"]
    assert 200 < r["path_length_m"] < 300
    assert r["percent_of_path"] == pytest.approx(r["error_3d_m"]["mean"] / r["path_length_m"] * 100)
    assert r["error_m"]["mean"] <= r["error_3d_m"]["mean"] and r["vertical_error_m"]["max"] <= r["error_3d_m"]["max"]
    assert {"describe", "search", "estimate", "total"} <= set(r["ms_per_frame"])
    assert r["config"]["estimator"]["C"] == 100.0
    # the plot draws the estimates (red x: measured 76 px) and each sub-map's track in its tab10 colour at alpha 0.8
    # (measured 1872 and 1673 px; Brighton's third sub-map is one frame, under an estimate)
    import matplotlib

    assert colour_pixels(plot, (1.0, 0.0, 0.0)) > 20
    for i, record in enumerate(manifest.submaps):
        if record.n_frames > 1:
            colour = 0.8 * np.array(matplotlib.colormaps["tab10"](i)[:3]) + 0.2
            assert colour_pixels(plot, tuple(colour)) > 300


@pytest.mark.slow
def test_kill_minus_nine_mid_learn_leaves_a_usable_map(tmp_path):
    """SIGKILL a real `skyloc learn` once sub-maps are on disk: the map opens, verifies and takes more learning."""
    import os
    import signal
    import time

    from skyloc import mapstore
    from skyloc.localiser import Localiser

    from conftest import write_line_flight

    train = write_line_flight(tmp_path, [5.0 * i for i in range(240)], "train.csv")
    map_dir = tmp_path / "map"
    proc = subprocess.Popen([sys.executable, "-m", "skyloc.cli", "learn", str(train), "--map", str(map_dir),
                             "--submap-length", "30", "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        try:
            if len(mapstore.read_manifest(map_dir).submaps) >= 3:
                break
        except Exception:
            pass
        time.sleep(0.05)
    assert proc.poll() is None, "learn finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    manifest = mapstore.read_manifest(map_dir)
    closed = len(manifest.submaps)
    assert closed >= 3
    localiser = Localiser(map_dir)  # every sub-map file is read and checked against its hash
    assert len(localiser.submaps) == closed
    again = run_cli("learn", str(train), "--map", str(map_dir), "--quiet")
    assert again.returncode == 0, again.stderr
    assert len(mapstore.read_manifest(map_dir).submaps) > closed


def test_localise_reports_a_broken_image_and_goes_on(tmp_path, capsys, line_flight):
    train, test = line_flight
    assert main(["learn", str(train), "--map", str(tmp_path / "m"), "--quiet"]) == 0
    good = sorted((train.parent / "images").glob("test_*.jpg"))[0]
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(good.read_bytes()[:2000])
    capsys.readouterr()
    assert main(["localise", str(tmp_path / "m"), str(good), str(broken), "--quiet"]) == 0
    captured = capsys.readouterr()
    rows = list(csv.DictReader(captured.out.splitlines()))
    assert [r["file"] for r in rows] == [str(good)] and rows[0]["submap"] != ""
    assert "broken.jpg" in captured.err and "truncated" in captured.err
    one_line_error(capsys, main(["localise", str(tmp_path / "m"), str(broken), "--quiet"]), "broken.jpg", "truncated")


def test_simulated_flight_loads_in_learn(tmp_path, capsys, describer):
    """`skyloc simulate` writes a manifest that `skyloc learn` reads, true pose columns and all."""
    from skyloc.config import Config
    from skyloc.io.sources import read_manifest
    from skyloc.learner import learn
    from skyloc.sim.world import generate_world

    world = generate_world(tmp_path / "world.tif", size_px=(1000, 600), gsd_m=0.5)
    code = main(["simulate", str(world), "--out", str(tmp_path / "sim"), "--altitude", "60", "--size", "256x192",
                 "--speed", "15", "--ground-alt", "200", "--seed", "4", "--quiet"])
    assert code == 0, capsys.readouterr().err
    assert "wrote" in capsys.readouterr().out
    flight = read_manifest(tmp_path / "sim" / "flight.csv")
    assert len(flight.frames) > 20 and all(abs(f.alt - 260) < 1e-6 for f in flight.frames)
    report = learn(flight, tmp_path / "map", Config(), describer, progress=False)
    assert report.frames_used == len(flight.frames) and not report.skipped


def test_simulate_rejects_a_bad_size(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["simulate", str(tmp_path / "w.tif"), "--out", str(tmp_path / "o"), "--size", "12x"])
    assert info.value.code == 2 and "WIDTHxHEIGHT" in capsys.readouterr().err


def test_learn_help_states_the_real_defaults(capsys):
    from skyloc.config import Config

    with pytest.raises(SystemExit):
        main(["learn", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    c = Config()
    assert f"sub-map search (default {c.search.method})" in text
    assert f"(default {c.estimator.kind}," in text and f"after M metres (default {c.submap.length_m:g})" in text


def test_a_second_learn_is_refused_while_the_map_is_locked(tmp_path, capsys, line_flight):
    """Two `learn` runs never interleave: while one holds the map's lock, another stops with one line."""
    from skyloc import mapstore

    with mapstore.locked(tmp_path / "m"):
        code = main(["learn", str(line_flight[0]), "--map", str(tmp_path / "m"), "--quiet"])
    one_line_error(capsys, code, str(tmp_path / "m"), "being written by another skyloc process")
    assert not (tmp_path / "m" / "manifest.json").exists()


def strict_loads(text: str):
    """json.loads that refuses NaN and infinities (Python's reader takes them; JSON does not)."""
    def refuse(constant: str):
        raise ValueError(f"not JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


def test_evaluate_json_is_strict_json(tmp_path, capsys, line_flight):
    """Unregistered frames have no heading (NaN in memory): null in the file, which a strict parser reads."""
    train, test = line_flight
    assert main(["learn", str(train), "--map", str(tmp_path / "m"), "--no-refine", "--quiet"]) == 0
    out = tmp_path / "metrics.json"
    assert main(["evaluate", str(tmp_path / "m"), str(test), "--json", str(out), "--sequence", "--quiet"]) == 0
    with pytest.raises(ValueError, match="not JSON"):
        strict_loads('{"x": NaN}')
    data = strict_loads(out.read_text())
    assert data["frames"][0]["heading_deg"] is None and data["filtered"]["frames"][0]["heading_deg"] is None
    assert data["n"] == len(data["frames"]) > 0 and data["error_m"]["mean"] > 0
