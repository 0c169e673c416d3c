"""`skyloc fly` on a replayed out-and-back flight: learn out with GPS, lose it at the turn, fly home on vision."""

import csv
import gc
import json
import threading
import time

import numpy as np
import pytest
from live_helpers import nearest_training_m, out_and_back, small_config

from skyloc import mapstore
from skyloc.cli import main
from skyloc.errors import SkylocError
from skyloc.io.source import Fix, LiveFrame, ManifestSource
from skyloc.live.fly import FlyOptions, FrameQueue, fly, parse_gps_loss
from skyloc.live.outputs import COLUMNS, Track


def rows_of(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture
def flight(tmp_path):
    return out_and_back(tmp_path)


def test_fly_learns_out_and_localises_home_better_than_trivial_answers(tmp_path, flight, describer):
    report = fly(ManifestSource(flight), tmp_path / "map", tmp_path / "out", small_config(),
                 FlyOptions(gps_loss=(40, None), status=False), describer)
    assert (report.frames, report.learnt, report.localised, report.no_map) == (80, 40, 40, 0)
    assert report.drops == {"learn": 0, "localise": 0}
    assert [(t.time, t.good, t.reason) for t in report.transitions] == [(1040.0, False, "no fix")]
    manifest = mapstore.read_manifest(tmp_path / "map")
    assert report.new_submaps == len(manifest.submaps) >= 5 and manifest.flights[-1]["live"]
    assert sum(s.n_frames for s in manifest.submaps) == 40
    rows = rows_of(tmp_path / "out" / "positions.csv")
    assert list(rows[0]) == COLUMNS and len(rows) == 80
    assert [r["state"] for r in rows] == ["learn"] * 40 + ["localise"] * 40
    assert rows[40]["gps"] == "lost: no fix" and all(r["submap"] != "" for r in rows[40:])
    back = rows[40:]
    error = np.array([float(r["error_m"]) for r in back])
    truth = np.array([[float(r["true_lat"]), float(r["true_lon"])] for r in back])
    m_per_deg = np.array([111_320.0, 111_320.0 * np.cos(np.radians(46.0))])
    centre = np.linalg.norm((truth - truth.mean(0)) * m_per_deg, axis=1)  # the track centre as the answer
    first = np.linalg.norm((truth - truth[0]) * m_per_deg, axis=1)  # the first frame as the answer
    assert np.median(error) < 0.5 * nearest_training_m()  # the return leg is 5 m aside: the nearest frame 7.1 m
    assert np.median(error) < 0.2 * min(np.median(centre), np.median(first))
    assert np.mean(report.errors_m) <= np.mean(report.raw_errors_m) + 0.5  # filtering does not hurt
    # on the mapped ground (measured: confidence 1.0 throughout); where they fall: test_sequence.py's outside test
    assert all(0 <= float(r["confidence"]) <= 1 for r in back) and not any(r["outside_map"] == "1" for r in back)
    track = json.loads((tmp_path / "out" / "track.geojson").read_text())
    names = [f["properties"]["name"] for f in track["features"]]
    assert track["type"] == "FeatureCollection" and {"estimated track", "truth", "GPS lost: no fix"} <= set(names)
    line = track["features"][names.index("estimated track")]["geometry"]["coordinates"]
    assert len(line) == 80 and line[0][:2] == pytest.approx([7.0, 46.0])  # [lon, lat, alt] (RFC 7946)
    assert "error filtered" in report.summary()


def test_fly_uses_an_existing_map_and_resumes_without_redoing_rows(tmp_path, flight, describer):
    options = FlyOptions(gps_loss=(40, None), status=False)
    fly(ManifestSource(flight), tmp_path / "map", tmp_path / "out", small_config(), options, describer)
    before = mapstore.read_manifest(tmp_path / "map")
    again = fly(ManifestSource(flight), tmp_path / "map", tmp_path / "out", small_config(), options, describer)
    assert again.resumed == 80 and again.learnt == 0 and again.new_submaps == 0
    assert len(rows_of(tmp_path / "out" / "positions.csv")) == 80
    assert len(mapstore.read_manifest(tmp_path / "map").submaps) == len(before.submaps)
    # a new output folder over the same map: no learning (its frames are in the map), every frame localised
    other = fly(ManifestSource(flight), tmp_path / "map", tmp_path / "out2", small_config(),
                FlyOptions(gps_loss=(0, None), status=False), describer)
    assert other.localised == 80 and other.no_map == 0 and np.median(other.errors_m) < 10.0


def test_gps_loss_window_regains_and_learns_again(tmp_path, flight, describer):
    report = fly(ManifestSource(flight), tmp_path / "map", tmp_path / "out", small_config(),
                 FlyOptions(gps_loss=(20, 30), status=False), describer)
    states = [r["state"] for r in rows_of(tmp_path / "out" / "positions.csv")]
    # lost for 10 s; regained after 3 good fixes in a row (the third one is good again)
    assert states[:20] == ["learn"] * 20 and states[20:32] == ["localise"] * 12 and states[32:] == ["learn"] * 48
    assert [t.good for t in report.transitions] == [False, True]


def test_realtime_replay_keeps_pace(tmp_path, describer):
    path = out_and_back(tmp_path, length=12, step=1.0)  # 20 m/s at 20 frames/s
    text = path.read_text().splitlines()
    rows = [text[0]] + [",".join(line.split(",")[:4] + [f"{i * 0.05:.2f}"]) for i, line in enumerate(text[1:])]
    path.write_text("\n".join(rows) + "\n")  # 20 frames/s
    t0 = time.monotonic()
    report = fly(ManifestSource(path), tmp_path / "map", tmp_path / "out", small_config(),
                 FlyOptions(speed="realtime", gps_loss=(0.6, None), status=False), describer)
    assert time.monotonic() - t0 >= 23 * 0.05
    # every frame is used or dropped once (a loaded machine may drop some: counted, never lost silently);
    # frames 1 m apart: most are too close to the last learnt one to be learnt (counted too)
    assert report.learnt + report.too_close + report.drops["learn"] == 12
    assert report.too_close + report.drops["learn"] >= 6  # a frame dropped under load is not looked at
    assert report.localised + report.no_map + report.drops["localise"] == 12


def test_overload_drops_oldest_learning_frame_first_never_newest_localisation():
    q = FrameQueue(3, block=False)
    for item, learning in (("l1", True), ("v1", False), ("l2", True)):
        q.put(item, learning)
    q.put("v2", False)  # full: the oldest learning frame goes
    q.put("v3", False)  # then the next learning frame
    q.put("v4", False)  # no learning frame left: the oldest localisation frame
    assert [i for i, _ in q.items] == ["v2", "v3", "v4"]
    assert q.drops == {"learn": 2, "localise": 1}
    got = []
    while len(q):
        got.append(q.get(0.01)[0])
    assert got == ["v2", "v3", "v4"] and q.unfinished == 3


def test_blocking_queue_waits_instead_of_dropping():
    q = FrameQueue(1, block=True)
    q.put("a", True)
    threading.Timer(0.2, lambda: q.get(0.01)).start()
    t0 = time.monotonic()
    q.put("b", True)
    assert time.monotonic() - t0 >= 0.15 and q.drops == {"learn": 0, "localise": 0}


def test_parse_gps_loss():
    assert parse_gps_loss("30") == (30.0, None) and parse_gps_loss("30:45.5") == (30.0, 45.5)
    for bad in ("x", "30:20", "1:2:3"):
        with pytest.raises(SkylocError, match="--gps-loss"):
            parse_gps_loss(bad)


def test_fly_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["fly", str(tmp_path / "none.csv"), "--map", str(tmp_path / "m"), "--quiet"]) == 2
    assert "none.csv: no such file or folder" in capsys.readouterr().err
    (tmp_path / "notes.txt").write_text("x")
    assert main(["fly", str(tmp_path / "notes.txt"), "--map", str(tmp_path / "m"), "--quiet"]) == 2
    assert "not a manifest" in capsys.readouterr().err


