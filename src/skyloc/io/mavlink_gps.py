"""The companion computer's wiring: one MAVLink link to the autopilot, and frames from a camera (OpenCV).

`MavlinkLink` is the one connection both directions share (a companion computer often has one serial port):
- in: the autopilot's own receiver from GPS_RAW_INT (instance 0) or GPS2_RAW (instance 1), never the instance
  skyloc itself feeds (`own_gps`: the autopilot echoes skyloc's fixes back there, which would read as a GPS
  regained); GLOBAL_POSITION_INT is never taken for a fix (it is the EKF's output and outlives a dead GPS).
  GPS_GLOBAL_ORIGIN (the EKF origin, for external navigation), ATTITUDE (its yaw), HEARTBEAT (the autopilot's
  ids), TIMESYNC (answered, so PX4 can map skyloc's timestamps to its clock) and STATUSTEXT are read too, and the
  altitude above mean sea level from GLOBAL_POSITION_INT, ALTITUDE or VFR_HUD, whichever the autopilot sends (its
  EKF's, barometer-based while GPS is lost): the altitude and yaw go into the queries' hints (`skyloc.live.hints`).
- out: HEARTBEAT at 1 Hz from the moment the link opens (MAV_TYPE_ONBOARD_CONTROLLER), the requests for the messages
  above (SET_MESSAGE_INTERVAL, and REQUEST_DATA_STREAM for older firmware), and whatever the output routes `send`.
One link per URL in a process (`MavlinkLink.open`): `--gps mavlink:URL` and `--mavlink URL` naming the same URL share
it. A background thread keeps the latest fix, stamped with the UTC time it arrived; each camera frame takes the
latest fix, so a fix that stopped coming goes stale (`skyloc.live.gps`). Altitudes are above mean sea level.
"""

from __future__ import annotations

import math
import os
import threading
import time as clock
from dataclasses import dataclass, field
from typing import Any, Iterator

import cv2

from skyloc.errors import SkylocError
from skyloc.io.frames import Fix, LiveFrame

GPS_MESSAGES = {"GPS_RAW_INT": 0, "GPS2_RAW": 1}  # message → the autopilot's GPS instance it reports
# GPS_RAW_INT, GPS2_RAW, GPS_GLOBAL_ORIGIN, ATTITUDE, GLOBAL_POSITION_INT, ALTITUDE: id → Hz
REQUESTED = {24: 5.0, 124: 5.0, 49: 1.0, 30: 5.0, 33: 5.0, 141: 5.0}
ALTITUDE_MESSAGES = ("GLOBAL_POSITION_INT", "ALTITUDE", "VFR_HUD")  # altitude MSL: the first fresh one is taken


@dataclass
class Receiver:
    """The autopilot's own GPS as last reported (GPS_RAW_INT / GPS2_RAW fields, SI units)."""

    fix: Fix
    alt_ellipsoid: float | None  # m above the WGS-84 ellipsoid (None: not reported)
    h_acc: float | None  # m
    v_acc: float | None
    vel_acc: float | None  # m/s
    hdop: float | None
    vdop: float | None
    ground_speed: float | None  # m/s
    course_deg: float | None
    at: float  # monotonic seconds it arrived


