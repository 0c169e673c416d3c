"""What the autopilot routes share: their settings (`MavlinkConfig`), GPS time, and frame conversions.

The routes themselves, each a module handed every streamed fix (`skyloc.live.stream.NavFix`):
`skyloc.live.gps_input` (ArduPilot's GPS_TYPE 14), `skyloc.live.extnav` (VISION_POSITION_ESTIMATE / ODOMETRY for
ArduPilot's external navigation and PX4's external vision) and `skyloc.live.nmea` (any autopilot's GPS port).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GPS_EPOCH_POSIX = 315_964_800  # 1980-01-06 00:00:00 UTC
LEAP_SECONDS = 18  # GPS − UTC since 2017-01-01
WEEK_MS = 604_800_000


def gps_week(utc_seconds: float) -> tuple[int, int]:
    """(GPS week, milliseconds of the week) of a POSIX UTC time (a millisecond rounding up to the week's end
    carries into the next week)."""
    ms = int(round((utc_seconds - GPS_EPOCH_POSIX + LEAP_SECONDS) * 1000))
    week, week_ms = divmod(ms, WEEK_MS)
    return week, week_ms


def enu_to_ned(enu: np.ndarray) -> np.ndarray:
    e, n, u = np.asarray(enu, float)
    return np.array([n, e, -u])


@dataclass
class MavlinkConfig:
    url: str  # pymavlink URL of the autopilot link; "" for none (NMEA only: the stream's rules still apply)
    rate_hz: float = 5.0  # streamed fixes a second (ArduPilot wants a GPS at ≥ 5 Hz to call it healthy)
    system: int = 1  # the vehicle's system id (a companion computer shares it)
    component: int = 197  # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
    gps_input: bool = True  # GPS_INPUT (ArduPilot GPS_TYPE 14)
    gps_id: int = 1  # the autopilot's GPS instance skyloc is (0: GPS1, 1: GPS2 beside the real receiver)
    satellites: int = 10  # reported while vision is the source: ≥ 6 passes the EKF's check, a real receiver's
    # count while it has a fix decides ArduPilot's auto-switch back (`gps_input.forwarded_satellites`)
    extnav: str = "none"  # "none", "vision" (VISION_POSITION_ESTIMATE), "odometry" (ArduPilot) or "px4" (ODOMETRY)
    switch_source: bool = False  # MAV_CMD_SET_EKF_SOURCE_SET: source set 2 when GPS is lost, 1 when regained
    max_coast_s: float = 10.0  # no fix claimed once the last vision fix is older than this
    max_sigma_m: float = 20.0  # no fix claimed above this 1-σ horizontal uncertainty (docs/confidence.md)
    home_alt_msl: float | None = None  # for maps whose altitudes are above the take-off point
    geoid_separation: float | None = None  # N (ellipsoid − MSL) for sources in ellipsoid heights
    set_origin: bool = True  # send SET_GPS_GLOBAL_ORIGIN when the autopilot has no EKF origin (external navigation)


def finite(value: float | None, default: float = math.nan) -> float:
    return default if value is None or not math.isfinite(value) else float(value)
