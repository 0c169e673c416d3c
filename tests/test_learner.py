import hashlib
import os
from pathlib import Path

import numpy as np
import pytest

from skyloc import mapstore
from skyloc.config import Config
from skyloc.errors import SkylocError
from skyloc.evaluate import evaluate, format_table, plot
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser

from conftest import ANCHOR, drawn, geodetic_distance, results_arrays, write_line_flight


def config(kind: str = "svr", search: str = "histogram") -> Config:
    c = Config()
    c.estimator.kind, c.search.method = kind, search
    c.estimator.refine = False  # these tests are of the estimators themselves, not of registration
    return c


def test_learn_closes_sub_maps_and_stores_models(tmp_path, line_flight, describer):
    train, _ = line_flight
    c = config()
    c.submap.length_m = 95.0
    report = learn(read_manifest(train), tmp_path / "map", c, describer, progress=False)
    manifest = mapstore.read_manifest(tmp_path / "map")
    assert report.frames_used == 100 and abs(report.path_length_m - 990) < 1
    # a sub-map closes on the frame 100 m from its first (11 frames); the last frame closes at the end of the flight
    assert [s.n_frames for s in manifest.submaps] == [11] * 9 + [1]
    assert manifest.submaps[0].keyframes == [0, 5, 10]
    sub = mapstore.load_submap(tmp_path / "map", manifest.submaps[0])
    assert sub.features.shape == (44, 48) and sub.keyframe_histograms.shape == (12, 1440)  # at every quarter turn
    np.testing.assert_array_equal(sub.rotations, [0] * 11 + [90] * 11 + [180] * 11 + [270] * 11)
    np.testing.assert_allclose(sub.positions[11:22], sub.positions[:11])
    assert {"support", "dual", "intercept", "centre", "gamma"} <= set(sub.model)
    assert len(report.train_ms) == 10 and all(ms > 0 for ms in report.train_ms)  # how fast: benchmarks/, trains_in_flight


@pytest.mark.parametrize("kind, search", [("svr", "histogram"), ("svr", "cnn"), ("nearest", "histogram")])
def test_localises_held_out_frames(tmp_path, line_flight, describer, kind, search, figures):
    train, test = line_flight
    learn(read_manifest(train), tmp_path / "map", config(kind, search), describer, progress=False)
    localiser = Localiser(tmp_path / "map", describer)
    results = evaluate(localiser, read_manifest(test), progress=False)
    assert results["n"] == 15
    assert results["error_m"]["median"] < 10.0  # test frames lie 5 m from the nearest training frame
    if kind == "svr":  # test frames near a sub-map's ends can match the neighbour's keyframe just as well
        assert results["submap_accuracy"] >= (0.8 if search == "histogram" else 0.6)
    row = format_table([(kind, results)]).splitlines()[-1].split()
    assert row[:2] == [kind, "15"] and f"{results['error_m']['mean']:.1f}" in row
    assert f"{results['error_m']['median']:.1f}" in row
    plot(localiser, results, tmp_path / "p.png")
    truth, estimate = results_arrays(results)
    fig = figures[-1]
    assert drawn(fig, truth) and drawn(fig, estimate)  # what is drawn is the evaluated positions
    lines = [drawn(fig, s.track) for s in localiser.submaps]
    assert all(lines) and len({tuple(found[0].get_color()) for found in lines[:2]}) == 2  # a colour per sub-map
    frame = read_manifest(test).frames[3]  # flown at 215 m east, 0 m north of the anchor
    e = localiser.localise_file(frame.path)
    metres = geodetic_distance(e.lat, e.lon, e.alt, frame.lat, frame.lon, frame.alt)
    assert metres == pytest.approx(np.linalg.norm(e.enu - [215.0, 0.0, 0.0]), abs=0.05)  # lat/lon say what enu says
    assert metres < 25.0  # measured ≤ 11.3 m; lat and lon swapped or a wrong anchor put it hundreds of metres off


def test_single_model_is_the_weaker_baseline_on_a_long_line(tmp_path, line_flight, describer):
    """One SVR set over 1 km cannot follow the whole line (C = 100 bounds each dual coefficient): the papers' finding."""
    train, test = line_flight
    errors = {}
    for kind in ("svr", "single"):
        learn(read_manifest(train), tmp_path / kind, config(kind), describer, progress=False)
        results = evaluate(Localiser(tmp_path / kind, describer), read_manifest(test), progress=False)
        assert results["submap_accuracy"] is None or kind == "svr"
        errors[kind] = results["error_m"]["mean"]
    assert errors["svr"] < errors["single"] / 3


