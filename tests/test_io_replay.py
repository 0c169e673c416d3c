"""Manifest and image-folder replays: rows without a fix are frames without GPS; pacing; cutting GPS."""

import time

import pytest
from test_sources import write_csv, write_jpeg

from skyloc.io.source import FolderSource, LiveFrame, ManifestSource, open_source, paced, with_gps_loss


def test_manifest_replay_keeps_frames_without_fix_and_skips_missing_images(tmp_path):
    for name in ("a.jpg", "b.jpg", "c.jpg"):
        write_jpeg(tmp_path / name)
    path = write_csv(tmp_path / "m.csv", [["a.jpg", 1, 2, 3, 10], ["b.jpg", "nan", "nan", "", 11],
                                          ["gone.jpg", 1, 2, 3, 12], ["c.jpg", 1.5, 2, 3, ""]],
                     ("file", "lat", "lon", "alt", "time"))
    source = open_source(path)
    frames = list(source.frames())
    assert isinstance(source, ManifestSource) and source.skipped == 1
    assert [f.name for f in frames] == ["a.jpg", "b.jpg", "c.jpg"]
    assert frames[0].fix.lat == 1.0 and frames[1].fix is None and frames[1].truth is None
    assert [f.time for f in frames] == [10.0, 11.0, 3.0]  # no time: the row's index a second apart
    assert frames[0].path == tmp_path / "a.jpg" and frames[0].image is None


def test_folder_replay_in_capture_order(tmp_path):
    write_jpeg(tmp_path / "IMG_2.jpg", (41.5, -83.25, 280.5), "2013:06:04 13:37:36")
    write_jpeg(tmp_path / "IMG_1.jpg", (41.6, -83.25, 281.0), "2013:06:04 13:37:35")
    write_jpeg(tmp_path / "nogps.jpg")
    source = open_source(tmp_path)
    frames = list(source.frames())
    assert isinstance(source, FolderSource) and source.altitude_datum == "msl"
    assert [f.name for f in frames] == ["IMG_1.jpg", "IMG_2.jpg"] and frames[1].time - frames[0].time == 1.0
    assert frames[0].fix.lat == pytest.approx(41.6) and frames[0].fix.alt == pytest.approx(281.0)


def frames_at(times):
    return [LiveFrame(t, f"{i}", None) for i, t in enumerate(times)]


def test_paced_replay_follows_recorded_times():
    t0 = time.monotonic()
    arrivals = [time.monotonic() - t0 for _ in paced(frames_at([100.0, 100.1, 100.3]), "realtime")]
    assert arrivals[1] >= 0.09 and arrivals[2] >= 0.29  # never early; how late depends on the machine's load
    t0 = time.monotonic()
    list(paced(frames_at([0.0, 5.0, 10.0]), "max"))
    assert time.monotonic() - t0 < 5.0  # not the recorded 10 s (generous: a loaded machine)


def test_gps_loss_cuts_the_fix_and_keeps_the_truth(tmp_path):
    from skyloc.io.source import Fix

    frames = [LiveFrame(1000.0 + t, f"{t}", Fix(1, 2, 3, 1000.0 + t), truth=Fix(1, 2, 3, 1000.0 + t))
              for t in range(10)]
    cut = list(with_gps_loss(frames, 3, 6))
    assert [f.fix is None for f in cut] == [False] * 3 + [True] * 3 + [False] * 4
    assert all(f.truth is not None for f in cut)
    assert [f.fix is None for f in with_gps_loss(frames, 7)] == [False] * 7 + [True] * 3  # open-ended
