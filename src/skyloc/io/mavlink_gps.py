"""The companion computer's wiring: frames from a camera (OpenCV: device index, file or RTSP URL), GPS from the
autopilot over MAVLink (GPS_RAW_INT; GLOBAL_POSITION_INT only while no GPS_RAW_INT has come).

A background thread keeps the latest fix, stamped with the UTC time it arrived; each camera frame takes the
latest fix, so a fix that stopped coming goes stale (`skyloc.live.gps`). GPS_RAW_INT and GLOBAL_POSITION_INT
altitudes are above mean sea level ("msl").
"""

from __future__ import annotations

import os
import threading
import time as clock
from dataclasses import dataclass, field
from typing import Iterator

import cv2

from skyloc.errors import SkylocError
from skyloc.io.frames import Fix, LiveFrame


class MavlinkGps:
    """Listens on a pymavlink URL (e.g. `udpin:0.0.0.0:14550`, `/dev/ttyACM0`) for the autopilot's GPS."""

    def __init__(self, url: str) -> None:
        os.environ.setdefault("MAVLINK20", "1")  # MAVLink 2: v1 drops extension fields (yaw, covariance)
        from pymavlink import mavutil

        try:
            self.link = mavutil.mavlink_connection(url, dialect="ardupilotmega")
        except Exception as exc:  # pymavlink raises assorted errors for a bad URL or device
            raise SkylocError(f"{url}: cannot open MAVLink connection ({exc})") from None
        self.url = url
        self.latest: Fix | None = None
        self.raw_seen = False
        self.messages = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._listen, name="skyloc-mavlink-gps", daemon=True)
        self._thread.start()

    def _listen(self) -> None:
        while not self._stop.is_set():
            msg = self.link.recv_match(type=["GPS_RAW_INT", "GLOBAL_POSITION_INT"], blocking=True, timeout=0.2)
            if msg is not None:
                self.handle(msg)

    def handle(self, msg) -> None:
        now = clock.time()
        kind = msg.get_type()
        if kind == "GPS_RAW_INT":
            self.raw_seen = True
            self.latest = Fix(msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000.0, now, int(msg.fix_type),
                              None if msg.satellites_visible == 255 else int(msg.satellites_visible))
        elif kind == "GLOBAL_POSITION_INT" and not self.raw_seen:
            self.latest = Fix(msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000.0, now, 3)
        else:
            return
        self.messages += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.link.close()


@dataclass
class CameraSource:
    """Frames from OpenCV (`camera`: device index, video file or stream URL), each with the GPS's latest fix."""

    camera: str
    gps: MavlinkGps | None = None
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
