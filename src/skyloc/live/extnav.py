"""The external-navigation route: positions in NED metres about the autopilot's own EKF origin.

- ArduPilot (`extnav = "vision"`, `VISO_TYPE 1`): VISION_POSITION_ESTIMATE + VISION_SPEED_ESTIMATE. Covariances
  are the filter's (upper triangle, row-major); ArduPilot takes only the yaw from the attitude (roll/pitch come
  from its IMU) and folds the three angle variances into one angle error, so roll/pitch are sent 0 with the yaw's
  variance. An unknown yaw cannot be NaN there (ArduPilot makes a quaternion of it; its SITL traps the NaN and the
  vehicle process dies, measured): it is the autopilot's own yaw (ATTITUDE) echoed with a variance of π², no
  information (ArduPilot clamps the angle error at 1.5 rad), 0 before any ATTITUDE came.
- PX4 (`extnav = "px4"`, `EKF2_EV_CTRL`): ODOMETRY, frame MAV_FRAME_LOCAL_NED, child MAV_FRAME_BODY_FRD,
  quaternion NaN when the yaw is unknown, velocity NaN (PX4 fuses the position; set `EKF2_EV_CTRL` to position
  only), quality 100. Timestamps are skyloc's monotonic clock, which the link's TIMESYNC answers map to PX4's.
The origin is the autopilot's GPS_GLOBAL_ORIGIN; with none yet, SET_GPS_GLOBAL_ORIGIN at the first claimed fix
(every 5 s until the autopilot reports one). Nothing is sent while the stream claims no fix, so the EKF times
the source out instead of fusing a stale guess. `reset_counter` counts the filter's restarts (the track jumped).
With `switch_source`, MAV_CMD_SET_EKF_SOURCE_SET selects source set 2 (ExtNav) when GPS is lost and 1 when regained.
"""

from __future__ import annotations

import math
import time as clock

import numpy as np
import pymap3d

from skyloc.live.mavlink import MavlinkConfig
from skyloc.live.stream import NavFix

ORIGIN_RETRY_S = 5.0
YAW_SIGMA_RAD = math.radians(5.0)  # a registration's heading
MAV_CMD_SET_EKF_SOURCE_SET = 42007
MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD = 1, 12
MAV_ESTIMATOR_TYPE_VISION = 2


def upper_triangle(cov: np.ndarray) -> list[float]:
    """The row-major upper triangle of a square covariance (MAVLink's 21 / 9 element arrays)."""
    n = len(cov)
    return [float(cov[i, j]) for i in range(n) for j in range(i, n)]


class ExtNav:
    def __init__(self, link, config: MavlinkConfig) -> None:
        self.link, self.config = link, config
        self.sent = 0
        self.source_switches: list[int] = []  # source sets requested
        self._origin_asked = -math.inf
        self._last_source: str | None = None

    def send(self, fix: NavFix) -> None:
        self._switch(fix.source)
        if not fix.claimed:
            return
        origin = self.link.origin
        if origin is None:
            self._set_origin(fix)
            return
        n, e, d = pymap3d.geodetic2ned(fix.lat, fix.lon, fix.alt_msl, *origin)
        pos = np.array([n, e, d], float)
        yaw = math.radians(fix.heading_deg) if math.isfinite(fix.heading_deg) else math.nan
        yaw_var = YAW_SIGMA_RAD ** 2 if math.isfinite(yaw) else math.pi ** 2
        h_var, v_var = fix.sigma_h ** 2 / 2, fix.sigma_v ** 2
        usec = clock.monotonic_ns() // 1000
        resets = fix.resets % 256
        if self.config.extnav == "px4":
            pose = np.diag([h_var, h_var, v_var, yaw_var, yaw_var, yaw_var])
            q = [math.nan] * 4 if math.isnan(yaw) else [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
            velocity_cov = [math.nan] + [0.0] * 20
            self.link.send("odometry", usec, MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD, *map(float, pos), q,
                           math.nan, math.nan, math.nan, math.nan, math.nan, math.nan, upper_triangle(pose),
                           velocity_cov, resets, MAV_ESTIMATOR_TYPE_VISION, 100)
        else:
            pose = np.diag([h_var, h_var, v_var, yaw_var, yaw_var, yaw_var])
            if math.isnan(yaw):
                yaw = self.link.yaw if self.link.yaw is not None and math.isfinite(self.link.yaw) else 0.0
            self.link.send("vision_position_estimate", usec, *map(float, pos), 0.0, 0.0, yaw, upper_triangle(pose),
                           resets)
            speed_var = fix.sigma_speed ** 2 / 3
            self.link.send("vision_speed_estimate", usec, *map(float, fix.vel_ned),
                           [float(v) for v in (np.eye(3) * speed_var).ravel()], resets)  # 3 × 3, row-major
        self.sent += 1

    def _set_origin(self, fix: NavFix) -> None:
        now = clock.monotonic()
        if not self.config.set_origin or self.link.target is None or now - self._origin_asked < ORIGIN_RETRY_S:
            return
        self._origin_asked = now
        self.link.send("set_gps_global_origin", self.link.target[0], int(round(fix.lat * 1e7)),
                       int(round(fix.lon * 1e7)), int(round(fix.alt_msl * 1000)), clock.time_ns() // 1000)

    def _switch(self, source: str) -> None:
        """Source set 2 (ExtNav) when GPS is lost, 1 (GPS) when it is back (ArduPilot 4.1+ source sets)."""
        before, self._last_source = self._last_source, source
        if not self.config.switch_source or before is None or source == before or self.link.target is None:
            return
        if {before, source} >= {"gps"}:
            wanted = 1 if source == "gps" else 2
            self.link.send("command_long", *self.link.target, MAV_CMD_SET_EKF_SOURCE_SET, 0, wanted, 0, 0, 0, 0, 0,
                           0)
            self.source_switches.append(wanted)

    def close(self) -> None:
        return None
