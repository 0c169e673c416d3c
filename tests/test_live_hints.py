"""`skyloc fly` hints each localised frame with what the aircraft knows: the autopilot's altitude over MAVLink
(GLOBAL_POSITION_INT / ALTITUDE / VFR_HUD, brought to the map's datum), else the last GPS fix's altitude held;
its ATTITUDE yaw, else the source's heading, else the filter's track (`skyloc.live.hints`)."""

from __future__ import annotations

import csv
import math
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import rasterio
from rasterio.warp import transform as warp_transform

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as m  # noqa: E402

from skyloc import mapstore  # noqa: E402
from skyloc.configure import load_config  # noqa: E402
from skyloc.errors import SkylocError  # noqa: E402
from skyloc.io.frames import LiveFrame  # noqa: E402
from skyloc.io.mavlink_gps import MavlinkLink  # noqa: E402
from skyloc.io.source import ManifestSource  # noqa: E402
from skyloc.live.fly import FlyOptions, fly  # noqa: E402
from skyloc.live.hints import HintConfig, Hints, Reading  # noqa: E402
from skyloc.live.mavlink import MavlinkConfig  # noqa: E402
from skyloc.live.stream import Altitude  # noqa: E402
from skyloc.sim.simulate import SimConfig, simulate  # noqa: E402
from skyloc.sim.world import ensure_world  # noqa: E402

ORB = Path(__file__).resolve().parents[1] / "configs" / "orb.toml"


def message(name: str, *args):
    """A decoded pymavlink message, as the link's listener hands it on."""
    mav = m.MAVLink(None)
    return mav.decode(bytearray(getattr(mav, f"{name}_encode")(*args).pack(mav)))


def gpi(alt_m: float, lat: float = 46.0, lon: float = 7.0):
    return message("global_position_int", 0, int(lat * 1e7), int(lon * 1e7), int(alt_m * 1000), 0, 0, 0, 0, 0)


def test_link_altitude_and_yaw_freshest_first_and_stale_ignored():
    link = MavlinkLink("udpout:127.0.0.1:9", heartbeat=False)
    try:
        assert link.altitude_msl() is None and math.isnan(link.heading_deg())
        link.handle(gpi(0.0, lat=0.0, lon=0.0))  # no position yet: nor altitude
        assert link.altitude_msl() is None
        link.handle(message("vfr_hud", 0, 0, 0, 0, 512.5, 0))
        assert link.altitude_msl() == (512.5, "VFR_HUD")
        link.handle(message("altitude", 0, 0, 511.0, 0, 0, 0, 0))
        assert link.altitude_msl() == (511.0, "ALTITUDE")
        link.handle(gpi(510.25))
        assert link.altitude_msl() == (510.25, "GLOBAL_POSITION_INT")
        link.handle(message("attitude", 0, math.radians(2.0), math.radians(-3.0), -math.pi / 2, 0, 0, 0))
        assert link.heading_deg() == pytest.approx(270.0)
        assert link.attitude_deg() == pytest.approx((2.0, -3.0))
        link.altitudes = {k: (v, at - 5.0) for k, (v, at) in link.altitudes.items()}
        link.yaw_at -= 5.0
        assert link.altitude_msl() is None and math.isnan(link.heading_deg())  # older than max_age_s
        assert all(math.isnan(a) for a in link.attitude_deg())
    finally:
        link.close()


@dataclass
class FakeLink:
    msl: float | None = None
    yaw_deg: float = math.nan

    def altitude_msl(self, max_age_s: float):
        return None if self.msl is None else (self.msl, "GLOBAL_POSITION_INT")

    def heading_deg(self, max_age_s: float) -> float:
        return self.yaw_deg

    def attitude_deg(self, max_age_s: float) -> tuple[float, float]:
        return 1.5, -2.0


def test_hint_sources_in_order_and_datums_as_gps_input_converts():
    frame = LiveFrame(0.0, "f", None, heading_deg=123.0)
    link = FakeLink(msl=530.0, yaw_deg=10.0)
    hints = Hints(HintConfig(), Altitude("takeoff", MavlinkConfig("", home_alt_msl=500.0), link), link)
    hints.learn(25.0)
    reading = hints.read()
    assert reading == Reading(530.0, "GLOBAL_POSITION_INT", 10.0)
    h = hints.hint(frame, reading, np.array([0.0, 5.0]))
    assert (h.alt, h.heading_deg) == (30.0, 10.0)  # above take-off = MSL − home; the autopilot's yaw first
    h = hints.hint(frame, Reading(), np.array([0.0, 5.0]))
    assert (h.alt, h.heading_deg) == (25.0, 123.0)  # the last GPS fix's altitude held; the source's heading
    plain = LiveFrame(0.0, "f", None)
    assert hints.hint(plain, None, np.array([-5.0, 0.0])).heading_deg == pytest.approx(270.0)  # the track: west
    assert math.isnan(hints.hint(plain, None, np.array([0.5, 0.0])).heading_deg)  # too slow to tell
    off = Hints(HintConfig(hold_altitude=False, track_heading=False), hints.altitude, link)
    off.learn(25.0)
    h = off.hint(plain, None, np.array([-5.0, 0.0]))
    assert math.isnan(h.alt) and math.isnan(h.heading_deg)
    unknown = Hints(HintConfig(hold_altitude=False), Altitude("takeoff", MavlinkConfig("")))
    assert math.isnan(unknown.hint(frame, reading).alt)  # MSL, the take-off altitude unknown: no hint, not a wrong one
    assert Hints(HintConfig(enabled=False), link=link).hint(frame, reading) is None
    assert hints.used["altitude GLOBAL_POSITION_INT"] == 1 and hints.used["altitude held"] == 3
    assert math.isnan(h.roll_deg) and math.isnan(hints.hint(frame, reading).pitch_deg)  # behind a gimbal: no attitude


