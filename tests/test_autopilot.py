"""`fly --mavlink` against the acceptance model of ArduPilot (`ardupilot_model.py`) over a pymavlink loopback:
a compressed out-and-back replay (frames 0.2 s apart, in real time) whose GPS is lost at the turn; the model plays
the autopilot (HEARTBEAT, GPS_GLOBAL_ORIGIN on request) and records what it would accept."""

import math
import os
import socket
import threading
import time

import cv2
import numpy as np
import pytest
from live_helpers import out_and_back, small_config

os.environ.setdefault("MAVLINK20", "1")
from ardupilot_model import Autopilot  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from skyloc.flight import Anchor  # noqa: E402
from skyloc.io.source import ManifestSource  # noqa: E402
from skyloc.live.fly import FlyOptions, fly  # noqa: E402
from skyloc.live.gps import GpsConfig  # noqa: E402
from skyloc.live.mavlink import MavlinkConfig  # noqa: E402
from skyloc.search.sequence import FilterConfig  # noqa: E402

PERIOD_S = 0.2
LENGTH = 15  # frames each way (10 m apart: 50 m/s)
LOST = LENGTH + 3  # GPS is lost from this frame, on the way back (not at the turn: no UAV turns round at 50 m/s)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FarEnd(threading.Thread):
    """The autopilot's side of the link: receives everything into the model, answers as ArduPilot would."""

    def __init__(self, port: int, model: Autopilot, origin=(46.0, 7.0, 500.0)) -> None:
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1,
                                               dialect="ardupilotmega")
        self.model, self.origin, self.stop, self.has_origin = model, origin, threading.Event(), False
        self.t0 = time.monotonic()
        self.start()

    def run(self) -> None:
        beat = 0.0
        while not self.stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            now = time.monotonic()
            if msg is not None:
                self.model.receive(msg, (now - self.t0) * 1e3)
                if msg.get_type() == "SET_GPS_GLOBAL_ORIGIN":
                    self.origin, self.has_origin = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1e3), True
                    self.conn.mav.gps_global_origin_send(msg.latitude, msg.longitude, msg.altitude)
            if now - beat > 0.5 and self.model.heartbeats:  # we know skyloc's address once it has spoken
                self.conn.mav.heartbeat_send(2, 3, 0, 0, 4)  # a quadrotor, ArduPilot
                beat = now

    def close(self) -> None:
        self.stop.set()
        self.join(2.0)
        self.conn.close()


def compressed(tmp_path, odd: dict[int, np.ndarray] | None = None):
    """out_and_back with frames PERIOD_S apart; `odd` replaces frame i's image (its truth stays the track)."""
    path = out_and_back(tmp_path, length=LENGTH)
    lines = path.read_text().splitlines()
    rows = [lines[0]]
    for i, line in enumerate(lines[1:]):
        parts = line.split(",")
        if odd and i in odd:
            cv2.imwrite(str(tmp_path / "images" / parts[0]), odd[i])
        rows.append(",".join(parts[:4] + [f"{i * PERIOD_S:.3f}"]))
    path.write_text("\n".join(rows) + "\n")
    return path


def run(tmp_path, flight, describer, extnav="vision", filter=None):
    port = free_port()
    model = Autopilot(instance=1)
    far = FarEnd(port, model)
    config = MavlinkConfig(f"udpout:127.0.0.1:{port}", extnav=extnav, max_coast_s=3.0)
    options = FlyOptions(speed="realtime", gps_loss=(LOST * PERIOD_S, None), gps=GpsConfig(max_speed_mps=1e4),
                         filter=filter or FilterConfig(max_speed_mps=1e3), mavlink=config, status=False)
    t0 = time.monotonic()
    try:
        report = fly(ManifestSource(flight), tmp_path / "map", tmp_path / "out", small_config(), options, describer)
    finally:
        far.close()
    return report, model, far, (time.monotonic() - t0) * 1e3


