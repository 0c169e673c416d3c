"""An acceptance model of what ArduPilot (and PX4) do with what skyloc sends, written from reading their source
(ArduPilot/ardupilot: AP_GPS.cpp `update_instance` timing and `is_healthy`, the GPS_INPUT routing by `gps_id`,
AP_GPS_MAV.cpp `handle_msg`, AP_NavEKF3 `calcGpsGoodToAlign`, GCS_Common / AP_VisualOdom for
VISION_POSITION_ESTIMATE; PX4's ODOMETRY handling). Each broken rule is recorded as a line in `violations`.

It is a model, not the autopilot: the SITL test (`test_ardupilot_sitl.py`) asks ArduPilot itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

GPS_INPUT_IGNORE = {"ALT": 1, "HDOP": 2, "VDOP": 4, "VEL_HORIZ": 8, "VEL_VERT": 16, "SPEED_ACCURACY": 32,
                    "HORIZONTAL_ACCURACY": 64, "VERTICAL_ACCURACY": 128}
WEEK_MS = 604_800_000


@dataclass
class GpsTiming:
    """AP_GPS's per-instance timing: a message more than 245 ms after the last counts as delayed; healthy while
    fewer than 2 in a row were delayed and the running average gap (0.98 / 0.02) is under 215 ms."""

    last_ms: float | None = None
    delayed_count: int = 0
    average_delta_ms: float = 0.0

    def message(self, now_ms: float) -> None:
        if self.last_ms is not None:
            delta = now_ms - self.last_ms
            self.delayed_count = self.delayed_count + 1 if delta > 245 else 0
            if delta < 2000:
                self.average_delta_ms = delta if self.average_delta_ms <= 0 else \
                    0.98 * self.average_delta_ms + 0.02 * delta
        self.last_ms = now_ms

    def healthy(self, now_ms: float) -> bool:
        # AP_GPS also drops a GPS whose last message is older than its timeout (GPS_TIMEOUT_MS 4 s)
        return (self.last_ms is not None and now_ms - self.last_ms < 4000 and self.delayed_count < 2
                and 0 < self.average_delta_ms < 215)


@dataclass
class EkfGpsChecks:
    """calcGpsGoodToAlign's in-flight checks (drift and speed checks only apply on the ground), EK3_CHECK_SCALE 100."""

    scale: float = 1.0

    def failures(self, hdop: float, sats: int, h_acc: float, v_acc: float, s_acc: float) -> list[str]:
        fails = []
        if h_acc > 5.0 * self.scale:
            fails.append(f"GPS horiz error {h_acc:.1f}m (needs 5.0)")
        if v_acc > 7.5 * self.scale:
            fails.append(f"GPS vert error {v_acc:.1f}m (needs 7.5)")
        if s_acc > 1.0 * self.scale:
            fails.append(f"GPS speed error {s_acc:.1f} (needs 1.0)")
        if hdop * 100 > 250:
            fails.append(f"GPS HDOP {hdop:.1f} (needs 2.5)")
        if sats < 6:
            fails.append(f"GPS numsats {sats} (needs 6)")
        return fails


