"""Read a flight (GPS-tagged frames in time order) from a CSV manifest or a folder of geotagged images.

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

import csv
import logging
import math
import re
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator

import exifread

from skyloc.errors import SkylocError
from skyloc.flight import Flight, Frame, check_position
from skyloc.io.image import first_scan_offset, image_format, jpeg_is_complete, png_is_complete

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff"}
ALTITUDES = ("gps", "relative")
_REQUIRED = ("file", "lat", "lon", "alt")
_XMP_SCAN_BYTES = 256 * 1024  # where to look for an XMP packet in files that are not JPEG
_TAIL_BYTES = 64 * 1024  # how much of a JPEG's end to search for its EOI marker
_NO_FIX = {"", "nan", "-nan", "+nan"}  # a lat/lon cell that means "no GPS fix at this frame"

logging.getLogger("exifread").setLevel(logging.ERROR)  # it warns on every odd tag of a long flight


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


# --- manifest ---------------------------------------------------------------------------------

def read_manifest(csv_path: Path) -> Flight:
    """Frames listed in a CSV (columns file, lat, lon, alt, optional time), in the CSV's row order.

    `file` is relative to the CSV's folder, or else to an images/ folder beside it. `time` is float
    seconds, EXIF style "YYYY:MM:DD HH:MM:SS" or ISO 8601 (naive times read as UTC), or empty.
    A row with empty or NaN lat/lon (no GPS fix at that frame) or whose image file is missing is skipped
    and listed in `Flight.skipped`; any other bad value is an error.
    """
    csv_path = Path(csv_path)
    frames: list[Frame] = []
    skipped: list[tuple[str, str]] = []
    for row in manifest_rows(csv_path):
        if row.skip:
            skipped.append((row.name, row.skip))
        else:
            frames.append(Frame(path=row.path, lat=row.lat, lon=row.lon, alt=row.alt, time=row.time,
                                fov_deg=row.fov_deg))
    if not frames:
        first = f" (e.g. {skipped[0][0]}: {skipped[0][1]})" if skipped else ""
        raise SkylocError(f"{csv_path}: no frames{first}")
    return Flight(frames=frames, source=csv_path, altitude_datum="unknown", skipped=skipped)


@dataclass
class ManifestRow:
    """One manifest row as read: a frame with or without a GPS fix, or a row to skip and why."""

    name: str
    path: Path | None  # None when the image file is missing
    lat: float | None  # None: no fix at this frame
    lon: float | None
    alt: float | None
    time: float | None
    skip: str = ""  # why `learn` cannot use the row ("" when it can)
    fov_deg: float | None = None  # optional column: the camera's horizontal field of view (the simulator writes it)
    yaw_deg: float = math.nan  # optional column: compass heading of the image's "up" (the simulator writes it)


def manifest_rows(csv_path: Path) -> Iterator[ManifestRow]:
    """Every row of a manifest, in order (the live replay also needs the rows without a fix)."""
    csv_path = Path(csv_path)
    if not csv_path.is_file():
        raise SkylocError(f"{csv_path}: no such manifest file")
    try:
        with open(csv_path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None:
                raise SkylocError(f"{csv_path}: empty manifest (no header line)")
            columns = {name.strip().lower(): i for i, name in enumerate(header)}
            missing = [c for c in _REQUIRED if c not in columns]
            if missing:
                raise SkylocError(f"{csv_path}: header lacks column(s) {', '.join(missing)} "
                                  f"(needs file, lat, lon, alt; optional time)")
            for row in reader:
                if any(cell.strip() for cell in row):
                    yield _manifest_row(csv_path, reader.line_num, row, columns)
    except UnicodeDecodeError as exc:
        raise SkylocError(f"{csv_path}: not a UTF-8 text file ({exc.reason})") from None
    except csv.Error as exc:
        raise SkylocError(f"{csv_path}: malformed CSV ({exc})") from None


def _manifest_row(csv_path: Path, line: int, row: list[str], columns: dict[str, int]) -> ManifestRow:
    """One manifest row → ManifestRow; SkylocError naming the CSV, the line and the file on a bad value."""
    def cell(name: str) -> str:
        i = columns.get(name)
        return row[i].strip() if i is not None and i < len(row) else ""

    name = cell("file")
    where = f"{csv_path}: line {line}"
    if not name:
        raise SkylocError(f"{where}: empty file name")
    where = f"{where} ({name})"
    candidates = [csv_path.parent / name, csv_path.parent / "images" / name]
    path = next((p for p in candidates if p.is_file()), None)
    text = cell("time")
    time = None
    if text:
        time = parse_time(text)
        if time is None:
            raise SkylocError(f"{where}: time {text!r} is neither seconds, 'YYYY:MM:DD HH:MM:SS' nor ISO 8601")
    yaw = math.nan
    if cell("yaw_deg") and cell("yaw_deg").lower() not in _NO_FIX:
        yaw = _float(cell("yaw_deg"))
        if yaw is None:
            raise SkylocError(f"{where}: yaw_deg is not a heading in degrees ({cell('yaw_deg')!r})")
    if cell("lat").lower() in _NO_FIX or cell("lon").lower() in _NO_FIX:
        return ManifestRow(name, path, None, None, None, time, f"line {line}: no GPS fix (empty or NaN lat/lon)",
                           yaw_deg=yaw)
    values = []
    for key in ("lat", "lon", "alt"):
        text = cell(key)
        try:
            values.append(float(text))
        except ValueError:
            raise SkylocError(f"{where}: {key} is not a number ({text!r})") from None
    check_position(*values, where)
    fov = None
    if cell("fov_deg"):
        try:
            fov = float(cell("fov_deg"))
        except ValueError:
            fov = float("nan")
        if not 0 < fov < 180:
            raise SkylocError(f"{where}: fov_deg is not a field of view in degrees ({cell('fov_deg')!r})")
    skip = "" if path is not None else f"line {line}: image not found (looked for {candidates[0]} and {candidates[1]})"
    return ManifestRow(name, path, values[0], values[1], values[2], time, skip, fov, yaw)


def parse_time(text: str) -> float | None:
    """Float seconds, EXIF 'YYYY:MM:DD HH:MM:SS[.fff]' or ISO 8601 → POSIX seconds (naive = UTC); None if neither."""
    text = text.strip()
    try:
        value = float(text)
        return value if math.isfinite(value) else None
    except ValueError:
        pass
    exif = re.fullmatch(r"(\d{4}):(\d{2}):(\d{2})([ T].*)", text)
    if exif:
        text = f"{exif[1]}-{exif[2]}-{exif[3]}{exif[4]}"
    try:
        stamp = datetime.fromisoformat(text.replace("Z", "+00:00") if text.endswith("Z") else text)
    except ValueError:
        return None
    if stamp.tzinfo is None:
        stamp = stamp.replace(tzinfo=timezone.utc)
    return stamp.timestamp()


# --- image folder -----------------------------------------------------------------------------

def read_image_folder(folder: Path, altitude: str = "gps") -> Flight:
    """Every image in `folder` (not recursive) with its EXIF/DJI-XMP GPS position, in capture-time order.

    Frames without a usable position, and unreadable or truncated files, are skipped and listed in
    `Flight.skipped`. Order: by capture time, ties by file name; if some frame has no time, all are
    ordered by file name (natural order: IMG_9 before IMG_10).
    """
    folder = Path(folder)
    if altitude not in ALTITUDES:
        raise SkylocError(f"{folder}: altitude must be one of {', '.join(ALTITUDES)}, not {altitude!r}")
    if not folder.is_dir():
        raise SkylocError(f"{folder}: no such folder")
    files = sorted((p for p in folder.iterdir()
                    if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".") and p.is_file()),
                   key=lambda p: _natural_key(p.name))
    if not files:
        raise SkylocError(f"{folder}: no images (.jpg, .jpeg, .png, .tif, .tiff)")
    frames: list[Frame] = []
    skipped: list[tuple[str, str]] = []
    for path in files:
        frame, reason = _image_frame(path, altitude)
        if frame is None:
            skipped.append((path.name, reason))
        else:
            frames.append(frame)
    if not frames:
        first = f" (e.g. {skipped[0][0]}: {skipped[0][1]})" if skipped else ""
        raise SkylocError(f"{folder}: no image with a GPS position{first}")
    if all(f.time is not None for f in frames):
        frames.sort(key=lambda f: (f.time, _natural_key(f.path.name)))
    datum = "takeoff" if altitude == "relative" else "msl"
    return Flight(frames=frames, source=folder, altitude_datum=datum, skipped=skipped)


def _image_frame(path: Path, altitude: str) -> tuple[Frame | None, str]:
    """(Frame, "") for a usable image, or (None, why it is skipped). SkylocError only for a missing RelativeAltitude."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(_XMP_SCAN_BYTES)
            kind = image_format(head[:8])
            if kind == "other":
                return None, "not a JPEG, PNG or TIFF file"
            if not _is_complete(fh, kind, head):
                return None, "image file is truncated"
            fh.seek(0)
            try:
                tags = exifread.process_file(fh, details=False, extract_thumbnail=False)
            except Exception as exc:  # exifread raises assorted errors on corrupt EXIF
                return None, f"unreadable EXIF ({type(exc).__name__}: {exc})"
            xmp = _jpeg_xmp(fh) if kind == "jpeg" else _scan_xmp(head)
    except OSError as exc:
        return None, f"cannot read file ({exc.strerror or exc})"
    dji = _dji_fields(xmp)
    lat, lon = _exif_latlon(tags)
    if lat is None:
        lat, lon = _float(dji.get("gpslatitude")), _float(dji.get("gpslongitude", dji.get("gpslongtitude")))
    if lat is None or lon is None:
        return None, "no GPS position in EXIF or DJI XMP"
    if str(tags.get("GPS GPSStatus", "")).strip().upper() == "V":
        return None, "GPS status is void (no fix)"
    if lat == 0.0 and lon == 0.0:
        return None, "GPS position is 0, 0 (no fix)"
    if altitude == "relative":
        alt = _float(dji.get("relativealtitude"))
        if alt is None:
            raise SkylocError(f"{path}: no DJI RelativeAltitude in XMP (needed for relative altitude)")
    else:
        alt = _exif_altitude(tags)
        if alt is None:
            alt = _float(dji.get("absolutealtitude"))
        if alt is None:
            return None, "no GPS altitude in EXIF or DJI XMP"
    try:
        check_position(lat, lon, alt, path.name)
    except SkylocError as exc:
        return None, str(exc).removeprefix(f"{path.name}: ")
    return Frame(path=path, lat=lat, lon=lon, alt=alt, time=_exif_time(tags)), ""


