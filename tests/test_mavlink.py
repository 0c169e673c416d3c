"""MAVLink out (GPS_INPUT, VISION_POSITION_ESTIMATE, HEARTBEAT) and GPS in, over UDP on 127.0.0.1 only."""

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
from skyloc.io.mavlink_gps import CameraSource, MavlinkGps  # noqa: E402
from skyloc.live.mavlink import MavlinkConfig, MavlinkOut, Position, enu_to_ned, gps_week  # noqa: E402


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


def test_gps_week_of_known_dates():
    assert gps_week(315_964_800 - 18) == (0, 0)  # the GPS epoch, 1980-01-06 00:00:00 GPS time
    utc = datetime(2024, 1, 1, tzinfo=timezone.utc).timestamp()  # GPS week 2295, Monday 00:00:18 GPS
    assert gps_week(utc) == (2295, (86_400 + 18) * 1000)


def test_enu_to_ned():
    np.testing.assert_allclose(enu_to_ned([3.0, 4.0, 5.0]), [4.0, 3.0, -5.0])


@pytest.mark.parametrize("datum, home, alt_sent", [("msl", None, 580.0), ("takeoff", 400.0, 980.0),
                                                   ("ellipsoid", None, None)])
def test_gps_input_vision_and_heartbeat_fields(datum, home, alt_sent):
    port = free_port()
    receiver = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="ardupilotmega")
    out = MavlinkOut(MavlinkConfig(f"udpout:127.0.0.1:{port}", rate_hz=50.0, satellites=12, home_alt_msl=home), datum)
    anchor = Anchor(46.0, 7.0, 500.0)
    enu = np.array([120.0, -35.0, 80.0])
    lat, lon, alt = anchor.to_geodetic(enu)
    utc = datetime(2024, 1, 1, 12, 0, 0, 250_000, tzinfo=timezone.utc).timestamp()
    position = Position(utc, lat, lon, 580.0 if datum == "msl" else (580.0 if datum == "takeoff" else alt),
                        enu, sigma_h=8.0, sigma_v=12.0, heading_deg=90.0)
    try:
        assert out.update(position)
        got = receive(receiver, {"GPS_INPUT", "VISION_POSITION_ESTIMATE", "HEARTBEAT"})
    finally:
        out.close()
        receiver.close()
    hb, gps, vision = got["HEARTBEAT"], got["GPS_INPUT"], got["VISION_POSITION_ESTIMATE"]
    assert (hb.type, hb.autopilot, hb.system_status) == (m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID,
                                                         m.MAV_STATE_ACTIVE)
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 197
    assert gps.lat == round(lat * 1e7) and gps.lon == round(lon * 1e7) and gps.fix_type == 3
    assert gps.time_usec == int(utc * 1e6) and (gps.time_week, gps.time_week_ms) == gps_week(utc)
    assert gps.time_week == 2295 and gps.time_week_ms == (86_400 + 12 * 3600 + 18) * 1000 + 250
    assert gps.horiz_accuracy == pytest.approx(8.0) and gps.satellites_visible == 12 and gps.yaw == 9000
    ignored = (m.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ | m.GPS_INPUT_IGNORE_FLAG_VEL_VERT
               | m.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY)
    assert gps.ignore_flags & ignored == ignored
    if alt_sent is None:  # no geoid: the altitude is flagged, not sent wrong
        assert gps.ignore_flags & m.GPS_INPUT_IGNORE_FLAG_ALT
        assert gps.ignore_flags & m.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY
    else:
        assert not gps.ignore_flags & m.GPS_INPUT_IGNORE_FLAG_ALT
        assert gps.alt == pytest.approx(alt_sent) and gps.vert_accuracy == pytest.approx(12.0)
    assert (vision.x, vision.y, vision.z) == pytest.approx((-35.0, 120.0, -80.0))  # NED: north, east, down
    assert vision.yaw == pytest.approx(math.pi / 2) and vision.usec == int(utc * 1e6)
    cov = list(vision.covariance)
    assert len(cov) == 21 and cov[0] == pytest.approx(32.0) and cov[6] == pytest.approx(32.0)  # x, y variances
    assert cov[11] == pytest.approx(144.0) and cov[1] == 0.0  # z variance; no cross terms


def test_rate_limit(monkeypatch):
    """On the link's own clock (here a fake one, so a loaded machine cannot stretch the gap between calls)."""
    from skyloc.live import mavlink

    now = [1000.0]
    monkeypatch.setattr(mavlink.clock, "monotonic", lambda: now[0])
    port = free_port()
    out = MavlinkOut(MavlinkConfig(f"udpout:127.0.0.1:{port}", rate_hz=2.0), "msl")
    p = Position(1.7e9, 46.0, 7.0, 500.0, np.zeros(3), 5.0, 5.0)
    try:
        assert out.update(p) and out.sent == 1
        now[0] += 0.3
        assert not out.update(p) and out.sent == 1
        now[0] += 0.25
        assert out.update(p) and out.sent == 2
    finally:
        out.close()


def test_gps_in_over_mavlink_feeds_camera_frames(tmp_path):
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
        for _ in range(20):
            sender.mav.gps_raw_int_send(0, 3, 461234567, 71234567, 512_345, 100, 100, 0, 0, 14)
            if gps.latest is not None:
                break
            time.sleep(0.05)
        fix = gps.latest
        assert fix is not None and (fix.lat, fix.lon, fix.alt, fix.fix_type, fix.satellites) == pytest.approx(
            (46.1234567, 7.1234567, 512.345, 3, 14))
        assert abs(fix.time - time.time()) < 30.0  # stamped on arrival (generous: a loaded machine)
        sender.mav.global_position_int_send(0, 0, 0, 0, 0, 0, 0, 0, 0)  # ignored: GPS_RAW_INT was seen
        sender.mav.gps_raw_int_send(0, 1, 0, 0, 0, 65535, 65535, 0, 0, 255)  # no fix
        deadline = time.monotonic() + 30.0
        while gps.latest.fix_type != 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert gps.latest.fix_type == 1 and gps.latest.satellites is None
        frames = list(CameraSource(str(video), gps, rate_hz=5.0).frames())  # closes the GPS link at the end
    finally:
        sender.close()
    assert len(frames) == 10 and frames[0].image.shape == (48, 64, 3)
    assert all(f.fix is not None and f.fix.fix_type == 1 for f in frames)
