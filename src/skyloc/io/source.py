"""Everything `skyloc fly` reads, picked by `open_source`: frames in time order, each with the GPS fix of its moment.

The frame types and the `Source` protocol are in `skyloc.io.frames` (re-exported here). Readers: manifest CSV
and image folder (here), ROS bags (`skyloc.io.rosbag`), video + DJI SRT (`skyloc.io.video`), camera + MAVLink
GPS (`skyloc.io.mavlink_gps`). `paced` replays a recording at its recorded speed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from skyloc.errors import SkylocError
from skyloc.io.frames import Fix, LiveFrame, Source, paced, with_gps_loss
from skyloc.io.folder import dji_heading, read_image_folder
from skyloc.io.manifest import manifest_rows

__all__ = ["Fix", "FolderSource", "LiveFrame", "ManifestSource", "Source", "VIDEO_SUFFIXES", "open_source", "paced",
           "with_gps_loss"]

VIDEO_SUFFIXES = {".mp4", ".mov", ".avi", ".mkv", ".m4v", ".ts"}


@dataclass
class ManifestSource:
    """A manifest CSV replayed: rows with empty/NaN lat/lon are frames without a fix; missing images are skipped.

    Frames without a `time` column are `period_s` apart; a `yaw_deg` column is the frames' own heading."""

    path: Path
    period_s: float = 1.0
    description: str = ""
    altitude_datum: str = "unknown"
    skipped: int = 0

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        self.description = self.description or f"manifest {self.path}"
        for _ in manifest_rows(self.path):  # a bad row is an error now, not after the frames before it were flown
            pass

    def frames(self) -> Iterator[LiveFrame]:
        for i, row in enumerate(manifest_rows(self.path)):
            if row.path is None:
                self.skipped += 1
                continue
            t = row.time if row.time is not None else i * self.period_s
            fix = None if row.lat is None else Fix(row.lat, row.lon, row.alt, t)
            yield LiveFrame(t, row.name, fix, path=row.path, truth=fix, heading_deg=row.yaw_deg)


@dataclass
class FolderSource:
    """A folder of geotagged images replayed in capture order (frames without GPS are skipped by the reader);
    a DJI frame's XMP gimbal yaw is its own heading."""

    folder: Path
    altitude: str = "gps"
    period_s: float = 1.0
    description: str = ""
    altitude_datum: str = "msl"

    def __post_init__(self) -> None:
        self.folder = Path(self.folder)
        self.description = self.description or f"image folder {self.folder}"
        self.altitude_datum = "takeoff" if self.altitude == "relative" else "msl"

    def frames(self) -> Iterator[LiveFrame]:
        flight = read_image_folder(self.folder, self.altitude)
        for i, f in enumerate(flight.frames):
            t = f.time if f.time is not None else i * self.period_s
            fix = Fix(f.lat, f.lon, f.alt, t)
            yield LiveFrame(t, f.path.name, fix, path=f.path, truth=fix, heading_deg=dji_heading(f.path))


def open_source(path: Path | None, *, camera: str | None = None, gps: str | None = None,
                image_topic: str | None = None, fix_topic: str | None = None, rate_hz: float = 1.0,
                altitude: str = "gps") -> Source:
    """The reader for what `path` is (manifest .csv, image folder, ROS bag, video), or a camera + MAVLink GPS."""
    if camera is not None or gps is not None:
        from skyloc.io.mavlink_gps import CameraSource, MavlinkGps

        if camera is None and path is None:
            raise SkylocError("--gps mavlink:URL needs frames: a --camera (index, file or URL)")
        if gps is not None and not gps.startswith("mavlink:"):
            raise SkylocError(f"--gps: expected mavlink:URL (e.g. mavlink:udpin:0.0.0.0:14550), got {gps!r}")
        return CameraSource(camera if camera is not None else str(path),
                            MavlinkGps(gps.removeprefix("mavlink:")) if gps else None, rate_hz)
    if path is None:
        raise SkylocError("fly needs a SOURCE (manifest, image folder, ROS bag or video) or --camera")
    path = Path(path)
    if not path.exists():
        raise SkylocError(f"{path}: no such file or folder")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return ManifestSource(path)
    if suffix in (".bag", ".db3", ".mcap") or (path / "metadata.yaml").is_file():
        from skyloc.io.rosbag import BagSource

        return BagSource(path.parent if suffix in (".db3", ".mcap") else path, image_topic, fix_topic)
    if suffix in VIDEO_SUFFIXES:
        from skyloc.io.video import VideoSource

        return VideoSource(path, rate_hz=rate_hz)
    if path.is_dir():
        return FolderSource(path, altitude)
    raise SkylocError(f"{path}: not a manifest (.csv), image folder, ROS bag (.bag or ROS 2 folder) "
                      f"nor video ({', '.join(sorted(VIDEO_SUFFIXES))})")