@dataclass
class Autopilot:
    """What the far end of the link sees and checks; `instance` is the GPS skyloc is configured as."""

    instance: int = 1
    violations: list[str] = field(default_factory=list)
    timing: GpsTiming = field(default_factory=GpsTiming)
    health: list[tuple[float, bool]] = field(default_factory=list)  # (ms, healthy) at each GPS_INPUT
    gps: list[tuple[float, object]] = field(default_factory=list)  # accepted GPS_INPUTs with their arrival ms
    ekf_failures: list[list[str]] = field(default_factory=list)  # per claimed fix
    vision: list[tuple[float, object]] = field(default_factory=list)
    heartbeats: list[float] = field(default_factory=list)
    _last_vision_usec: int = -1
    _last_reset: int | None = None

    def receive(self, msg, now_ms: float) -> None:
        kind = msg.get_type()
        if kind == "GPS_INPUT":
            self._gps_input(msg, now_ms)
        elif kind == "VISION_POSITION_ESTIMATE":
            self._vision(msg, now_ms)
        elif kind == "ODOMETRY":
            self._odometry(msg)
        elif kind == "HEARTBEAT":
            self.heartbeats.append(now_ms)

    def _fail(self, rule: str) -> None:
        if rule not in self.violations:
            self.violations.append(rule)

    def _gps_input(self, m, now_ms: float) -> None:
        if m.gps_id != self.instance:  # AP_GPS routes GPS_INPUT by gps_id: another instance's is dropped
            self._fail(f"GPS_INPUT gps_id {m.gps_id} is not the configured instance {self.instance}")
            return
        self.timing.message(now_ms)
        self.health.append((now_ms, self.timing.healthy(now_ms)))
        self.gps.append((now_ms, m))
        for name, bit in GPS_INPUT_IGNORE.items():  # no "no velocity"/"no altitude" state: ignored = 0 / 99.99
            if m.ignore_flags & bit and m.fix_type >= 3:
                self._fail(f"GPS_INPUT with a 3-D fix ignores {name}")
        if not 0 <= m.time_week_ms < WEEK_MS:
            self._fail(f"GPS_INPUT time_week_ms {m.time_week_ms} outside the week")
        if m.fix_type >= 3:
            if m.time_week <= 0:
                self._fail("GPS_INPUT fix without a GPS week (no jitter-corrected timestamp)")
            if m.lat == 0 and m.lon == 0:
                self._fail("GPS_INPUT fix at 0, 0")
            if not all(math.isfinite(v) for v in (m.alt, m.hdop, m.vdop, m.vn, m.ve, m.vd, m.speed_accuracy,
                                                   m.horiz_accuracy, m.vert_accuracy)):
                self._fail("GPS_INPUT fix with a non-finite field")
            if m.yaw != 0 and not 1 <= m.yaw <= 36000:
                self._fail(f"GPS_INPUT yaw {m.yaw} outside 1..36000 (0 = none)")
            self.ekf_failures.append(EkfGpsChecks().failures(m.hdop, m.satellites_visible, m.horiz_accuracy,
                                                             m.vert_accuracy, m.speed_accuracy))
            if m.horiz_accuracy <= 5.0 and m.hdop > 2.5:
                self._fail(f"GPS_INPUT HDOP {m.hdop} fails the EKF although its accuracy {m.horiz_accuracy} m passes")

    def _vision(self, m, now_ms: float) -> None:
        cov = list(m.covariance)
        if not math.isnan(cov[0]):  # GCS_Common: posErr/angErr from the diagonal unless covariance[0] is NaN
            used = [cov[i] for i in (0, 6, 11, 15, 18, 20)]
            if not all(math.isfinite(v) and v >= 0 for v in used):
                self._fail("VISION_POSITION_ESTIMATE covariance diagonal not finite (ArduPilot: internal error)")
            pos_err = (cov[0] ** 2 + cov[6] ** 2 + cov[11] ** 2) ** (1 / 3)
            ang_err = (cov[15] ** 2 + cov[18] ** 2 + cov[20] ** 2) ** (1 / 3)
            if not (math.isfinite(pos_err) and math.isfinite(ang_err)):
                self._fail("VISION_POSITION_ESTIMATE position/angle error not finite")
        if not all(math.isfinite(v) for v in (m.x, m.y, m.z)):
            self._fail("VISION_POSITION_ESTIMATE position not finite")
        if not (math.isfinite(m.roll) and math.isfinite(m.pitch) and math.isfinite(m.yaw)):  # SITL: SIGFPE, dead
            self._fail("VISION_POSITION_ESTIMATE angle not finite (the attitude quaternion would be NaN)")
        if m.usec <= self._last_vision_usec:
            self._fail("VISION_POSITION_ESTIMATE timestamps not increasing (jitter correction)")
        self._last_vision_usec = m.usec
        if self.vision:
            _, before = self.vision[-1]
            jump = math.dist((m.x, m.y), (before.x, before.y))
            sigma = math.sqrt(max(cov[0] + cov[6], 1e-6))
            if jump > 10 * sigma + 5.0 and m.reset_counter == before.reset_counter:
                self._fail(f"VISION_POSITION_ESTIMATE jumped {jump:.0f} m without a reset_counter change")
        self.vision.append((now_ms, m))

    def _odometry(self, m) -> None:
        if m.frame_id not in (1, 20) or m.child_frame_id != 12:  # PX4: LOCAL_NED / LOCAL_FRD pose, BODY_FRD child
            self._fail(f"ODOMETRY frames {m.frame_id}/{m.child_frame_id}")
        q = list(m.q)
        if not (all(math.isnan(v) for v in q) or abs(sum(v * v for v in q) - 1) < 1e-3):
            self._fail("ODOMETRY quaternion neither unit nor NaN (unknown)")
        if not all(math.isfinite(v) for v in (m.x, m.y, m.z, m.pose_covariance[0])):
            self._fail("ODOMETRY position or its variance not finite")

    def healthy_share(self, since_ms: float, until_ms: float) -> float:
        """Share of the time from `since_ms` to `until_ms` that the GPS was healthy (sampled at 10 ms)."""
        if until_ms <= since_ms:
            return 0.0
        timing, i, healthy, n = GpsTiming(), 0, 0, 0
        arrivals = [t for t, _ in self.gps]
        t = since_ms
        while t < until_ms:
            while i < len(arrivals) and arrivals[i] <= t:
                timing.message(arrivals[i])
                i += 1
            healthy += timing.healthy(t) and self._fix_at(t)
            n += 1
            t += 10.0
        return healthy / n

    def _fix_at(self, t: float) -> bool:
        last = None
        for when, m in self.gps:
            if when > t:
                break
            last = m
        return last is not None and last.fix_type >= 3
