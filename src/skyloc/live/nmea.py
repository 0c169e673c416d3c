"""The NMEA route: GGA, RMC, GSA and VTG on a serial port or TCP, the way any autopilot's GPS port takes a fix
(ArduPilot `GPS_TYPE 5`, PX4 `GPS_1_PROTOCOL` NMEA; the route GISNav recommends).

Each streamed fix is one burst of the four sentences (NMEA 0183 v2.3, talker GP, checksummed, ≤ 82 characters).
A claimed fix is quality 1 / status A / 3-D; otherwise quality 0, status V and GSA mode 1 with the last position
left empty, so the receiver sees "no fix" under the same rules as the other routes (coasting too long, outside
the map, too uncertain). HDOP/VDOP/PDOP come from the accuracies (`gps_input.dop`).
"""

from __future__ import annotations

import math
import socket
from datetime import datetime, timezone

from skyloc.errors import SkylocError
from skyloc.live.gps_input import dop
from skyloc.live.stream import NavFix

KNOTS_PER_MPS = 1.0 / 0.514444


def checksum(body: str) -> str:
    value = 0
    for ch in body.encode("ascii"):
        value ^= ch
    return f"{value:02X}"


def sentence(body: str) -> str:
    return f"${body}*{checksum(body)}\r\n"


def _lat(lat: float) -> tuple[str, str]:
    d = int(abs(lat))
    return f"{d:02d}{(abs(lat) - d) * 60:010.7f}", "N" if lat >= 0 else "S"


def _lon(lon: float) -> tuple[str, str]:
    d = int(abs(lon))
    return f"{d:03d}{(abs(lon) - d) * 60:010.7f}", "E" if lon >= 0 else "W"


def sentences(fix: NavFix, satellites: int, geoid_separation: float | None = None) -> list[str]:
    """GGA, RMC, GSA and VTG for one fix."""
    when = datetime.fromtimestamp(fix.utc, timezone.utc)
    hms = when.strftime("%H%M%S.") + f"{when.microsecond // 10000:02d}"
    ok = fix.claimed and math.isfinite(fix.lat) and math.isfinite(fix.lon)
    lat, ns = _lat(fix.lat) if ok else ("", "")
    lon, ew = _lon(fix.lon) if ok else ("", "")
    hdop, vdop = dop(fix.sigma_h), dop(fix.sigma_v)
    pdop = min(math.hypot(hdop, vdop), 99.99)
    vn, ve = float(fix.vel_ned[0]), float(fix.vel_ned[1])
    speed = math.hypot(vn, ve) if ok and math.isfinite(vn) and math.isfinite(ve) else math.nan
    course = math.degrees(math.atan2(ve, vn)) % 360 if math.isfinite(speed) else math.nan
    alt = f"{fix.alt_msl:.2f}" if ok and math.isfinite(fix.alt_msl) else ""
    sep = f"{geoid_separation:.2f}" if geoid_separation is not None else ""
    knots = f"{speed * KNOTS_PER_MPS:.3f}" if math.isfinite(speed) else ""
    kmh = f"{speed * 3.6:.3f}" if math.isfinite(speed) else ""
    cog = f"{course:.2f}" if math.isfinite(course) else ""
    mode = "A" if ok else "N"
    return [
        sentence(f"GPGGA,{hms},{lat},{ns},{lon},{ew},{1 if ok else 0},{satellites if ok else 0:02d},"
                 f"{hdop:.2f},{alt},M,{sep},M,,"),
        sentence(f"GPRMC,{hms},{'A' if ok else 'V'},{lat},{ns},{lon},{ew},{knots},{cog},"
                 f"{when.strftime('%d%m%y')},,,{mode}"),
        sentence(f"GPGSA,A,{3 if ok else 1}," + "," * 12 + f"{pdop:.2f},{hdop:.2f},{vdop:.2f}"),
        sentence(f"GPVTG,{cog},T,,M,{knots},N,{kmh},K,{mode}"),
    ]


class NmeaOut:
    """`tcp:HOST:PORT` (a client, e.g. to SITL's serial port), `udp:HOST:PORT`, or a serial `DEVICE[,BAUD]`."""

    def __init__(self, target: str, satellites: int = 10, geoid_separation: float | None = None) -> None:
        self.target, self.satellites, self.geoid_separation = target, satellites, geoid_separation
        self.sent = 0
        self._udp: tuple[str, int] | None = None
        try:
            if target.startswith(("tcp:", "udp:")):
                kind, host, port = target.split(":")
                if kind == "tcp":
                    self._sock = socket.create_connection((host, int(port)), timeout=5.0)
                else:
                    self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                    self._udp = (host, int(port))
                self._write = self._send_socket
            else:
                import serial

                device, _, baud = target.partition(",")
                self._serial = serial.Serial(device, int(baud or 115200), timeout=0, write_timeout=0.1)
                self._write = self._serial.write
        except (OSError, ValueError, ImportError) as exc:
            raise SkylocError(f"--nmea {target}: cannot open ({exc})") from None

    def _send_socket(self, data: bytes) -> None:
        if self._udp:
            self._sock.sendto(data, self._udp)
        else:
            self._sock.sendall(data)

    def send(self, fix: NavFix) -> None:
        data = "".join(sentences(fix, self.satellites, self.geoid_separation)).encode("ascii")
        try:
            self._write(data)
        except OSError as exc:
            raise SkylocError(f"--nmea {self.target}: write failed ({exc})") from None
        self.sent += 1

    def close(self) -> None:
        if hasattr(self, "_sock"):
            self._sock.close()
        if hasattr(self, "_serial"):
            self._serial.close()
