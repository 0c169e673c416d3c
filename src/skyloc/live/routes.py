"""The autopilot side of `skyloc fly`: the routes each filtered fix goes out by, and the stream that feeds them.

Routes: GPS_INPUT (`skyloc.live.gps_input`), external navigation (`skyloc.live.extnav`) and NMEA
(`skyloc.live.nmea`), the MAVLink ones over one link both ways (`skyloc.io.mavlink_gps`). The stream
(`skyloc.live.stream`) predicts the loop's last filter state to the moment of sending and hands each fix to every
route at `--mavlink-rate`. The hints (`skyloc.live.hints`) read the same link, or the source's own MAVLink GPS,
for the aircraft's altitude, attitude and heading. A new route is a module beside these and a line in
`open_autopilot`: the loop only hands the stream its snapshots.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from skyloc.io.source import Source
from skyloc.live.hints import Hints
from skyloc.live.mavlink import MavlinkConfig
from skyloc.live.report import FlyReport
from skyloc.live.stream import Altitude, Stream


@dataclass
class Autopilot:
    """The link (None without `--mavlink`) and the stream feeding the routes (None without `--mavlink` / `--nmea`)."""

    link: Any = None  # a `skyloc.io.mavlink_gps.MavlinkLink`
    stream: Stream | None = None

    def close(self, report: FlyReport) -> None:
        """Stop the stream (its counts and latencies into `report`) and close the link."""
        if self.stream is not None:
            self.stream.close()
            report.streamed, report.claimed = self.stream.sent, self.stream.claimed
            report.message_latency_ms = list(self.stream.latency_ms)
        if self.link is not None:
            self.link.close()


def open_autopilot(mavlink: MavlinkConfig | None, nmea: str | None, source: Source, hints: Hints) -> Autopilot:
    """The routes on one link, and the stream that feeds them (none without `mavlink` / `nmea`); the hints set to
    read the link (or the source's MAVLink GPS) and the stream's altitude datum. What was opened is closed again
    should a route fail to open."""
    config = mavlink or MavlinkConfig("")
    if mavlink is None and nmea is None:
        _start_hints(hints, config, None, source)
        return Autopilot()
    from skyloc.live.extnav import ExtNav
    from skyloc.live.gps_input import GpsInput
    from skyloc.live.nmea import NmeaOut

    link, routes = None, []
    try:
        if config.url:  # empty: NMEA only
            from skyloc.io.mavlink_gps import MavlinkLink

            link = MavlinkLink.open(config.url, system=config.system, component=config.component)
            if config.gps_input:
                link.own_gps = config.gps_id  # its echo of skyloc's instance is not a fix
                routes.append(GpsInput(link, config))
            if config.extnav != "none":
                routes.append(ExtNav(link, config))
        if nmea is not None:
            routes.append(NmeaOut(nmea, config.satellites, config.geoid_separation))
    except BaseException:
        for route in routes:
            route.close()
        if link is not None:
            link.close()
        raise
    _start_hints(hints, config, link, source)
    return Autopilot(link, Stream(config, routes, hints.altitude))


def _start_hints(hints: Hints, config: MavlinkConfig, link: Any, source: Source) -> None:
    link = link or getattr(source, "gps", None)
    hints.link, hints.altitude = link, Altitude(source.altitude_datum, config, link)
