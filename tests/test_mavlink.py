"""The autopilot routes piece by piece: GPS time, the one MAVLink link (GPS in, echo ignored, HEARTBEAT, TIMESYNC),
GPS_INPUT fields, the stream's rules for claiming a fix, and NMEA sentences checked by pynmea2."""

import math
import os
import socket
import time
from datetime import datetime, timezone

import cv2
import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")  # as skyloc does: MAVLink 2 carries the extension fields
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as m  # noqa: E402

from skyloc.flight import Anchor  # noqa: E402
from skyloc.io.mavlink_gps import CameraSource, MavlinkGps, MavlinkLink  # noqa: E402
from skyloc.live.gps_input import GpsInput, forwarded_satellites  # noqa: E402
from skyloc.live.mavlink import MavlinkConfig, enu_to_ned, gps_week  # noqa: E402
from skyloc.live.nmea import sentences  # noqa: E402
from skyloc.live.stream import Altitude, NavFix, Snapshot, Stream  # noqa: E402
from skyloc.search.sequence import FilterConfig, SequenceFilter  # noqa: E402


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def receive(link, kinds, timeout=3.0):
    got = {}
    end = time.monotonic() + timeout
    while time.monotonic() < end and not set(kinds) <= set(got):
        msg = link.recv_match(blocking=True, timeout=0.2)
        if msg is not None and msg.get_type() in kinds:
            got.setdefault(msg.get_type(), msg)
    return got


def test_gps_week_of_known_dates_and_across_a_week_boundary():
    assert gps_week(315_964_800 - 18) == (0, 0)  # the GPS epoch, 1980-01-06 00:00:00 GPS time
    utc = datetime(2024, 1, 1, tzinfo=timezone.utc).timestamp()  # GPS week 2295, Monday 00:00:18 GPS
    assert gps_week(utc) == (2295, (86_400 + 18) * 1000)
    week_start = 315_964_800 - 18 + 2296 * 604_800  # Sunday 00:00:00 GPS time of week 2296
    assert gps_week(week_start - 0.0004) == (2296, 0)  # rounds up into the next week, never to 604 800 000 ms
    assert gps_week(week_start - 0.001) == (2295, 604_799_999)
    assert gps_week(week_start + 0.25) == (2296, 250)


def test_enu_to_ned():
    np.testing.assert_allclose(enu_to_ned([3.0, 4.0, 5.0]), [4.0, 3.0, -5.0])


def filter_on(enu, t, velocity=(10.0, 0.0, 0.0)):
    f = SequenceFilter(None, FilterConfig())
    f.reset(np.array(enu, float), t, np.array(velocity))
    return f


def navfix_of(snapshot, config=None, datum="msl", after_s=0.0):
    stream = Stream.__new__(Stream)  # the rules only: no sender thread
    stream.config, stream.altitude = config or MavlinkConfig(""), Altitude(datum, config or MavlinkConfig(""))
    stream.snapshot = snapshot
    return stream.navfix(snapshot.read_at + after_s)


def test_stream_predicts_with_growing_accuracy_and_claims_by_the_rules():
    anchor = Anchor(46.0, 7.0, 500.0)
    now = time.monotonic()
    snap = Snapshot(filter_on([0, 0, 0], 100.0), anchor, "vision", now, last_fix_t=100.0)
    first, later = navfix_of(snap), navfix_of(snap, after_s=2.0)
    assert first.claimed and later.claimed and later.sigma_h > first.sigma_h  # grows with time since the fix
    east = anchor.to_enu(later.lat, later.lon, 500.0)[0]
    assert east == pytest.approx(20.0, abs=0.5) and later.vel_ned[1] == pytest.approx(10.0)  # 2 s at 10 m/s east
    coasted = navfix_of(snap, after_s=11.0)
    assert not coasted.claimed and "old" in coasted.reason  # --max-coast 10 s
    outside = Snapshot(filter_on([0, 0, 0], 100.0), anchor, "vision", now, 100.0, outside_map=True)
    assert not navfix_of(outside).claimed and navfix_of(outside).reason == "outside the map"
    vague = Snapshot(filter_on([0, 0, 0], 100.0), anchor, "vision", now, 100.0, fix_sigma=40.0)
    assert not navfix_of(vague).claimed and "σ" in navfix_of(vague).reason  # --max-sigma 15 m
    unknown = Snapshot(filter_on([0, 0, 0], 100.0), anchor, "vision", now, 100.0, fix_sigma=math.nan)
    assert navfix_of(unknown).claimed  # NaN σ: the filter's own (3 m) decides
    assert not navfix_of(snap, datum="takeoff").claimed  # no MSL altitude, no fix
    nothing = Snapshot(None, anchor, "none", now, 0.0, reason="GPS lost before any sub-map was learnt")
    assert not navfix_of(nothing).claimed and navfix_of(nothing).source == "none"