class MavlinkLink:
    """A pymavlink URL (`tcp:HOST:PORT`, `udpin:0.0.0.0:14550`, `udpout:HOST:PORT`, `/dev/ttyACM0[,BAUD]`)."""

    _open: dict[str, "MavlinkLink"] = {}
    _open_lock = threading.Lock()

    @classmethod
    def open(cls, url: str, **kwargs: Any) -> "MavlinkLink":
        """The process's link on `url` (opened on first use; each `open` needs its `close`)."""
        with cls._open_lock:
            link = cls._open.get(url)
            if link is None:
                link = cls._open[url] = cls(url, **kwargs)
            link._users += 1
            return link

    def __init__(self, url: str, system: int = 1, component: int = 197, own_gps: int | None = None,
                 heartbeat: bool = True) -> None:
        os.environ.setdefault("MAVLINK20", "1")  # MAVLink 2: v1 drops extension fields (alt_ellipsoid, h_acc, ...)
        from pymavlink import mavutil

        device, _, baud = url.partition(",")
        try:
            self.link = mavutil.mavlink_connection(device, baud=int(baud or 57600), source_system=system,
                                                   source_component=component, dialect="ardupilotmega")
        except Exception as exc:  # pymavlink raises assorted errors for a bad URL or device
            raise SkylocError(f"{url}: cannot open MAVLink connection ({exc})") from None
        self.url, self.mav = url, self.link.mav
        self.own_gps = own_gps  # the autopilot's GPS instance skyloc feeds (its echo is not a fix)
        self.latest: Fix | None = None
        self.receiver: Receiver | None = None
        self.origin: tuple[float, float, float] | None = None  # EKF origin: lat, lon, alt MSL
        self.target: tuple[int, int] | None = None  # the autopilot's system and component ids
        self.yaw: float | None = None  # the autopilot's own yaw (ATTITUDE), radians
        self.roll_pitch = (math.nan, math.nan)  # and its roll and pitch, radians
        self.yaw_at = -math.inf  # monotonic seconds it arrived
        self.altitudes: dict[str, tuple[float, float]] = {}  # message → (metres above MSL, monotonic seconds)
        self.statustext: list[str] = []
        self.messages = 0  # GPS messages taken
        self.sent = 0
        self._users = 0
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._requested = 0.0
        self._threads = [threading.Thread(target=self._listen, name="skyloc-mavlink-in", daemon=True)]
        if heartbeat:
            self._threads.append(threading.Thread(target=self._beat, name="skyloc-mavlink-heartbeat", daemon=True))
        for thread in self._threads:
            thread.start()

    # --- out ---------------------------------------------------------------------------------

    def send(self, name: str, *args: Any) -> None:
        """`mav.<name>_send(*args)`, one writer at a time (the heartbeat and the routes share the link)."""
        with self._send_lock:
            try:
                getattr(self.mav, f"{name}_send")(*args)
            except OSError:  # a TCP peer gone, a UDP port without listener: the next message tries again
                return
            self.sent += 1

    def heartbeat(self) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as m

        self.send("heartbeat", m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE)

    def _beat(self) -> None:
        next_at = clock.monotonic()
        while not self._stop.is_set():
            self.heartbeat()
            if self.target is not None and clock.monotonic() - self._requested > 10.0:
                self._request()
            next_at += 1.0
            self._stop.wait(max(next_at - clock.monotonic(), 0.0))

    def _request(self) -> None:
        """Ask the autopilot for what the link reads (again every 10 s: a rebooted autopilot forgets)."""
        from pymavlink.dialects.v20 import ardupilotmega as m

        system, component = self.target
        for message, hz in REQUESTED.items():
            self.send("command_long", system, component, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0, message, 1e6 / hz,
                      0, 0, 0, 0, 0)
        self.send("request_data_stream", system, component, m.MAV_DATA_STREAM_EXTENDED_STATUS, 5, 1)
        self.send("command_long", system, component, m.MAV_CMD_REQUEST_MESSAGE, 0, 49, 0, 0, 0, 0, 0, 0)
        self._requested = clock.monotonic()

    # --- in ----------------------------------------------------------------------------------

    def _listen(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.link.recv_match(blocking=True, timeout=0.2)
            except OSError:
                self._stop.wait(0.2)
                continue
            if msg is not None:
                self.handle(msg)

    def handle(self, msg) -> None:
        kind = msg.get_type()
        if kind in GPS_MESSAGES:
            if GPS_MESSAGES[kind] != self.own_gps:
                self._take_gps(msg)
        elif kind == "HEARTBEAT":
            if msg.autopilot != 8 and self.target is None:  # 8: MAV_AUTOPILOT_INVALID (a GCS, a companion)
                self.target = (msg.get_srcSystem(), msg.get_srcComponent())
        elif kind == "ATTITUDE":
            self.yaw, self.yaw_at = float(msg.yaw), clock.monotonic()
            self.roll_pitch = (float(msg.roll), float(msg.pitch))
        elif kind in ALTITUDE_MESSAGES:
            self._take_altitude(kind, msg)
        elif kind == "GPS_GLOBAL_ORIGIN":
            self.origin = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)
        elif kind == "TIMESYNC" and msg.tc1 == 0:  # a request: answer with our clock (PX4 maps our timestamps)
            self.send("timesync", clock.monotonic_ns(), msg.ts1)
        elif kind == "STATUSTEXT":
            self.statustext = (self.statustext + [msg.text])[-50:]

    def _take_altitude(self, kind: str, msg) -> None:
        if kind == "GLOBAL_POSITION_INT":
            if msg.lat == 0 and msg.lon == 0:  # no position yet: its altitude means nothing either
                return
            alt = msg.alt / 1000.0
        else:
            alt = float(msg.altitude_amsl if kind == "ALTITUDE" else msg.alt)
        if math.isfinite(alt):
            self.altitudes[kind] = (alt, clock.monotonic())

    def altitude_msl(self, max_age_s: float = 1.0) -> tuple[float, str] | None:
        """The autopilot's altitude above MSL and the message it came in, from the first of ALTITUDE_MESSAGES heard
        in the last `max_age_s`; None when none is fresh."""
        now = clock.monotonic()
        for kind in ALTITUDE_MESSAGES:
            alt, at = self.altitudes.get(kind, (math.nan, -math.inf))
            if now - at <= max_age_s:
                return alt, kind
        return None

    def heading_deg(self, max_age_s: float = 1.0) -> float:
        """The autopilot's yaw (ATTITUDE) as a compass heading in degrees; NaN when none came in `max_age_s`."""
        if self.yaw is None or clock.monotonic() - self.yaw_at > max_age_s or not math.isfinite(self.yaw):
            return math.nan
        return math.degrees(self.yaw) % 360.0

    def attitude_deg(self, max_age_s: float = 1.0) -> tuple[float, float]:
        """The autopilot's roll and pitch (ATTITUDE) in degrees; NaN when none came in `max_age_s`."""
        if clock.monotonic() - self.yaw_at > max_age_s:
            return math.nan, math.nan
        return math.degrees(self.roll_pitch[0]), math.degrees(self.roll_pitch[1])

    def _take_gps(self, msg) -> None:
        def known(value: int, unknown: int, scale: float) -> float | None:
            return None if value in (unknown, None) else value * scale

        satellites = None if msg.satellites_visible == 255 else int(msg.satellites_visible)
        fix = Fix(msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000.0, clock.time(), int(msg.fix_type), satellites)
        h_acc = getattr(msg, "h_acc", 0)
        self.receiver = Receiver(
            fix, known(getattr(msg, "alt_ellipsoid", 0), 0, 1e-3), known(h_acc, 0, 1e-3),
            known(getattr(msg, "v_acc", 0), 0, 1e-3), known(getattr(msg, "vel_acc", 0), 0, 1e-3),
            known(msg.eph, 65535, 0.01), known(msg.epv, 65535, 0.01), known(msg.vel, 65535, 0.01),
            known(msg.cog, 65535, 0.01), clock.monotonic())
        self.latest = fix
        self.messages += 1

    def close(self) -> None:
        with self._open_lock:
            self._users -= 1
            if self._users > 0:
                return
            if self._open.get(self.url) is self:
                del self._open[self.url]
        self._stop.set()
        for thread in self._threads:
            thread.join(1.0)
        self.link.close()


