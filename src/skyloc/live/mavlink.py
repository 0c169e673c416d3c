"""Tell the flight controller where vision says the UAV is: GPS_INPUT, VISION_POSITION_ESTIMATE and a HEARTBEAT.

- GPS_INPUT (ArduPilot's GPS_TYPE = 14 "MAVLink"): lat/lon in degE7, altitude above mean sea level, 3-D fix,
  horizontal/vertical accuracy from the filter's σ (and the match's confidence), `satellites_visible` as
  configured (a vision fix has none; ArduPilot wants some to accept the fix), GPS week and ms of week from the
  frame's UTC time (leap seconds added). What is not given (velocities, speed accuracy, and the altitude when
  the map's datum is not MSL: "takeoff" needs `home_alt_msl`, "ellipsoid" has no geoid here) is flagged ignored.
- VISION_POSITION_ESTIMATE (PX4 and ArduPilot external navigation): local NED in metres about the map's
  anchor (x = north, y = east, z = −up), roll/pitch 0, yaw from the estimate's heading when it has one,
  covariance as the 21-element upper triangle of the 6 × 6 pose covariance (angles unknown: variance π²).
- HEARTBEAT once a second as MAV_TYPE_ONBOARD_CONTROLLER, autopilot MAV_AUTOPILOT_INVALID.
Messages go out at most `rate_hz` times a second, to any pymavlink URL (`udpout:HOST:PORT`, `/dev/ttyUSB0`, …).
"""

from __future__ import annotations

import math
import os
import time as clock
from dataclasses import dataclass

import numpy as np

from skyloc.errors import SkylocError

GPS_EPOCH_POSIX = 315_964_800  # 1980-01-06 00:00:00 UTC
LEAP_SECONDS = 18  # GPS − UTC since 2017-01-01
WEEK_S = 604_800


def gps_week(utc_seconds: float) -> tuple[int, int]:
    """(GPS week, milliseconds of the week) of a POSIX UTC time."""
    gps = utc_seconds - GPS_EPOCH_POSIX + LEAP_SECONDS
    week = int(gps // WEEK_S)
    return week, int(round((gps - week * WEEK_S) * 1000))


def enu_to_ned(enu: np.ndarray) -> np.ndarray:
    e, n, u = np.asarray(enu, float)
    return np.array([n, e, -u])


@dataclass
class MavlinkConfig:
    url: str
    rate_hz: float = 5.0
    system: int = 1  # the vehicle's system id (a companion computer shares it)
    component: int = 197  # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
    satellites: int = 10  # reported in GPS_INPUT
    home_alt_msl: float | None = None  # for maps whose altitudes are above the take-off point
    gps_input: bool = True
    vision: bool = True


@dataclass
class Position:
    """What goes out: the filtered position and its uncertainty."""

    time: float  # UTC POSIX seconds of the frame
    lat: float
    lon: float
    alt: float  # in the map's datum
    enu: np.ndarray  # metres about the map's anchor
    sigma_h: float  # horizontal std, m
    sigma_v: float  # vertical std, m
    heading_deg: float | None = None


class MavlinkOut:
    def __init__(self, config: MavlinkConfig, altitude_datum: str) -> None:
        os.environ.setdefault("MAVLINK20", "1")  # MAVLink 2: v1 drops extension fields (yaw, covariance)
        from pymavlink import mavutil

        self.config = config
        self.altitude_datum = altitude_datum
        try:
            self.link = mavutil.mavlink_connection(config.url, source_system=config.system,
                                                   source_component=config.component, dialect="ardupilotmega")
        except Exception as exc:  # pymavlink raises assorted errors for a bad URL or device
            raise SkylocError(f"{config.url}: cannot open MAVLink connection ({exc})") from None
        self.mav = self.link.mav
        self._last_sent = -math.inf
        self._last_heartbeat = -math.inf
        self.sent = 0

    def altitude_msl(self, alt: float) -> float | None:
        if self.altitude_datum in ("msl", "unknown"):
            return alt
        if self.altitude_datum == "takeoff" and self.config.home_alt_msl is not None:
            return alt + self.config.home_alt_msl
        return None

    def heartbeat(self) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as m

        self.mav.heartbeat_send(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE)
        self._last_heartbeat = clock.monotonic()

    def update(self, position: Position, force: bool = False) -> bool:
        """Send the position if the rate allows (and a heartbeat when one is due); True if sent."""
        now = clock.monotonic()
        if now - self._last_heartbeat >= 1.0:
            self.heartbeat()
        if not force and now - self._last_sent < 1.0 / self.config.rate_hz:
            return False
        self._last_sent = now
        if self.config.gps_input:
            self.send_gps_input(position)
        if self.config.vision:
            self.send_vision(position)
        self.sent += 1
        return True

    def send_gps_input(self, p: Position) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as m

        flags = (m.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ | m.GPS_INPUT_IGNORE_FLAG_VEL_VERT
                 | m.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY | m.GPS_INPUT_IGNORE_FLAG_HDOP | m.GPS_INPUT_IGNORE_FLAG_VDOP)
        alt = self.altitude_msl(p.alt)
        if alt is None:
            flags |= m.GPS_INPUT_IGNORE_FLAG_ALT | m.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY
        week, week_ms = gps_week(p.time)
        yaw = 0 if p.heading_deg is None else int(round(p.heading_deg % 360 * 100)) or 36000  # 0 means "unknown"
        self.mav.gps_input_send(int(p.time * 1e6), 0, flags, week_ms, week, 3, int(round(p.lat * 1e7)),
                                int(round(p.lon * 1e7)), float(alt if alt is not None else 0.0), 0.0, 0.0,
                                0.0, 0.0, 0.0, 0.0, float(p.sigma_h), float(p.sigma_v), self.config.satellites, yaw)

    def send_vision(self, p: Position) -> None:
        x, y, z = enu_to_ned(p.enu)
        yaw = 0.0 if p.heading_deg is None else math.radians(p.heading_deg)
        angle_var = (math.radians(5.0) ** 2) if p.heading_deg is not None else math.pi ** 2
        variances = [p.sigma_h ** 2 / 2, p.sigma_h ** 2 / 2, p.sigma_v ** 2, math.pi ** 2, math.pi ** 2, angle_var]
        covariance = []
        for i in range(6):  # row-major upper triangle
            covariance += [variances[i] if j == i else 0.0 for j in range(i, 6)]
        self.mav.vision_position_estimate_send(int(p.time * 1e6), float(x), float(y), float(z), 0.0, 0.0, yaw,
                                               covariance)

    def close(self) -> None:
        self.link.close()
