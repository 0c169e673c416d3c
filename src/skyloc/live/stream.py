"""Stream, don't trickle: the sequence filter's state predicted to the moment of sending, at a fixed rate.

The loop hands `Stream.update` a `Snapshot` after every frame (the filter on the GPS fix while GPS is good, on
vision while it is lost, nothing before any map). A sender thread wakes every 1/rate s on absolute deadlines
(ArduPilot calls a GPS healthy while its average gap is under 215 ms and no two gaps in a row exceed 245 ms),
and at once when a new snapshot comes (the frame-to-message latency), predicts the constant-velocity state to
that moment and hands the `NavFix` to every output route. The accuracies are the prediction's covariance, so
they grow with the time since the last fix.

A fix is claimed only while: the last vision fix is at most `max_coast_s` old, it was inside the map, its σ
(`Estimate.sigma_m`, or the filter's own where that is NaN) and the predicted σ are at most `max_sigma_m`, and the
altitude above mean sea level is known (`Altitude`). Otherwise the routes say "no fix".
"""

from __future__ import annotations

import array
import copy
import math
import threading
import time as clock
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from skyloc.flight import Anchor
from skyloc.live.mavlink import MavlinkConfig, finite


@dataclass
class NavFix:
    """One streamed position: what every route encodes in its own messages."""

    utc: float  # POSIX seconds the position is predicted to
    lat: float
    lon: float
    alt_msl: float  # metres above mean sea level (NaN: unknown)
    vel_ned: np.ndarray  # m/s
    sigma_h: float  # 1-σ horizontal, m
    sigma_v: float  # 1-σ vertical, m
    sigma_speed: float  # 1-σ of the velocity, m/s
    heading_deg: float  # NaN when unknown
    claimed: bool  # a fix is claimed (else the routes send "no fix")
    source: str  # "gps" (the GPS's fix, filtered), "vision", or "none"
    reason: str = ""  # why no fix is claimed
    age_s: float = 0.0  # since the last fix of the source
    resets: int = 0  # times the track jumped (filter restarts): ExtNav's reset_counter


class Route(Protocol):
    """An output route: handed every streamed fix, on the sender thread."""

    def send(self, fix: NavFix) -> None: ...

    def close(self) -> None: ...


@dataclass
class Snapshot:
    """The filter after one frame, as the sender thread extrapolates it (a shallow copy: never mutated after)."""

    filter: Any  # a copy of the SequenceFilter (x, P, t)
    anchor: Anchor
    source: str  # "gps", "vision" or "none"
    read_at: float  # monotonic seconds the frame was read (its time maps to this moment)
    last_fix_t: float  # filter time of the source's last fix
    outside_map: bool = False
    fix_sigma: float = math.nan  # the localiser's own σ of the last vision fix
    heading_deg: float = math.nan
    resets: int = 0
    reason: str = ""  # for source "none"
    vision: bool = False  # a localised frame (its message's latency is counted)


class Altitude:
    """The source's altitudes to metres above mean sea level: `msl`/`unknown` as they are, `takeoff` plus
    `home_alt_msl`, `ellipsoid` minus the geoid separation (given, or alt_ellipsoid − alt of the autopilot's own
    GPS); else learnt while GPS is good as the receiver's MSL altitude minus the source's at the same moment."""

    def __init__(self, datum: str, config: MavlinkConfig, link: Any = None) -> None:
        self.datum, self.link = datum, link
        self.offset: float | None = None
        if datum in ("msl", "unknown"):
            self.offset = 0.0
        elif datum == "takeoff" and config.home_alt_msl is not None:
            self.offset = float(config.home_alt_msl)
        elif datum == "ellipsoid" and config.geoid_separation is not None:
            self.offset = -float(config.geoid_separation)
        self.fixed = self.offset is not None
        self._learnt: list[float] = []

    def learn(self, source_alt: float) -> None:
        """A frame with good GPS: compare its altitude with the receiver's (when fresh) to learn the offset."""
        receiver = getattr(self.link, "receiver", None)
        if self.fixed or receiver is None or clock.monotonic() - receiver.at > 0.5 or receiver.fix.fix_type < 3:
            return
        if self.datum == "ellipsoid" and receiver.alt_ellipsoid is not None:
            self.offset = receiver.fix.alt - receiver.alt_ellipsoid
            return
        self._learnt = (self._learnt + [receiver.fix.alt - source_alt])[-50:]
        self.offset = float(np.median(self._learnt))

    def msl(self, alt: float) -> float:
        return alt + self.offset if self.offset is not None else math.nan

    def source(self, alt_msl: float) -> float:
        """The inverse: metres above MSL → the source's datum (NaN while the offset is unknown)."""
        return alt_msl - self.offset if self.offset is not None else math.nan


