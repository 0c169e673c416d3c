"""What every reader of `skyloc fly` yields, and what a stream of it can be put through.

A `Source` yields `LiveFrame`s in time order: the time (seconds, POSIX where the recording says so), the image
(decoded, or a file to decode), the GPS `Fix` the UAV had then (None: no fix), the source's own heading where it
records one and, for recordings, the truth.
The readers (`skyloc.io.source`, `skyloc.io.rosbag`, `skyloc.io.video`, `skyloc.io.mavlink_gps`) import this
module; `skyloc.io.source.open_source`, above them, picks one for a path.
"""

from __future__ import annotations

import dataclasses
import math
import time as clock
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Protocol

import numpy as np


@dataclass(frozen=True)
class Fix:
    """A GPS fix: WGS-84 degrees, metres (the source's altitude datum), its time, and its quality."""

    lat: float
    lon: float
    alt: float
    time: float
    fix_type: int = 3  # 0–1 none, 2 2-D, 3 3-D and better (MAVLink GPS_FIX_TYPE numbering)
    satellites: int | None = None


@dataclass
class LiveFrame:
    time: float  # seconds
    name: str  # a file name, or a made-up one for streams: what the CSV and the map record
    fix: Fix | None  # what the UAV's GPS said at this frame (None: nothing)
    image: np.ndarray | None = None  # RGB uint8, or None with `path` set (decoded by the consumer)
    path: Path | None = None
    truth: Fix | None = None  # where the frame really was, when a recording knows (replays keep it under --gps-loss)
    heading_deg: float = math.nan  # the source's own heading of the image's "up" at this frame (compass degrees:
    # a manifest's yaw_deg, DJI's GimbalYawDegree), for the query's hint; NaN: the source has none


class Source(Protocol):
    """A live or recorded stream of frames."""

    description: str  # for messages: what is read
    altitude_datum: str  # "msl", "takeoff", "ellipsoid" or "unknown"

    def frames(self) -> Iterator[LiveFrame]: ...


def paced(frames: Iterable[LiveFrame], speed: str = "realtime") -> Iterator[LiveFrame]:
    """Yield frames no sooner than their recorded times allow ("realtime"), or as fast as they come ("max")."""
    start_wall = start_time = None
    for frame in frames:
        if speed == "realtime":
            if start_wall is None:
                start_wall, start_time = clock.monotonic(), frame.time
            wait = (frame.time - start_time) - (clock.monotonic() - start_wall)
            if wait > 0:
                clock.sleep(wait)
        yield frame


def with_gps_loss(frames: Iterable[LiveFrame], start: float, end: float | None = None) -> Iterator[LiveFrame]:
    """Cut GPS from `start` to `end` seconds after the first frame (open-ended without `end`); truth stays."""
    first = None
    for frame in frames:
        first = frame.time if first is None else first
        t = frame.time - first
        yield dataclasses.replace(frame, fix=None) if t >= start and (end is None or t < end) else frame