class FakeLink:
    def __init__(self, receiver=None):
        self.receiver, self.sent = receiver, []

    def send(self, name, *args):
        self.sent.append((name, args))


def fix(**kw):
    base = dict(utc=datetime(2024, 1, 1, 12, tzinfo=timezone.utc).timestamp(), lat=46.1, lon=7.1, alt_msl=512.0,
                vel_ned=np.array([1.0, -2.0, 0.5]), sigma_h=2.0, sigma_v=4.0, sigma_speed=0.8,
                heading_deg=math.nan, claimed=True, source="vision")
    base.update(kw)
    return NavFix(**base)


def test_gps_input_is_complete_and_says_no_fix_when_none_is_claimed():
    link = FakeLink()
    route = GpsInput(link, MavlinkConfig("", gps_id=1, satellites=10))
    route.send(fix())
    route.send(fix(claimed=False, reason="outside the map"))
    (_, a), (_, b) = link.sent
    (usec, gps_id, flags, week_ms, week, fix_type, lat, lon, alt, hdop, vdop, vn, ve, vd, sacc, hacc, vacc, sats,
     yaw) = a
    assert gps_id == 1 and flags == 0 and fix_type == 3 and (week, week_ms) == gps_week(usec / 1e6)
    assert (lat, lon, alt) == (461_000_000, 71_000_000, 512.0) and (vn, ve, vd) == (1.0, -2.0, 0.5)
    assert (hacc, vacc, sacc, sats, yaw) == (2.0, 4.0, 0.8, 10, 0)
    assert hdop == pytest.approx(2.0 / 3.0) and vdop == pytest.approx(4.0 / 3.0)  # accuracy / UERE 3 m
    assert b[5] == 1 and b[17] == 0  # no fix, no satellites


def test_gps_input_forwards_the_receiver_while_gps_is_good():
    from skyloc.io.mavlink_gps import Receiver
    from skyloc.io.source import Fix

    receiver = Receiver(Fix(46.2, 7.2, 600.0, time.time(), 3, 12), 650.0, 1.2, 2.0, 0.3, 0.8, 1.1, 5.0, 90.0,
                        time.monotonic())
    link = FakeLink(receiver)
    route = GpsInput(link, MavlinkConfig("", gps_id=1))
    route.send(fix(source="gps"))
    args = link.sent[0][1]
    assert args[5:9] == (3, 462_000_000, 72_000_000, 600.0) and args[15] == 1.2 and args[17] == 10
    assert args[11] == pytest.approx(0.0, abs=1e-9) and args[12] == pytest.approx(5.0)  # 5 m/s due east
    assert forwarded_satellites(12) == 10 and forwarded_satellites(None) == 0
    receiver.at -= 1.0  # stale: vision's (here the filter on GPS) instead
    route.send(fix(source="gps"))
    assert link.sent[1][1][6] == 461_000_000