DJI_YAWS = ("GimbalYawDegree", "FlightYawDegree")  # where the camera's top points; the aircraft's nose


def dji_yaws(path: Path) -> dict[str, float]:
    """A DJI frame's XMP yaws (degrees) under their lower-case `DJI_YAWS` names, NaN where missing or unreadable;
    empty for a file that is not a JPEG."""
    if Path(path).suffix.lower() not in (".jpg", ".jpeg"):
        return {}
    try:
        with open(path, "rb") as fh:
            fields = _dji_fields(_jpeg_xmp(fh))
    except OSError:
        return {}
    yaws = {name.lower(): _float(fields.get(name.lower())) for name in DJI_YAWS}
    return {name: math.nan if value is None else value for name, value in yaws.items()}


def dji_heading(path: Path) -> float:
    """A DJI frame's heading of the image's "up" from its XMP (GimbalYawDegree: where the camera's top points,
    for a nadir camera the image's up; else FlightYawDegree, the nose); NaN where the file has neither."""
    found = [value for value in dji_yaws(path).values() if math.isfinite(value)]
    return found[0] % 360.0 if found else math.nan


def _is_complete(fh, kind: str, head: bytes) -> bool:
    """Cheap end-marker check (no decoding): a PNG's IEND, a JPEG's EOI after its first scan.

    Only the file's tail is read, unless the EOI is not there (a broken file, or a large trailer
    such as a motion photo): then the whole file is searched.
    """
    if kind not in ("jpeg", "png"):
        return True
    size = fh.seek(0, 2)
    start = max(0, size - _TAIL_BYTES)
    fh.seek(start)
    tail = fh.read()
    if kind == "png":
        return png_is_complete(tail)
    sos = first_scan_offset(head)
    if 0 <= sos <= start and b"\xff\xd9" in tail:
        return True
    fh.seek(0)
    return jpeg_is_complete(fh.read())