def MavlinkGps(url: str) -> MavlinkLink:
    """The autopilot's GPS over MAVLink (`--gps mavlink:URL`): the process's link on `url`."""
    return MavlinkLink.open(url)


@dataclass
class CameraSource:
    """Frames from OpenCV (`camera`: device index, video file or stream URL), each with the GPS's latest fix."""

    camera: str
    gps: MavlinkLink | None = None
    rate_hz: float = 2.0  # frames kept per second
    max_frames: int | None = None
    description: str = ""
    altitude_datum: str = "msl"
    _capture: object = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.description = self.description or f"camera {self.camera}" + (f" + GPS {self.gps.url}" if self.gps else "")

    def frames(self) -> Iterator[LiveFrame]:
        device = int(self.camera) if str(self.camera).isdigit() else str(self.camera)
        capture = cv2.VideoCapture(device)
        if not capture.isOpened():
            raise SkylocError(f"{self.camera}: OpenCV cannot open the camera or stream")
        live = isinstance(device, int) or "://" in device  # a file is subsampled on its own clock
        try:
            last, n = -1e18, 0
            while self.max_frames is None or n < self.max_frames:
                ok, bgr = capture.read()
                if not ok:
                    break
                now = clock.time()
                at = now if live else capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
                if at - last < 1.0 / self.rate_hz - 1e-6:
                    continue
                last = at
                fix = self.gps.latest if self.gps else None
                yield LiveFrame(now, f"camera_{n:06d}", fix, image=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
                n += 1
        finally:
            capture.release()
            if self.gps:
                self.gps.close()