def test_one_link_both_ways_ignores_its_own_echo_and_beats_from_the_start(tmp_path):
    port = free_port()
    link = MavlinkLink.open(f"udpout:127.0.0.1:{port}", own_gps=1)
    autopilot = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1,
                                           dialect="ardupilotmega")
    try:
        hb = receive(autopilot, {"HEARTBEAT"})["HEARTBEAT"]  # before anything else was sent
        assert (hb.type, hb.autopilot) == (m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID)
        assert MavlinkGps(link.url) is link  # --gps mavlink:URL on the same URL shares the connection
        link.close()
        autopilot.mav.heartbeat_send(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4)
        autopilot.mav.gps2_raw_send(0, 3, 1, 1, 1, 100, 100, 0, 0, 10, 0, 0)  # skyloc's own instance echoed: ignored
        autopilot.mav.global_position_int_send(0, 2, 2, 2, 0, 0, 0, 0, 0)  # the EKF's output: never a fix
        autopilot.mav.gps_raw_int_send(0, 3, 461234567, 71234567, 512_345, 100, 100, 0, 0, 14, 560_000, 1500)
        autopilot.mav.timesync_send(0, 123)
        got = receive(autopilot, {"TIMESYNC", "COMMAND_LONG"})
        for _ in range(40):
            if link.latest is not None:
                break
            time.sleep(0.05)
        assert link.target == (1, 1) and link.messages == 1
        fix_ = link.latest
        assert (fix_.lat, fix_.lon, fix_.alt, fix_.fix_type, fix_.satellites) == pytest.approx(
            (46.1234567, 7.1234567, 512.345, 3, 14))
        assert link.receiver.alt_ellipsoid == pytest.approx(560.0) and link.receiver.h_acc == pytest.approx(1.5)
        assert got["TIMESYNC"].ts1 == 123 and got["TIMESYNC"].tc1 > 0  # answered: PX4 maps our clock
        assert got["COMMAND_LONG"].command == m.MAV_CMD_SET_MESSAGE_INTERVAL  # GPS_RAW_INT & co. requested
    finally:
        link.close()
        autopilot.close()


def test_camera_frames_take_the_links_latest_fix(tmp_path):
    port = free_port()
    gps = MavlinkGps(f"udpin:127.0.0.1:{port}")
    sender = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1,
                                        dialect="ardupilotmega")
    video = tmp_path / "cam.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    for i in range(20):
        writer.write(np.full((48, 64, 3), i * 10, np.uint8))
    writer.release()
    try:
        for _ in range(40):
            sender.mav.gps_raw_int_send(0, 1, 0, 0, 0, 65535, 65535, 0, 0, 255)  # no fix
            if gps.latest is not None:
                break
            time.sleep(0.05)
        assert gps.latest.fix_type == 1 and gps.latest.satellites is None
        frames = list(CameraSource(str(video), gps, rate_hz=5.0).frames())  # closes the GPS link at the end
    finally:
        sender.close()
    assert len(frames) == 10 and frames[0].image.shape == (48, 64, 3)
    assert all(f.fix is not None and f.fix.fix_type == 1 for f in frames)


def test_nmea_sentences_parse_with_pynmea2_and_say_no_fix_by_the_same_rules():
    pynmea2 = pytest.importorskip("pynmea2")
    good = sentences(fix(lat=-33.8568, lon=151.2153, vel_ned=np.array([0.0, 10.0, 0.0])), 10, 22.0)
    gga, rmc, gsa, vtg = (pynmea2.parse(s.strip(), check=True) for s in good)
    assert all(len(s) <= 82 and s.endswith("\r\n") for s in good)
    assert gga.latitude == pytest.approx(-33.8568, abs=1e-7) and gga.longitude == pytest.approx(151.2153, abs=1e-7)
    assert (int(gga.gps_qual), int(gga.num_sats), float(gga.altitude)) == (1, 10, 512.0)
    assert float(gga.horizontal_dil) == pytest.approx(2.0 / 3.0, abs=0.01) and float(gga.geo_sep) == 22.0
    assert rmc.status == "A" and float(rmc.spd_over_grnd) == pytest.approx(10 / 0.514444, abs=1e-3)
    assert float(rmc.true_course) == pytest.approx(90.0) and rmc.datestamp.isoformat() == "2024-01-01"
    assert gsa.mode_fix_type == "3" and float(vtg.spd_over_grnd_kmph) == pytest.approx(36.0)
    none = [pynmea2.parse(s.strip(), check=True) for s in sentences(fix(claimed=False), 10)]
    assert int(none[0].gps_qual) == 0 and none[0].lat == "" and none[1].status == "V" and none[2].mode_fix_type == "1"
