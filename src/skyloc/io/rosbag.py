"""Frames and fixes from a ROS 1 (.bag) or ROS 2 (folder, .db3/.mcap) recording, read with `rosbags` (no ROS).

Images: sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) or sensor_msgs/CompressedImage (JPEG/PNG).
Fixes: sensor_msgs/NavSatFix; status < 0 (STATUS_NO_FIX) is no fix. Each image is paired with the fix nearest
in time (header stamps; the bag's receive time where a stamp is zero) within `tolerance_s`, else it has none.
Topics default to the only image topic and the only NavSatFix topic; with several, name them.
NavSatFix altitude is above the WGS-84 ellipsoid (REP 145): the altitude datum is "ellipsoid".
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from skyloc.errors import SkylocError
from skyloc.io.frames import Fix, LiveFrame

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
FIX_TYPE = "sensor_msgs/msg/NavSatFix"
_CHANNELS = {"rgb8": (3, None), "bgr8": (3, cv2.COLOR_BGR2RGB), "rgba8": (4, cv2.COLOR_RGBA2RGB),
             "bgra8": (4, cv2.COLOR_BGRA2RGB), "mono8": (1, cv2.COLOR_GRAY2RGB)}


def _stamp(msg, bag_ns: int) -> float:
    stamp = msg.header.stamp
    seconds = stamp.sec + stamp.nanosec * 1e-9
    return seconds if seconds > 0 else bag_ns * 1e-9


def decode_image(msg, where: str) -> np.ndarray:
    """A sensor_msgs Image or CompressedImage → RGB uint8."""
    if msg.__msgtype__.endswith("CompressedImage"):
        image = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise SkylocError(f"{where}: compressed image ({msg.format!r}) cannot be decoded")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if msg.encoding not in _CHANNELS:
        raise SkylocError(f"{where}: image encoding {msg.encoding!r} is not one of {', '.join(_CHANNELS)}")
    channels, conversion = _CHANNELS[msg.encoding]
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if msg.step < msg.width * channels or len(data) < msg.step * msg.height:
        raise SkylocError(f"{where}: image data ({len(data)} bytes) is shorter than {msg.height} rows of {msg.step}")
    rows = data[:msg.step * msg.height].reshape(msg.height, msg.step)[:, :msg.width * channels]
    image = rows.reshape(msg.height, msg.width, channels) if channels > 1 else rows.reshape(msg.height, msg.width)
    return np.ascontiguousarray(image if conversion is None else cv2.cvtColor(image, conversion))


@dataclass
class BagSource:
    path: Path
    image_topic: str | None = None
    fix_topic: str | None = None
    tolerance_s: float = 0.5
    description: str = ""
    altitude_datum: str = "ellipsoid"

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        self.description = self.description or f"ROS bag {self.path}"

    def _reader(self):
        from rosbags.highlevel import AnyReader

        if not self.path.exists():
            raise SkylocError(f"{self.path}: no such bag")
        try:
            return AnyReader([self.path])
        except Exception as exc:  # rosbags raises its own error types for every kind of broken bag
            raise SkylocError(f"{self.path}: not a readable ROS bag ({exc})") from None

    @staticmethod
    def _pick(connections, types: tuple[str, ...], wanted: str | None, what: str, path: Path) -> str:
        topics = sorted({c.topic for c in connections if c.msgtype in types})
        if wanted is not None:
            if wanted not in topics:
                raise SkylocError(f"{path}: no {what} topic {wanted!r} (the bag has: {', '.join(topics) or 'none'})")
            return wanted
        if len(topics) != 1:
            raise SkylocError(f"{path}: {'no' if not topics else 'several'} {what} topics"
                              f"{': ' + ', '.join(topics) if topics else ''}; name one")
        return topics[0]

    def frames(self) -> Iterator[LiveFrame]:
        try:
            with self._reader() as reader:
                image_topic = self._pick(reader.connections, IMAGE_TYPES, self.image_topic, "image", self.path)
                fix_topic = self._pick(reader.connections, (FIX_TYPE,), self.fix_topic, "NavSatFix", self.path)
                fixes: list[Fix | None] = []
                times: list[float] = []
                for connection, bag_ns, raw in reader.messages([c for c in reader.connections if c.topic == fix_topic]):
                    msg = reader.deserialize(raw, connection.msgtype)
                    t = _stamp(msg, bag_ns)
                    good = msg.status.status >= 0 and np.isfinite([msg.latitude, msg.longitude, msg.altitude]).all()
                    times.append(t)
                    fixes.append(Fix(msg.latitude, msg.longitude, msg.altitude, t) if good else None)
                order = np.argsort(times, kind="stable")
                times, fixes = [times[i] for i in order], [fixes[i] for i in order]
                images = [c for c in reader.connections if c.topic == image_topic]
                for n, (connection, bag_ns, raw) in enumerate(reader.messages(images)):
                    msg = reader.deserialize(raw, connection.msgtype)
                    t = _stamp(msg, bag_ns)
                    fix = self._nearest(times, fixes, t)
                    yield LiveFrame(t, f"{image_topic.strip('/').replace('/', '_')}_{n:06d}", fix,
                                    image=decode_image(msg, f"{self.path}: {image_topic} message {n}"), truth=fix)
        except SkylocError:
            raise
        except Exception as exc:
            raise SkylocError(f"{self.path}: cannot read the bag ({type(exc).__name__}: {exc})") from None

    def _nearest(self, times: list[float], fixes: list[Fix | None], t: float) -> Fix | None:
        i = bisect.bisect_left(times, t)
        best = min((j for j in (i - 1, i) if 0 <= j < len(times)), key=lambda j: abs(times[j] - t), default=None)
        if best is None or abs(times[best] - t) > self.tolerance_s:
            return None
        return fixes[best]
