"""What the aircraft knows about a query frame besides its image: its altitude, heading and attitude.

In flight both are known when GPS is lost: the altitude from the barometer, the last GPS fix or MAVLink
`ALTITUDE` / `GLOBAL_POSITION_INT`, the heading from the compass (`ATTITUDE` yaw) or the filter's track. The
registration uses them to turn and scale the query to each candidate training frame before matching
(`skyloc.search.verify`): a UAV that comes home 50 % higher than it learnt sees the ground at two thirds of the
resolution, and learned features (XFeat) are neither rotation- nor much scale-invariant. The attitude (roll and
pitch, MAVLink `ATTITUDE`, or a gimbal's) goes into the query camera's pose (`registration.camera.locate`): high up, a
degree of tilt moves the image centre h·tan 1° (23 m at 1,300 m), which the images hardly tell from a shift.
Unknown is NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Hint:
    """`alt`: metres, in the same datum as the map's GPS altitudes (the map's manifest altitudes); `heading_deg`:
    compass azimuth (degrees clockwise from north) of the image's "up" (for a camera fixed nadir, the nose);
    `alt_assumed`: the altitude is an assumption (the last GPS fix's, held), not a measurement: where the query
    registers nowhere at its scale, the scale search still runs; `roll_deg`, `pitch_deg`: the camera's attitude
    (aerospace roll and pitch, as `skyloc.registration.camera.rotation`)."""

    alt: float = math.nan
    heading_deg: float = math.nan
    alt_assumed: bool = False
    roll_deg: float = math.nan
    pitch_deg: float = math.nan

    @property
    def has_alt(self) -> bool:
        return math.isfinite(self.alt)

    @property
    def has_heading(self) -> bool:
        return math.isfinite(self.heading_deg)

    @property
    def attitude_rad(self) -> tuple[float, float]:
        """(roll, pitch) in radians, NaN where unknown."""
        return math.radians(self.roll_deg), math.radians(self.pitch_deg)
