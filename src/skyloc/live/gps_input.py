"""The GPS route: skyloc as one of ArduPilot's GPS receivers (GPS_INPUT, `GPSn_TYPE 14` "MAVLink").

Every field is given (ArduPilot has no "no velocity" nor "no altitude" state: an ignored velocity is fused as
zero, an ignored altitude as 0 m, an ignored HDOP stays 99.99 and fails the EKF's GPS checks):
- lat/lon (degE7) and the altitude above mean sea level; velocity north/east/down and its accuracy from the
  filter; horizontal/vertical accuracy (1 σ, m); HDOP/VDOP = accuracy / `UERE_M` (the convention σ = DOP × UERE);
  `satellites_visible` as configured (≥ 6 passes the EKF's check); GPS week and ms of week from UTC.
- `gps_id` = the instance skyloc is (`--gps-id`; current ArduPilot drops a GPS_INPUT for another instance).
- no fix (`fix_type` 1, the position kept) when the stream claims none: coasting too long, outside the map, too
  uncertain, altitude unknown.

While GPS is good (`fix.source == "gps"`) and the autopilot's own receiver is heard on the link, its fix is
forwarded on skyloc's instance (same position, its own accuracies) with 2 satellites fewer: the vehicle passes its
pre-arm checks with skyloc configured, the two GPSs agree, and `GPS_AUTO_SWITCH 1` keeps the receiver primary
(ArduPilot switches to a GPS with a better fix, or ≥ 2 more satellites); when the receiver loses its fix skyloc's
vision fix has the better status and becomes primary; when the receiver is back skyloc forwards it again and the
switch back follows (≥ 2 more satellites, 5 s after the last switch).
"""

from __future__ import annotations

import math
import time as clock

import numpy as np

from skyloc.live.mavlink import MavlinkConfig, finite, gps_week
from skyloc.live.stream import NavFix

UERE_M = 3.0  # user-equivalent range error: HDOP = horizontal accuracy / UERE
MAX_DOP = 99.99
FORWARD_FRESH_S = 0.5  # a receiver fix older than this is not forwarded


def forwarded_satellites(receiver_satellites: int | None) -> int:
    """Satellites sent with a forwarded receiver fix: 2 fewer, so ArduPilot keeps (or switches back to) the receiver."""
    return max((receiver_satellites or 0) - 2, 0)


def dop(accuracy: float) -> float:
    return min(finite(accuracy, math.inf) / UERE_M, MAX_DOP)


class GpsInput:
    def __init__(self, link, config: MavlinkConfig) -> None:
        self.link, self.config = link, config
        self.sent = 0
        self.forwarded = 0

    def send(self, fix: NavFix) -> None:
        receiver = self.link.receiver
        if (fix.source == "gps" and receiver is not None and receiver.fix.fix_type >= 3
                and clock.monotonic() - receiver.at < FORWARD_FRESH_S):
            self._forward(fix, receiver)
        else:
            self._send(fix, 3 if fix.claimed else 1, fix.lat, fix.lon, fix.alt_msl, fix.sigma_h, fix.sigma_v,
                       fix.vel_ned, fix.sigma_speed, self.config.satellites)

    def _forward(self, fix: NavFix, r) -> None:
        h_acc = r.h_acc if r.h_acc is not None else (r.hdop * UERE_M if r.hdop is not None else fix.sigma_h)
        v_acc = r.v_acc if r.v_acc is not None else (r.vdop * UERE_M if r.vdop is not None else fix.sigma_v)
        if r.ground_speed is not None and r.course_deg is not None:
            course = math.radians(r.course_deg)
            vel = np.array([r.ground_speed * math.cos(course), r.ground_speed * math.sin(course), fix.vel_ned[2]])
        else:
            vel = fix.vel_ned
        speed_acc = r.vel_acc if r.vel_acc is not None else fix.sigma_speed
        self._send(fix, r.fix.fix_type, r.fix.lat, r.fix.lon, r.fix.alt, h_acc, v_acc, vel, speed_acc,
                   forwarded_satellites(r.fix.satellites))
        self.forwarded += 1

    def _send(self, fix: NavFix, fix_type: int, lat: float, lon: float, alt: float, h_acc: float, v_acc: float,
              vel, speed_acc: float, satellites: int) -> None:
        week, week_ms = gps_week(fix.utc)
        known = math.isfinite(lat) and math.isfinite(lon)
        vn, ve, vd = (finite(float(v), 0.0) for v in vel)
        self.link.send("gps_input", int(fix.utc * 1e6), self.config.gps_id, 0, week_ms, week,
                       fix_type if known else 1, int(round(lat * 1e7)) if known else 0,
                       int(round(lon * 1e7)) if known else 0, finite(alt, 0.0), dop(h_acc), dop(v_acc), vn, ve, vd,
                       min(finite(speed_acc, 1e3), 1e3), min(finite(h_acc, 1e4), 1e4), min(finite(v_acc, 1e4), 1e4),
                       satellites if fix_type >= 3 else 0, 0)
        self.sent += 1

    def close(self) -> None:
        return None