def test_fly_streams_what_ardupilot_accepts_through_a_gps_loss(tmp_path, describer):
    flight = compressed(tmp_path)
    report, model, far, wall_ms = run(tmp_path, flight, describer)
    assert model.violations == []
    assert report.localised >= 2 * LENGTH - LOST - 2 and report.claimed > 0
    assert np.mean(report.errors_m) < 5.0
    # the autopilot's view during the loss (from the loss until the run ends): a healthy 3-D GPS ≥ 95 % of the time
    loss_ms = next(t for t, m in model.gps if m.fix_type >= 3) + LOST * PERIOD_S * 1e3
    end_ms = model.gps[-1][0]
    share = model.healthy_share(loss_ms + 300, end_ms)
    assert share >= 0.95, share
    assert len(model.heartbeats) >= wall_ms / 1000 - 1  # 1 Hz from the start
    # GPS_INPUT positions within 2 σ (+ half a frame's flight, the truth being sampled per frame) of the true track
    truth = np.array([[10.0 * (LENGTH - 1 - i) - 5.0, 5.0] for i in range(LENGTH)])
    anchor = Anchor(46.0, 7.0, 500.0)
    lost = [m for t, m in model.gps if t > loss_ms + 300 and m.fix_type >= 3]
    assert len(lost) >= 0.9 * (end_ms - loss_ms - 300) / 200 * 0.95
    enu = anchor.to_enu(np.array([m.lat / 1e7 for m in lost]), np.array([m.lon / 1e7 for m in lost]), 500.0)
    gap = np.array([np.min(np.linalg.norm(truth - p[:2], axis=1)) for p in enu])
    within = np.mean(gap <= 2 * np.array([m.horiz_accuracy for m in lost]) + 5.0)
    assert within >= 0.9, (within, np.median(gap))
    # trivial answer for comparison: the last GPS fix held (the turn) is far worse
    held = np.linalg.norm(truth - truth[0], axis=1).mean()
    assert np.median(gap) < 0.3 * held
    # accuracy grows while coasting between frames, and the velocity is the return leg's (west, ~50 m/s)
    assert np.median([m.ve for m in lost]) < -20.0
    # external navigation: the origin was asked for and set, positions NED about it
    assert far.has_origin and len(model.vision) > 10
    vx = [m for _, m in model.vision][-1]
    assert math.isfinite(vx.x) and math.isfinite(vx.y)
    # frame → message latency measured
    assert len(report.message_latency_ms) >= 2 * LENGTH - LOST - 2


def test_no_crash_on_odd_frames_and_filter_restarts(tmp_path, describer):
    rng = np.random.default_rng(3)
    noise = rng.integers(0, 255, (128, 128, 3), np.uint8)  # does not register: NaN heading, likely outside
    flat = np.full((128, 128, 3), 128, np.uint8)  # no features at all
    far_away = cv2.imread(str(out_and_back(tmp_path / "far", length=LENGTH).parent / "images" / "out_0000.jpg"))
    odd = {LOST + 1: noise, LOST + 2: flat}
    odd.update({LOST + k: far_away for k in range(4, 7)})  # a teleport: rejected, then the filter restarts
    flight = compressed(tmp_path, odd)
    report, model, _, _ = run(tmp_path, flight, describer, extnav="px4",
                              filter=FilterConfig(max_speed_mps=60.0, reset_after=2))
    assert report.frames == 2 * LENGTH and report.localised + report.drops["localise"] == 2 * LENGTH - LOST
    assert model.violations == []
    assert report.restarts >= 1
    assert [m for _, m in model.gps if m.fix_type >= 3]


@pytest.mark.parametrize("datum", ["takeoff", "ellipsoid"])
def test_unknown_altitude_is_no_fix_and_home_alt_fixes_it(tmp_path, describer, datum):
    from skyloc.live.stream import Altitude

    config = MavlinkConfig("")
    assert math.isnan(Altitude(datum, config).msl(10.0))
    config.home_alt_msl, config.geoid_separation = 400.0, 50.0
    assert Altitude(datum, config).msl(10.0) == (410.0 if datum == "takeoff" else -40.0)


def test_cli_streams_nmea_and_rejects_a_bad_gps_id(tmp_path, capsys):
    pynmea2 = pytest.importorskip("pynmea2")
    from skyloc.cli import main

    flight = compressed(tmp_path)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(0.1)
    got: list[bytes] = []
    stop = threading.Event()

    def drain():
        while not stop.is_set():
            try:
                got.append(sink.recv(4096))
            except OSError:
                continue

    thread = threading.Thread(target=drain, daemon=True)
    thread.start()
    try:
        assert main(["fly", str(flight), "--map", str(tmp_path / "m0"), "--gps-id", "5", "--quiet"]) == 2
        assert "--gps-id" in capsys.readouterr().err
        nmea = f"udp:127.0.0.1:{sink.getsockname()[1]}"
        assert main(["fly", str(flight), "--map", str(tmp_path / "map"), "--nmea", nmea,
              "--gps-loss", str(LOST * PERIOD_S), "--max-speed", "1000", "--quiet"]) == 0
    finally:
        stop.set()
        thread.join(1.0)
        sink.close()
    lines = [line for data in got for line in data.decode().split("\r\n") if line]
    parsed = [pynmea2.parse(line, check=True) for line in lines]
    assert {type(p).__name__ for p in parsed} == {"GGA", "RMC", "GSA", "VTG"}
    gga = [p for p in parsed if type(p).__name__ == "GGA"]
    assert len(gga) >= 10 and sum(int(p.gps_qual) == 1 for p in gga) >= 0.8 * len(gga)
    assert "fixes streamed" in capsys.readouterr().out
