"""Video + DJI .SRT telemetry: both SRT layouts, subsampling, frames without a fix, and a flight flown from video."""

import cv2
import numpy as np
import pytest
from live_helpers import nearest_training_m, out_and_back, small_config

from skyloc.errors import SkylocError
from skyloc.io.image import load_image
from skyloc.io.source import ManifestSource, open_source
from skyloc.io.video import VideoSource, parse_srt
from skyloc.live.fly import FlyOptions, fly

NEW = """1
00:00:00,000 --> 00:00:00,033
<font size="28">FrameCnt: 1, DiffTime: 33ms
2023-05-04 10:20:30.123
[iso: 100] [shutter: 1/1000.0] [fnum: 2.8] [ev: 0] [ct: 5500] [color_md: default] [focal_len: 24.00] [latitude: 46.123456] [longitude: 7.654321] [rel_alt: 80.100 abs_alt: 612.345] </font>

2
00:00:00,033 --> 00:00:00,066
<font size="28">FrameCnt: 2, DiffTime: 33ms
2023-05-04 10:20:30.156
[iso: 100] [latitude: 0.000000] [longitude: 0.000000] [rel_alt: 0.000 abs_alt: 0.000] </font>
"""

OLD = """1
00:00:00,000 --> 00:00:01,000
HOME(7.6500,46.1200) 2017.06.01 12:00:00
GPS(7.654321,46.123456,31) BAROMETER:80.5
ISO:100 Shutter:60 EV:0 Fnum:F2.2
"""

REL_ONLY = """1
00:00:00,000 --> 00:00:01,000
[latitude: 46.1] [longitude: 7.6] [rel_alt: 80.1]
"""


def test_srt_layouts(tmp_path):
    (tmp_path / "new.SRT").write_text(NEW)
    (tmp_path / "old.srt").write_text(OLD)
    (tmp_path / "rel.srt").write_text(REL_ONLY)
    new = parse_srt(tmp_path / "new.SRT")
    assert len(new) == 2 and (new[0].lat, new[0].lon, new[0].alt, new[0].datum) == (46.123456, 7.654321, 612.345, "msl")
    assert new[0].start == 0.0 and new[0].end == pytest.approx(0.033)
    assert new[0].utc == pytest.approx(1683195630.123) and new[1].lat is None  # 0, 0 is no fix
    old = parse_srt(tmp_path / "old.srt")[0]
    assert (old.lat, old.lon, old.alt, old.datum) == (46.123456, 7.654321, 31.0, "msl")
    assert old.utc == pytest.approx(1496318400.0)
    rel = parse_srt(tmp_path / "rel.srt")[0]
    assert (rel.alt, rel.datum) == (80.1, "takeoff")
    (tmp_path / "bad.srt").write_text("hello")
    with pytest.raises(SkylocError, match="bad.srt: no subtitle blocks"):
        parse_srt(tmp_path / "bad.srt")


def write_video(tmp_path, frames, fps=2.0, no_fix=()):
    """An MJPG video of the frames, one per 1/fps s, and its SRT in the current DJI layout."""
    video = tmp_path / "DJI_0001.avi"
    size = load_image(frames[0].path).shape[1::-1]
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    blocks = []
    for i, f in enumerate(frames):
        writer.write(cv2.cvtColor(load_image(f.path), cv2.COLOR_RGB2BGR))
        start, end = i / fps, (i + 1) / fps

        def stamp(t):
            return f"{int(t // 3600):02d}:{int(t // 60 % 60):02d}:{int(t % 60):02d},{int(round(t % 1 * 1000)):03d}"

        lat, lon = (0.0, 0.0) if i in no_fix else (f.fix.lat, f.fix.lon)
        blocks.append(f"{i + 1}\n{stamp(start)} --> {stamp(end)}\n<font size=\"28\">FrameCnt: {i + 1}\n"
                      f"[iso: 100] [latitude: {lat:.7f}] [longitude: {lon:.7f}] "
                      f"[rel_alt: 80.0 abs_alt: {f.fix.alt:.3f}]"
                      f" </font>\n")
    writer.release()
    (tmp_path / "DJI_0001.SRT").write_text("\n".join(blocks))
    return video


def test_video_frames_subsampled_with_their_fix(tmp_path):
    frames = list(ManifestSource(out_and_back(tmp_path, length=5)).frames())
    video = write_video(tmp_path, frames, fps=2.0, no_fix={3})
    source = open_source(video, rate_hz=1.0)
    assert isinstance(source, VideoSource) and source.altitude_datum == "msl"
    got = list(source.frames())
    assert [g.time for g in got] == pytest.approx([0, 1, 2, 3, 4])  # every other video frame
    assert [g.name for g in got] == [f"DJI_0001_{2 * i:06d}" for i in range(5)]
    for g, f in zip(got, frames[::2]):
        assert (g.fix.lat, g.fix.lon) == pytest.approx((f.fix.lat, f.fix.lon))
        assert np.abs(g.image.astype(int) - load_image(f.path)).mean() < 8  # MJPG round trip
    every = list(VideoSource(video, rate_hz=2.0).frames())
    assert len(every) == 10 and every[3].fix is None
    (tmp_path / "alone.avi").write_bytes(video.read_bytes())
    with pytest.raises(SkylocError, match="no telemetry file .*alone.SRT"):
        VideoSource(tmp_path / "alone.avi")


def test_an_srt_shorter_than_its_video_is_refused(tmp_path):
    """Past the SRT's end every frame would take its last fix: another video's telemetry is refused by name."""
    frames = list(ManifestSource(out_and_back(tmp_path, length=5)).frames())
    video = write_video(tmp_path, frames, fps=2.0)
    srt = video.with_suffix(".SRT")
    srt.write_text("\n\n".join(srt.read_text().split("\n\n")[:2]) + "\n")  # 1 s of the 5 s video
    with pytest.raises(SkylocError, match=r"DJI_0001.SRT: its telemetry covers 1.0 s of the 5.0 s of .*DJI_0001.avi"):
        VideoSource(video)


def test_fly_a_video(tmp_path, describer):
    frames = list(ManifestSource(out_and_back(tmp_path)).frames())
    video = write_video(tmp_path, frames, fps=2.0)  # 10 m per 0.5 s: 20 m/s
    report = fly(VideoSource(video, rate_hz=2.0), tmp_path / "map", tmp_path / "out", small_config(),
                 FlyOptions(gps_loss=(19.9, None), status=False), describer)
    assert report.learnt == 40 and report.localised == 40 and np.median(report.errors_m) < 0.5 * nearest_training_m()
