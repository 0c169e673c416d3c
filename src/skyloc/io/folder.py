"""Read a flight from a folder of geotagged images: EXIF GPS, else DJI's XMP, in capture-time order.

An image folder is what a camera left, so a frame without a usable GPS position (or a corrupt or truncated file)
is skipped and listed in `Flight.skipped`; only a folder with no usable frame at all is an error. Only headers are
read (the pixels are checked by `skyloc.io.image.load_image` when a frame is used). Altitude datum:
`altitude="gps"` gives "msl" (EXIF GPSAltitude, above mean sea level per the EXIF spec, or DJI XMP
AbsoluteAltitude where EXIF has none); `altitude="relative"` gives "takeoff" (DJI XMP RelativeAltitude, metres
above the take-off point; every frame with a position must have it). DJI's XMP yaws give the live hints a heading
(`dji_heading`).
"""

from __future__ import annotations

import logging
import math
import re
from pathlib import Path

import exifread

from skyloc.errors import SkylocError
from skyloc.flight import Flight, Frame, check_position
from skyloc.io.image import first_scan_offset, image_format, jpeg_is_complete, png_is_complete
from skyloc.io.manifest import finite_float, parse_time

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff"}
ALTITUDES = ("gps", "relative")
_XMP_SCAN_BYTES = 256 * 1024  # where to look for an XMP packet in files that are not JPEG
_TAIL_BYTES = 64 * 1024  # how much of a JPEG's end to search for its EOI marker

logging.getLogger("exifread").setLevel(logging.ERROR)  # it warns on every odd tag of a long flight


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
        lat, lon = finite_float(dji.get("gpslatitude")), finite_float(dji.get("gpslongitude", dji.get("gpslongtitude")))
    if lat is None or lon is None:
        return None, "no GPS position in EXIF or DJI XMP"
    if str(tags.get("GPS GPSStatus", "")).strip().upper() == "V":
        return None, "GPS status is void (no fix)"
    if lat == 0.0 and lon == 0.0:
        return None, "GPS position is 0, 0 (no fix)"
    if altitude == "relative":
        alt = finite_float(dji.get("relativealtitude"))
        if alt is None:
            raise SkylocError(f"{path}: no DJI RelativeAltitude in XMP (needed for relative altitude)")
    else:
        alt = _exif_altitude(tags)
        if alt is None:
            alt = finite_float(dji.get("absolutealtitude"))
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
    yaws = {name.lower(): finite_float(fields.get(name.lower())) for name in DJI_YAWS}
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