def _natural_key(name: str) -> list:
    """Sort key that orders digit runs by value: IMG_9.jpg before IMG_10.jpg."""
    return [(0, int(part), "") if part.isdigit() else (1, 0, part.lower()) for part in re.split(r"(\d+)", name)]


def _ratio(value) -> float | None:
    """One exifread Ratio (or int) → float; None for 0/0 and the like."""
    num, den = getattr(value, "num", value), getattr(value, "den", 1)
    try:
        return float(num) / float(den) if den else None
    except (TypeError, ValueError):
        return None


def _dms(tag) -> float | None:
    """exifread degrees/minutes/seconds tag → decimal degrees (unsigned)."""
    parts = [_ratio(v) for v in getattr(tag, "values", [])]
    if not parts or any(p is None for p in parts):
        return None
    return sum(p / 60.0 ** i for i, p in enumerate(parts[:3]))


def _exif_latlon(tags: dict) -> tuple[float | None, float | None]:
    """Signed lat, lon from EXIF GPS tags, or (None, None)."""
    lat, lon = _dms(tags.get("GPS GPSLatitude")), _dms(tags.get("GPS GPSLongitude"))
    if lat is None or lon is None:
        return None, None
    if str(tags.get("GPS GPSLatitudeRef", "N")).strip().upper().startswith("S"):
        lat = -lat
    if str(tags.get("GPS GPSLongitudeRef", "E")).strip().upper().startswith("W"):
        lon = -lon
    return lat, lon