def test_a_camera_fixed_to_the_airframe_takes_the_autopilots_attitude():
    link = FakeLink(msl=530.0, yaw_deg=10.0)
    fixed = Hints(HintConfig(camera_mount="fixed"), Altitude("msl", MavlinkConfig("")), link)
    h = fixed.hint(LiveFrame(0.0, "f", None), fixed.read())
    assert (h.roll_deg, h.pitch_deg) == (1.5, -2.0) and fixed.used["attitude ATTITUDE"] == 1
    assert math.isnan(fixed.hint(LiveFrame(0.0, "f", None), Reading()).roll_deg)  # nothing fresh: none
    with pytest.raises(SkylocError, match="camera mount"):
        HintConfig(camera_mount="belly")


class Autopilot:
    """The autopilot's end of a UDP link: sends GLOBAL_POSITION_INT with the barometric altitude of the moment."""

    def __init__(self) -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.port}", source_system=1, source_component=1,
                                               dialect="ardupilotmega")

    def altitude(self, link: MavlinkLink, alt_msl: float) -> None:
        """Send `alt_msl` and wait until the link has read it."""
        self.conn.mav.global_position_int_send(0, int(46e7), int(7e7), int(round(alt_msl * 1000)), 0, 0, 0, 0, 0)
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            found = link.altitude_msl()
            if found is not None and abs(found[0] - alt_msl) < 2e-3:
                return
            time.sleep(0.002)
        raise AssertionError("the link never read the altitude sent")


@dataclass
class BaroSource:
    """A replayed manifest whose autopilot reports each frame's altitude (its barometer: the truth + 0.5 m)."""

    inner: ManifestSource
    gps: MavlinkLink
    autopilot: Autopilot
    description: str = "simulated flight + autopilot altitude"
    altitude_datum: str = "unknown"

    def frames(self):
        for frame in self.inner.frames():
            self.autopilot.altitude(self.gps, frame.truth.alt + 0.5)
            yield frame


@pytest.mark.slow
def test_fly_hinted_by_the_autopilots_altitude_registers_a_higher_return(tmp_path):
    """Home 50 % higher than the learnt way out, GPS lost at the turn: the autopilot's altitude over MAVLink scales
    the query (the ORB pipeline without a scale search, where the scale is the hint's to give); without hints the
    frames do not register."""
    world = ensure_world()
    with rasterio.open(world) as ds:  # a 280 m line across the world, there and back 15 m aside
        xs, ys = zip(*[ds.transform @ (fx * ds.width, 0.45 * ds.height) for fx in (0.25, 0.45)])
        lons, lats = warp_transform(ds.crs, "EPSG:4326", list(xs), list(ys))
    waypoints = tmp_path / "waypoints.csv"
    waypoints.write_text("lat,lon\n" + "".join(f"{a},{o}\n" for a, o in zip(lats, lons)))
    sim = simulate(world, tmp_path / "flight", SimConfig(waypoints=waypoints, altitude_m=80.0, speed_mps=14.0,
                                                         image_size=(256, 192), return_height_factor=1.5, seed=11),
                   progress=False)
    with open(sim.csv, newline="") as f:
        rows = list(csv.DictReader(f))
    turn = next(float(r["time"]) for r in rows if r["leg"] == "back") - float(rows[0]["time"])
    config = load_config(ORB)
    results = {}
    for name, hints in (("hints", HintConfig(hold_altitude=False)), ("none", HintConfig(enabled=False))):
        autopilot = Autopilot()
        link = MavlinkLink.open(f"udpout:127.0.0.1:{autopilot.port}")
        try:
            autopilot.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5)  # it knows where to answer
            report = fly(BaroSource(ManifestSource(sim.csv), link, autopilot), tmp_path / f"map-{name}",
                         tmp_path / name, config, FlyOptions(speed="max", gps_loss=(turn, None), status=False,
                                                             hints=hints))
        finally:
            link.close()
            autopilot.conn.close()
        manifest = mapstore.read_manifest(tmp_path / f"map-{name}")
        with open(tmp_path / name / "positions.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        home = [r for r in rows if r["state"] == "localise"]
        out = np.array([[float(r["east"]), float(r["north"])] for r in rows if r["state"] == "learn"])
        truth = np.array([manifest.anchor.to_enu(float(r["true_lat"]), float(r["true_lon"]), float(r["true_alt"]))[:2]
                          for r in home])
        error = np.linalg.norm(truth - np.array([[float(r["east"]), float(r["north"])] for r in home]), axis=1)
        results[name] = (report, error, truth, out)
    report, error, truth, train = results["hints"]
    assert report.localised >= 20 and report.hints["altitude GLOBAL_POSITION_INT"] == report.localised
    assert report.registered >= 0.9 * report.localised
    assert results["none"][0].registered <= 0.3 * results["none"][0].localised
    nearest = np.array([np.linalg.norm(train - t, axis=1).min() for t in truth])  # the way out is 15 m aside
    centre, first = np.linalg.norm(truth - train.mean(0), axis=1), np.linalg.norm(truth - train[0], axis=1)
    assert np.median(error) < 0.3 * min(np.median(nearest), np.median(centre), np.median(first))
    assert np.median(error) < 0.2 * np.median(results["none"][1])