def test_frames_without_gps_before_any_map_are_counted(tmp_path, flight, describer):
    report = fly(ManifestSource(flight), tmp_path / "map", tmp_path / "out", small_config(),
                 FlyOptions(gps_loss=(0, 5), status=False), describer)
    assert report.no_map == 7 and report.learnt == 73  # 5 s lost, then 2 good fixes before the third regains


def test_live_frame_sources_with_arrays(tmp_path, describer):
    """A source handing decoded arrays (bags, video, cameras) works like one handing files."""
    from skyloc.io.image import load_image

    rows = list(ManifestSource(out_and_back(tmp_path)).frames())

    frozen = []

    class Arrays:
        description, altitude_datum = "arrays", "unknown"

        def frames(self):
            frozen.append(gc.get_freeze_count())
            for f in rows:
                fix = Fix(f.fix.lat, f.fix.lon, f.fix.alt, f.time)
                yield LiveFrame(f.time, f.name, fix if f.time < 1040 else None, image=load_image(f.path), truth=fix)

    report = fly(Arrays(), tmp_path / "map", tmp_path / "out", small_config(), FlyOptions(status=False), describer)
    assert report.localised == 40 and np.median(report.errors_m) < 10.0
    # what was loaded before the flight is out of the cyclic collector's way while it flies, and back after it
    assert frozen[0] > 0 and gc.get_freeze_count() == 0


def test_a_learning_failure_stops_the_flight_with_its_error(tmp_path, flight, describer):
    fly(ManifestSource(flight), tmp_path / "map", tmp_path / "out", small_config(),
        FlyOptions(gps_loss=(20, None), status=False), describer)
    (tmp_path / "second").mkdir()
    other = out_and_back(tmp_path / "second", length=10)
    source = ManifestSource(other)
    source.altitude_datum = "takeoff"  # the map was learnt from "unknown" altitudes: fine; make it conflict
    mapstore_manifest = mapstore.read_manifest(tmp_path / "map")
    mapstore_manifest.altitude_datum = "msl"
    mapstore.write_manifest(tmp_path / "map", mapstore_manifest)
    with pytest.raises(SkylocError, match="map altitudes are msl, the flight's are takeoff"):
        fly(source, tmp_path / "map", tmp_path / "out2", small_config(), FlyOptions(status=False), describer)


