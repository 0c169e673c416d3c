"""Read a flight from a CSV manifest (columns file, lat, lon, alt; optional time, fov_deg, yaw_deg).

A manifest is written by the user, so a bad value is an error naming the CSV, the line and the file; a row with
no GPS fix (empty or NaN lat/lon, or 0, 0) or a missing image is skipped and counted, as a live recording has such rows.
Its altitude datum is "unknown": the `alt` column is taken as written (in ../shared/data/*/train.csv the camera's
EXIF GPSAltitude, metres above mean sea level). The live replay reads every row, with or without a fix
(`manifest_rows`); `parse_time` also reads the EXIF and video readers' times.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator

from skyloc.errors import SkylocError
from skyloc.flight import Flight, Frame, check_position

_REQUIRED = ("file", "lat", "lon", "alt")
_NO_FIX = {"", "nan", "-nan", "+nan"}  # a lat/lon cell that means "no GPS fix at this frame"


def read_manifest(csv_path: Path) -> Flight:
    """Frames listed in a CSV (columns file, lat, lon, alt, optional time), in the CSV's row order.

    `file` is relative to the CSV's folder, or else to an images/ folder beside it. `time` is float
    seconds, EXIF style "YYYY:MM:DD HH:MM:SS" or ISO 8601 (naive times read as UTC), or empty.
    A row with empty or NaN lat/lon, or 0, 0 (no GPS fix at that frame), or whose image file is missing is skipped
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
        first = f" (e.g. {skipped[0][0]}: {skipped[0][1]})" if skipped else " (a header but no rows)"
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
                other = next((f" (is it separated by {d!r}? skyloc reads commas)" for d in (";", "\t", "|")
                              if len(header) == 1 and d in header[0]), "")
                raise SkylocError(f"{csv_path}: header lacks column(s) {', '.join(missing)} "
                                  f"(needs file, lat, lon, alt; optional time){other}")
            seen: dict[Path | str, int] = {}  # image → the line that named it first
            for row in reader:
                if any(cell.strip() for cell in row):
                    read = _manifest_row(csv_path, reader.line_num, row, columns)
                    key = read.path.resolve() if read.path is not None else read.name
                    if key in seen:
                        raise SkylocError(f"{csv_path}: line {reader.line_num} ({read.name}): the same image as line "
                                          f"{seen[key]} (a manifest lists each frame once)")
                    seen[key] = reader.line_num
                    yield read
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
        yaw = finite_float(cell("yaw_deg"))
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
    if values[0] == 0 and values[1] == 0:  # a GPS's log before its first fix (the folder and SRT readers' rule too)
        return ManifestRow(name, path, None, None, None, time, f"line {line}: no GPS fix (lat, lon 0, 0)", yaw_deg=yaw)
    if abs(values[0]) > 90 >= abs(values[1]):
        raise SkylocError(f"{where}: latitude {values[0]} is outside [-90, 90] and longitude {values[1]} would be a "
                          "latitude: are the lat and lon columns swapped?")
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


def finite_float(text: str | None) -> float | None:
    """'+40.10' → 40.1; None for missing, non-numeric or non-finite text."""
    try:
        value = float(text.strip())
    except (AttributeError, ValueError):
        return None
    return value if math.isfinite(value) else None