class Stream:
    def __init__(self, config: MavlinkConfig, routes: list[Route], altitude: Altitude) -> None:
        self.config, self.routes, self.altitude = config, routes, altitude
        self.snapshot: Snapshot | None = None
        self.sent = 0
        self.claimed = 0
        self.latency_ms = array.array("d")  # localised frame read → its first message out
        self.failure: BaseException | None = None
        self._fresh = False
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="skyloc-stream", daemon=True)
        self._thread.start()

    def update(self, snapshot: Snapshot) -> None:
        """The filter after a frame (main thread); sent at once, then at the rate."""
        with self._lock:
            self.snapshot, self._fresh = snapshot, True
        self._wake.set()

    def navfix(self, now: float | None = None) -> NavFix:
        """The latest snapshot predicted to monotonic time `now` (default: this moment)."""
        now = clock.monotonic() if now is None else now
        utc = clock.time() - (clock.monotonic() - now)
        s = self.snapshot
        if s is None or s.filter is None or s.filter.x is None:
            return NavFix(utc, math.nan, math.nan, math.nan, np.zeros(3), math.inf, math.inf, math.inf, math.nan,
                          False, "none", s.reason if s else "no position yet")
        c = self.config
        f = copy.copy(s.filter)
        t = f.t + max(now - s.read_at, 0.0)
        f.predict(t)
        x, P = f.x, f.P
        lat, lon, alt = s.anchor.to_geodetic(x[:3])
        e, n, u, ve, vn, vu = (float(v) for v in x)
        sigma_h = math.sqrt(P[0, 0] + P[1, 1])
        alt_msl = self.altitude.msl(float(alt))
        age = t - s.last_fix_t
        reason = s.reason if s.source == "none" else ""
        if s.source == "vision":
            fix_sigma = finite(s.fix_sigma, sigma_h)
            if age > c.max_coast_s:
                reason = f"last vision fix {age:.1f} s old (> {c.max_coast_s:g} s)"
            elif s.outside_map:
                reason = "outside the map"
            elif max(fix_sigma, sigma_h) > c.max_sigma_m:
                reason = f"σ {max(fix_sigma, sigma_h):.1f} m (> {c.max_sigma_m:g} m)"
        if not reason and not math.isfinite(alt_msl):
            reason = f"altitude above MSL unknown (datum {self.altitude.datum}: --home-alt-msl or --geoid-separation)"
        return NavFix(utc, float(lat), float(lon), alt_msl, np.array([vn, ve, -vu]), sigma_h,
                      math.sqrt(P[2, 2]), math.sqrt(P[3, 3] + P[4, 4] + P[5, 5]), s.heading_deg, not reason,
                      s.source, reason, max(age, 0.0), s.resets)

    def _run(self) -> None:
        period = 1.0 / self.config.rate_hz
        next_at = clock.monotonic()
        while not self._stop.is_set():
            self._wake.wait(max(next_at - clock.monotonic(), 0.0))
            self._wake.clear()
            if self._stop.is_set():
                return
            now = clock.monotonic()
            if now < next_at and not self._fresh:
                continue
            with self._lock:
                fresh, self._fresh = self._fresh, False
                snapshot = self.snapshot
            try:
                fix = self.navfix(now)
                for route in self.routes:
                    route.send(fix)
            except BaseException as exc:  # handed to the loop
                self.failure = exc
                return
            self.sent += 1
            self.claimed += fix.claimed
            if fresh and snapshot is not None and snapshot.vision:
                self.latency_ms.append((clock.monotonic() - snapshot.read_at) * 1e3)
            next_at += period
            if fresh or next_at <= now:  # a new fix went out early (or the thread fell behind): a period after it
                next_at = now + period

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(2.0)
        for route in self.routes:
            route.close()