def test_frames_too_close_are_counted_not_learnt_and_not_learnt_again_on_restart(tmp_path, describer):
    path = out_and_back(tmp_path, length=40, step=4.0)  # frames 4 m apart: every other one is learnt (8 m)
    config = small_config()
    config.submap.min_spacing_m = 6.0
    options = FlyOptions(gps_loss=(40, None), status=False)
    report = fly(ManifestSource(path), tmp_path / "map", tmp_path / "out", config, options, describer)
    assert (report.learnt, report.too_close) == (20, 20)
    manifest = mapstore.read_manifest(tmp_path / "map")
    assert sorted(n for s in manifest.submaps for n in s.frames) == [f"out_{i:04d}.jpg" for i in range(0, 40, 2)]
    assert manifest.flights[-1]["too_close"] == 20
    rows = rows_of(tmp_path / "out" / "positions.csv")
    assert [r["state"] for r in rows] == ["learn"] * 40 + ["localise"] * 40  # every frame still written
    assert np.median(report.errors_m) < 10.0
    again = fly(ManifestSource(path), tmp_path / "map", tmp_path / "out", config, options, describer)
    # the frames after the last learnt one are offered again: too close to it, they stay unlearnt
    assert again.learnt == again.new_submaps == 0 and again.resumed + again.too_close == 80 and again.too_close <= 1


def test_track_geojson_from_written_rows_and_from_the_csv_read_back_agree():
    written = [{"time": 1.0, "file": "a", "state": "learn", "lat": 46.0, "lon": 7.0, "alt": 500.0, "gps": "",
                "true_lat": 46.0, "true_lon": 7.0, "true_alt": 500.0},
               {"time": 2.0, "file": "b", "state": "localise", "lat": 46.0001, "lon": 7.0002, "alt": 501.5,
                "gps": "lost: no fix", "true_lat": 46.0001, "true_lon": 7.0001, "true_alt": 500.0},
               {"time": 3.0, "file": "c", "state": "localise", "lat": None, "lon": None, "alt": None, "gps": ""}]
    track, back = Track(), Track()
    for row in written:
        track.add(row)
        back.add({k: "" if v is None else str(v) for k, v in row.items()})  # as csv.DictReader gives it
    data = json.loads(track.geojson())
    assert track.geojson() == back.geojson() and data["type"] == "FeatureCollection"
    features = {f["properties"]["name"]: f for f in data["features"]}
    assert features["estimated track"]["geometry"]["coordinates"] == [[7.0, 46.0, 500.0], [7.0002, 46.0001, 501.5]]
    assert features["truth"]["geometry"]["coordinates"][1] == [7.0001, 46.0001, 500.0]
    assert features["vision fixes"]["geometry"] == {"type": "MultiPoint", "coordinates": [[7.0002, 46.0001, 501.5]]}
    assert features["GPS lost: no fix"]["properties"]["time"] == "2.0"


def test_geojson_is_rewritten_rarely_enough_to_stay_a_small_share(tmp_path, flight, describer):
    """With no minimum interval the GeoJSON is rebuilt at every frame when its share may be all the time, and
    once when its share is next to nothing (the interval it earns is then longer than the flight)."""
    writes = {}
    for share in (1.0, 1e-9):
        report = fly(ManifestSource(flight), tmp_path / "map", tmp_path / f"out{share}", small_config(),
                     FlyOptions(gps_loss=(40, None), status=False, geojson_every_s=0.0, geojson_share=share),
                     describer)
        writes[share] = len(report.stage_ms["geojson"])
        assert json.loads((tmp_path / f"out{share}" / "track.geojson").read_text())["features"]
    # (not while the last write is still going: how often depends on the machine's speed, see bench_live.py)
    assert writes[1e-9] == 1 and writes[1.0] >= 2
    assert {"wait", "load", "describe", "search", "refine", "estimate", "filter", "write"} <= set(report.stage_ms)
    assert all(len(report.stage_ms[k]) == report.localised for k in ("describe", "write"))


def test_keypoint_contrast_equalisation_is_safe_on_several_threads():
    """fly detects keypoints on the learning thread and the main thread at once: OpenCV's CLAHE object is not
    thread-safe, so `skyloc.registration.register.equalise` must give every thread the same as one thread alone."""
    import cv2

    from skyloc.registration import register

    rng = np.random.default_rng(0)
    images = [cv2.GaussianBlur(rng.integers(0, 255, (192, 256), dtype=np.uint8), (0, 0), s) for s in (1, 3)]
    alone = [register.equalise(i) for i in images]
    wrong = [0, 0]

    def equalise(k):
        for _ in range(300):
            wrong[k] += not np.array_equal(register.equalise(images[k]), alone[k])

    threads = [threading.Thread(target=equalise, args=(k,)) for k in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert wrong == [0, 0]