def test_learning_turned_frames_finds_the_way_home(tmp_path, describer):
    """Flying back over the outbound track the view is turned 180°: learning frames turned too recovers it."""
    train = write_line_flight(tmp_path, [10.0 * i for i in range(100)], "train.csv")
    home = read_manifest(write_line_flight(tmp_path, [10.0 * i + 5 for i in range(98, 0, -7)], "home.csv", westward=True))
    errors = {}
    for rotations in ((0,), (0, 180)):
        c = config()
        c.descriptor.learn_rotations = rotations
        learn(read_manifest(train), tmp_path / str(rotations), c, describer, progress=False)
        errors[rotations] = evaluate(Localiser(tmp_path / str(rotations), describer), home, progress=False)["error_m"]
    assert errors[(0, 180)]["median"] < 10.0
    assert errors[(0,)]["median"] > 3 * errors[(0, 180)]["median"]


def file_hashes(map_dir: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in (map_dir / "submaps").iterdir()}


def test_learning_again_appends_and_never_retrains(tmp_path, describer):
    texture_flight = write_line_flight(tmp_path, [10.0 * i for i in range(50)], "a.csv")
    second = write_line_flight(tmp_path, [10.0 * i for i in range(50, 100)], "b.csv")
    learn(read_manifest(texture_flight), tmp_path / "map", config(), describer, progress=False)
    before = file_hashes(tmp_path / "map")
    report = learn(read_manifest(second), tmp_path / "map", config(), describer, progress=False)
    after = file_hashes(tmp_path / "map")
    assert all(after[name] == h for name, h in before.items())
    assert report.new_submaps[0].id == len(before)
    manifest = mapstore.read_manifest(tmp_path / "map")
    assert len(manifest.flights) == 2
    np.testing.assert_allclose(mapstore.load_submap(tmp_path / "map", manifest.submaps[-1]).positions[-1, 0], 990, atol=0.5)


def test_appending_with_another_estimator_is_refused(tmp_path, line_flight, describer):
    train, _ = line_flight
    learn(read_manifest(train), tmp_path / "map", config("svr"), describer, progress=False)
    with pytest.raises(SkylocError, match="learnt with estimator"):
        learn(read_manifest(train), tmp_path / "map", config("nearest"), describer, progress=False)


def test_bad_frame_is_skipped_and_counted(tmp_path, line_flight, describer):
    train, _ = line_flight
    flight = read_manifest(train)
    flight.frames[5].path.write_bytes(b"not an image at all")
    report = learn(flight, tmp_path / "map", config(), describer, progress=False)
    assert report.frames_used == 99
    assert report.skipped[0][0] == flight.frames[5].path.name


def test_flight_with_no_readable_frame_is_an_error(tmp_path, line_flight, describer):
    train, _ = line_flight
    flight = read_manifest(train)
    flight.frames = flight.frames[:3]
    for f in flight.frames:
        f.path.write_bytes(b"")
    with pytest.raises(SkylocError, match="no frame"):
        learn(flight, tmp_path / "map", config(), describer, progress=False)


def test_crash_mid_learn_leaves_a_map_with_every_closed_sub_map(tmp_path, line_flight, describer, monkeypatch):
    train, _ = line_flight
    real_replace, calls = os.replace, []

    def crashing_replace(src, dst):
        calls.append(dst)
        if len(calls) == 9:  # sub-map 0: npz + manifest, … — die while writing sub-map 4's manifest
            raise KeyboardInterrupt
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", crashing_replace)
    with pytest.raises(KeyboardInterrupt):
        learn(read_manifest(train), tmp_path / "map", config(), describer, progress=False)
    monkeypatch.setattr(os, "replace", real_replace)
    manifest = mapstore.read_manifest(tmp_path / "map")
    assert [s.id for s in manifest.submaps] == [0, 1, 2, 3]
    assert not [p for p in (tmp_path / "map").rglob("*.tmp")]
    Localiser(tmp_path / "map", describer).localise_file(read_manifest(train).frames[0].path)
    learn(read_manifest(train), tmp_path / "map", config(), describer, progress=False)  # and learning goes on


def test_corrupted_model_file_is_reported(tmp_path, line_flight, describer):
    train, _ = line_flight
    learn(read_manifest(train), tmp_path / "map", config(), describer, progress=False)
    victim = tmp_path / "map" / "submaps" / "000002.npz"
    victim.write_bytes(victim.read_bytes()[:-10])
    with pytest.raises(SkylocError, match="000002.npz.*hash"):
        Localiser(tmp_path / "map", describer)