def _exif_altitude(tags: dict) -> float | None:
    """EXIF GPSAltitude in metres, negative when GPSAltitudeRef says below sea level."""
    tag = tags.get("GPS GPSAltitude")
    if tag is None or not tag.values:
        return None
    alt = _ratio(tag.values[0])
    if alt is None:
        return None
    ref = tags.get("GPS GPSAltitudeRef")
    ref_values = getattr(ref, "values", [0]) or [0]
    return -alt if str(ref_values[0]).strip() in ("1", "\x01") else alt


def _exif_time(tags: dict) -> float | None:
    """Capture time as POSIX seconds: DateTimeOriginal (+ sub-seconds), else DateTime, else GPS date/time."""
    for key, sub in (("EXIF DateTimeOriginal", "EXIF SubSecTimeOriginal"), ("Image DateTime", "EXIF SubSecTime")):
        text = str(tags.get(key, "")).strip().rstrip("\x00")
        if text:
            stamp = parse_time(text)
            if stamp is not None:
                fraction = str(tags.get(sub, "")).strip()
                return stamp + (float(f"0.{fraction}") if fraction.isdigit() else 0.0)
    date, clock = tags.get("GPS GPSDate"), tags.get("GPS GPSTimeStamp")
    if date is not None and clock is not None and len(clock.values) == 3:
        parts = [_ratio(v) for v in clock.values]
        day = parse_time(f"{str(date).strip()} 00:00:00")
        if day is not None and all(p is not None for p in parts):
            return day + parts[0] * 3600 + parts[1] * 60 + parts[2]
    return None


def _jpeg_xmp(fh) -> str:
    """Text of the XMP packet(s) in a JPEG's APP1 segments (walks the markers up to the image data)."""
    xmp_header = b"http://ns.adobe.com/xap/1.0/\x00"
    packets = []
    fh.seek(2)
    while True:
        marker = fh.read(4)
        if len(marker) < 4 or marker[0] != 0xFF or marker[1] in (0xDA, 0xD9):
            break
        length = int.from_bytes(marker[2:4], "big")
        if length < 2:
            break
        if marker[1] == 0xE1:
            body = fh.read(length - 2)
            if body.startswith(xmp_header):
                packets.append(body[len(xmp_header):].decode("utf-8", "replace"))
        else:
            fh.seek(length - 2, 1)
    return "\n".join(packets)


def _scan_xmp(head: bytes) -> str:
    """XMP packet found anywhere in a file's first bytes (PNG iTXt, TIFF tag 700)."""
    start = head.find(b"<x:xmpmeta")
    if start < 0:
        return ""
    end = head.find(b"</x:xmpmeta>", start)
    return head[start:end if end > 0 else len(head)].decode("utf-8", "replace")


def _dji_fields(xmp: str) -> dict[str, str]:
    """drone-dji:Name values from an XMP packet, attribute or element form, keys lower-cased."""
    fields = {m[1].lower(): m[2] for m in re.finditer(r'drone-dji:(\w+)\s*=\s*"([^"]*)"', xmp)}
    fields.update({m[1].lower(): m[2] for m in re.finditer(r"<drone-dji:(\w+)>([^<]*)</drone-dji:\1>", xmp)})
    return fields


def _float(text: str | None) -> float | None:
    """'+40.10' → 40.1; None for missing, non-numeric or non-finite text."""
    try:
        value = float(text.strip())
    except (AttributeError, ValueError):
        return None
    return value if math.isfinite(value) else None
