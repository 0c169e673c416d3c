"""What the aircraft knows about each frame it localises: its altitude and heading, as the query's `Hint`.

The registration scales the query to each candidate's ground resolution by the altitude and turns it to the
candidate's heading (`skyloc.search.verify`); a UAV coming home 50 % higher than it learnt sees the ground at two
thirds of the resolution. Sources, the first one known is taken:
- altitude: the autopilot's over the MAVLink link (GLOBAL_POSITION_INT, ALTITUDE or VFR_HUD: above mean sea level,
  its EKF's, which is barometer-based while GPS is lost), brought to the map's datum by the offset the stream
  learns while GPS is good (`skyloc.live.stream.Altitude`, the one GPS_INPUT uses); else, with `hold_altitude`,
  the last good GPS fix's altitude — the assumption that the UAV holds its altitude while GPS is lost, wrong for
  one that climbs or descends (an RTH climb after the loss): such a hint is marked assumed, so a query that
  registers nowhere at its scale still gets the scale search; turn it off with `--no-held-altitude`;
- heading: the autopilot's ATTITUDE yaw; else the source's own per-frame heading (a manifest's `yaw_deg`, DJI's
  GimbalYawDegree); else, with `track_heading`, the filter's direction of travel when it moves faster than
  `min_track_speed_mps` (the nose of a UAV flying forward; `--no-track-heading` for one that flies sideways).
  ORB and SIFT are rotation-invariant: learned features (XFeat) are turned by it, and ORB's upright retry steered
  by it;
- attitude (roll and pitch, which the query's PnP is pulled to): the autopilot's ATTITUDE, only with
  `camera_mount = "fixed"` (`--camera-mount fixed`: a camera fixed to the airframe looking down, image "up" to the
  nose, so the body's attitude is the camera's). Behind a gimbal (the default) the body's attitude is not the
  camera's, and none is passed.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from skyloc.errors import SkylocError
from skyloc.hint import Hint
from skyloc.io.frames import LiveFrame
from skyloc.live.stream import Altitude


@dataclass
class HintConfig:
    enabled: bool = True  # --no-hints: localise from the images alone
    hold_altitude: bool = True  # without a link's altitude, assume the last good GPS fix's is held
    track_heading: bool = True  # without yaw from the link or the source, the filter's direction of travel
    min_track_speed_mps: float = 2.0  # slower than this the track says nothing of the heading
    max_age_s: float = 1.0  # a link's altitude or yaw older than this is not used
    camera_mount: str = "gimbal"  # "fixed": the camera is fixed to the airframe, so ATTITUDE's roll/pitch are its own

    def __post_init__(self) -> None:
        if self.camera_mount not in ("gimbal", "fixed"):
            raise SkylocError(f"camera mount {self.camera_mount!r}: use 'gimbal' or 'fixed'")


@dataclass(frozen=True)
class Reading:
    """What the autopilot said as a frame was read (the link's latest, when fresh): its altitude above MSL and the
    message it came in, its yaw as a compass heading, its roll and pitch (degrees)."""

    alt_msl: float = math.nan
    alt_from: str = "none"
    heading_deg: float = math.nan
    roll_deg: float = math.nan
    pitch_deg: float = math.nan


@dataclass
class Hints:
    """Builds each localised frame's `Hint` and counts where its parts came from (`used`). The link is read as each
    frame is read (`read`, on the reader thread: the frame's moment, not the later one it is localised at)."""

    config: HintConfig = field(default_factory=HintConfig)
    altitude: Altitude | None = None  # source datum ↔ MSL (the map's datum is its source's)
    link: Any = None  # a `skyloc.io.mavlink_gps.MavlinkLink`, or None
    held_alt: float = math.nan  # the last good GPS fix's altitude (source datum)
    used: Counter = field(default_factory=Counter)

    def learn(self, alt: float) -> None:
        """A frame with good GPS at altitude `alt` (the source's datum)."""
        self.held_alt = float(alt)

    def read(self) -> Reading:
        """The link's fresh altitude and yaw now (nothing without a link or with hints off)."""
        if self.link is None or not self.config.enabled:
            return Reading()
        found = self.link.altitude_msl(self.config.max_age_s)
        alt, alt_from = found if found is not None else (math.nan, "none")
        roll, pitch = self.link.attitude_deg(self.config.max_age_s) if self.config.camera_mount == "fixed" \
            else (math.nan, math.nan)
        return Reading(alt, alt_from, self.link.heading_deg(self.config.max_age_s), roll, pitch)

    def hint(self, frame: LiveFrame, reading: Reading | None = None,
             velocity_en: np.ndarray | None = None) -> Hint | None:
        """The hint for `frame` from the link's `reading` at the frame, what the source says and the filter's
        east/north velocity (m/s, when it has one)."""
        c = self.config
        if not c.enabled:
            return None
        reading = reading or Reading()
        alt = self.altitude.source(reading.alt_msl) if self.altitude is not None else math.nan
        alt_from = reading.alt_from if math.isfinite(alt) else "none"
        if not math.isfinite(alt) and c.hold_altitude and math.isfinite(self.held_alt):
            alt, alt_from = self.held_alt, "held"
        heading = reading.heading_deg
        heading_from = "ATTITUDE" if math.isfinite(heading) else "none"
        if not math.isfinite(heading) and math.isfinite(frame.heading_deg):
            heading, heading_from = frame.heading_deg % 360.0, "source"
        if not math.isfinite(heading) and c.track_heading and velocity_en is not None \
                and np.hypot(*velocity_en) >= c.min_track_speed_mps:
            heading, heading_from = math.degrees(math.atan2(velocity_en[0], velocity_en[1])) % 360.0, "track"
        self.used[f"altitude {alt_from}"] += 1
        self.used[f"heading {heading_from}"] += 1
        if math.isfinite(reading.roll_deg) and math.isfinite(reading.pitch_deg):
            self.used["attitude ATTITUDE"] += 1
        return Hint(alt, heading, alt_from == "held", reading.roll_deg, reading.pitch_deg)