def test_not_a_map(tmp_path):
    with pytest.raises(SkylocError, match="not a skyloc map"):
        Localiser(tmp_path)


def test_a_map_of_another_backbone_is_refused(tmp_path, line_flight, describer):
    """Features of two backbones are not comparable: a localiser with another backbone must not open the map."""
    from skyloc.describe import Describer

    from conftest import TinyBackbone

    learn(read_manifest(line_flight[0]), tmp_path / "map", config(), describer, progress=False)
    other = Describer(TinyBackbone(name="tiny-other"))
    with pytest.raises(SkylocError, match="learnt with backbone tiny, not tiny-other"):
        Localiser(tmp_path / "map", other)



def jittered_line_flight(folder: Path, xs: list[float], name: str, jitter_m: float, seed: int) -> Path:
    """Frames along a line whose views wander `jitter_m` (std) off their GPS positions, as a camera's attitude
    jitter moves a video frame's view (1° at 80 m: 1.4 m) while the GPS says where the UAV is."""
    views = np.asarray(xs) + np.random.default_rng(seed).normal(0.0, jitter_m, len(xs))
    path = write_line_flight(folder, list(views), name)
    lines = path.read_text().splitlines()
    fixed = [lines[0]]
    for line, x in zip(lines[1:], xs):
        file, _, _, _, time = line.split(",")
        lat, lon, alt = ANCHOR.to_geodetic(np.array([x, 0.0, 0.0]))
        fixed.append(f"{file},{lat:.9f},{lon:.9f},{alt:.3f},{time}")
    path.write_text("\n".join(fixed) + "\n")
    return path


def test_min_spacing_learns_frames_apart_and_places_the_way_home(tmp_path, describer):
    """Video-rate frames 1 m apart, their views jittered by 1.5 m: learnt all, each frame's pixel → ground factor
    (the similarity placement) comes from baselines drowned in the jitter and the way home (5 m to the side) is
    placed wrong; learnt 10 m apart (every tenth frame, the others counted) the registrations place it. (The
    camera placement fits each frame's attitude and places it either way: 0.4 m with every frame, 1.1 m 10 m
    apart.)"""
    train = jittered_line_flight(tmp_path, [float(x) for x in range(0, 200)], "train.csv", 1.5, seed=1)
    home = read_manifest(write_line_flight(tmp_path, [10.0 * i + 5 for i in range(18, 1, -2)], "home.csv",
                                           westward=True, north=5))
    errors, reports = {}, {}
    for spacing in (0.0, 10.0):
        c = Config()
        c.submap.min_spacing_m = spacing
        c.estimator.placement = "similarity"
        reports[spacing] = learn(read_manifest(train), tmp_path / f"m{spacing:g}", c, describer, progress=False)
        result = evaluate(Localiser(tmp_path / f"m{spacing:g}", describer), home, progress=False)
        errors[spacing] = result["error_m"]["median"]
    assert (reports[0.0].frames_used, reports[0.0].too_close) == (200, 0)
    assert reports[10.0].frames_used + reports[10.0].too_close == 200 and reports[10.0].frames_used <= 21
    track = np.concatenate([s.track for s in Localiser(tmp_path / "m10", describer).submaps])
    assert np.linalg.norm(np.diff(track[:, :2], axis=0), axis=1).min() >= 10.0
    assert errors[10.0] < 2.5 and errors[0.0] > 2 * errors[10.0], errors


@pytest.mark.parametrize("height, share, expected", [(1350.0, 0.4, 0.4 * 1350.0 / 0.866), (80.0, 0.4, 100.0),
                                                     (1350.0, 0.0, 100.0)])
def test_sub_maps_of_a_high_flight_span_a_share_of_its_footprint(height, share, expected):
    """Once the height above the ground is fitted, the next sub-maps along the track span at least
    `submap.footprints` footprint widths (height / focal length in image widths; 60° of view: 0.866): at 1,350 m
    0.4 × 1,559 m; at 80 m (a 92 m footprint) and with the share 0, `length_m` (100 m)."""
    from types import SimpleNamespace

    from skyloc.learner import Learner
    from skyloc.submap import Segmenter

    config = Config()
    config.submap.footprints = share
    learner = SimpleNamespace(config=config, _posing=SimpleNamespace(heights=[height] * 5),
                              segmenter=Segmenter(100.0, 5))
    Learner._lengthen(learner, np.array([0.866, 0.866, np.nan]))
    assert learner.segmenter.length_m == pytest.approx(expected)
