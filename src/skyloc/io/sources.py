"""Read a flight (GPS-tagged frames in time order) from a CSV manifest or a folder of geotagged images.

`read_flight` picks the reader by what the path is: a CSV manifest (`skyloc.io.manifest`) or a folder of
geotagged images (`skyloc.io.folder`); both readers are also importable from here, as they always were.

Altitude datum of what each reader yields (`Flight.altitude_datum`):
- `read_manifest`: "unknown" — the `alt` column is taken as written. In the shared data
  (../shared/data/*/train.csv) it is the camera's EXIF GPSAltitude, metres above mean sea level.
- `read_image_folder(altitude="gps")`: "msl" — EXIF GPSAltitude (above mean sea level per the EXIF
  spec), or DJI XMP AbsoluteAltitude where EXIF has none.
- `read_image_folder(altitude="relative")`: "takeoff" — DJI XMP RelativeAltitude, metres above the
  take-off point; every frame with a position must have it.

Policies: a manifest is written by the user, so a bad value is an error, but a row with no GPS fix (empty
or NaN lat/lon) or a missing image is skipped and counted, as a live recording has such rows. An image
folder is what a camera left, so a frame without a usable GPS position (or a corrupt file) is skipped
and listed in `Flight.skipped`; only a folder with no usable frame at all is an error. Pixels are not
decoded here (`skyloc.io.image.load_image` checks them when a frame is used); only headers are read.
"""

from __future__ import annotations

from pathlib import Path

from skyloc.errors import SkylocError
from skyloc.flight import Flight
from skyloc.io.folder import ALTITUDES, IMAGE_SUFFIXES, dji_heading, dji_yaws, read_image_folder
from skyloc.io.manifest import ManifestRow, manifest_rows, parse_time, read_manifest

__all__ = ["ALTITUDES", "IMAGE_SUFFIXES", "ManifestRow", "dji_heading", "dji_yaws", "manifest_rows", "parse_time",
           "read_flight", "read_image_folder", "read_manifest"]


def read_flight(path: Path, altitude: str = "gps") -> Flight:
    """A .csv manifest or a folder of geotagged images, by what `path` is."""
    path = Path(path)
    if altitude not in ALTITUDES:
        raise SkylocError(f"{path}: altitude must be one of {', '.join(ALTITUDES)}, not {altitude!r}")
    if path.is_dir():
        return read_image_folder(path, altitude)
    if path.is_file() and path.suffix.lower() == ".csv":
        if altitude != "gps":
            raise SkylocError(f"{path}: altitude {altitude!r} applies to image folders; a manifest's alt is used as written")
        return read_manifest(path)
    if not path.exists():
        raise SkylocError(f"{path}: no such file or folder")
    raise SkylocError(f"{path}: not a .csv manifest nor a folder of images")
