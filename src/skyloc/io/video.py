"""A video file with its DJI .SRT telemetry beside it (same name): frames subsampled, each with its GPS.

SRT layouts read: the current `[latitude: …] [longitude: …] [rel_alt: … abs_alt: …]` (or `[altitude: …]`)
blocks with a date-time line, and the older `GPS(lon,lat,alt)` line (with an optional `BAROMETER:` height).
A position of 0, 0 is no fix. Altitude: abs_alt / altitude / GPS(…)'s third value, above mean sea level
("msl"); when only rel_alt is there, above the take-off point ("takeoff"). Frame times are the subtitle's
date-time where there is one, else seconds from the start of the video.
"""

from __future__ import annotations

import bisect
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2

from skyloc.errors import SkylocError
from skyloc.io.frames import Fix, LiveFrame
from skyloc.io.manifest import parse_time

_TIMING = re.compile(r"(\d+):(\d+):(\d+)[,.](\d+)\s*-->\s*(\d+):(\d+):(\d+)[,.](\d+)")
_FIELD = re.compile(r"\[?\s*(latitude|longitude|rel_alt|abs_alt|altitude)\s*[:=]\s*(-?[\d.]+)", re.I)
_OLD_GPS = re.compile(r"GPS\s*\(\s*(-?[\d.]+)\s*,\s*(-?[\d.]+)\s*,\s*(-?[\d.]+)\s*\)")
_DATETIME = re.compile(r"(\d{4}[-.:]\d{2}[-.:]\d{2}[ T]\d{2}:\d{2}:\d{2}(?:[.,]\d+)?)")


@dataclass
class SrtEntry:
    start: float  # seconds from the start of the video
    end: float
    lat: float | None
    lon: float | None
    alt: float | None
    datum: str  # "msl" or "takeoff"
    utc: float | None  # the subtitle's date-time, when it has one


def _seconds(h: str, m: str, s: str, frac: str) -> float:
    return int(h) * 3600 + int(m) * 60 + int(s) + int(frac) / 10 ** len(frac)


def _utc(text: str) -> float | None:
    """'2023-01-01 12:00:00.123', '2017.06.01 12:00:00,5' … → POSIX seconds (read as UTC)."""
    text = text.replace(",", ".")
    if text[4] == ".":
        text = text.replace(".", "-", 2)
    return parse_time(text)


def parse_srt(path: Path) -> list[SrtEntry]:
    """Every subtitle block of a DJI .SRT file with its position (None where it has none)."""
    try:
        text = Path(path).read_text(encoding="utf-8-sig", errors="replace")
    except OSError as exc:
        raise SkylocError(f"{path}: cannot read the SRT file ({exc.strerror})") from None
    entries = []
    for block in re.split(r"\r?\n\s*\r?\n", text):
        timing = _TIMING.search(block)
        if not timing:
            continue
        g = timing.groups()
        body = block[timing.end():]
        fields = {k.lower(): float(v) for k, v in _FIELD.findall(body)}
        lat, lon, alt, datum = fields.get("latitude"), fields.get("longitude"), None, "msl"
        if "abs_alt" in fields or "altitude" in fields:
            alt = fields.get("abs_alt", fields.get("altitude"))
        elif "rel_alt" in fields:
            alt, datum = fields["rel_alt"], "takeoff"
        old = _OLD_GPS.search(body)
        if lat is None and old:
            lon, lat, alt = (float(v) for v in old.groups())
        stamp = _DATETIME.search(body)
        utc = _utc(stamp[1]) if stamp else None
        if lat is not None and lon is not None and lat == 0.0 and lon == 0.0:
            lat = lon = None
        entries.append(SrtEntry(_seconds(*g[:4]), _seconds(*g[4:]), lat, lon, alt, datum, utc))
    if not entries:
        raise SkylocError(f"{path}: no subtitle blocks with timings (not a DJI .SRT file?)")
    return entries


def video_seconds(path: Path) -> float | None:
    """The video's length from its header (frame count / rate); None where the container does not say."""
    capture = cv2.VideoCapture(str(path))
    try:
        count, fps = capture.get(cv2.CAP_PROP_FRAME_COUNT), capture.get(cv2.CAP_PROP_FPS)
    finally:
        capture.release()
    return count / fps if count > 0 and fps > 0 else None


@dataclass
class VideoSource:
    path: Path
    srt: Path | None = None  # default: the video's name with .SRT (or .srt)
    rate_hz: float = 1.0  # frames kept per second of video
    description: str = ""
    altitude_datum: str = "msl"

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        if self.srt is None:
            candidates = [self.path.with_suffix(s) for s in (".SRT", ".srt")]
            self.srt = next((c for c in candidates if c.is_file()), candidates[0])
        if not self.path.is_file():
            raise SkylocError(f"{self.path}: no such video file")
        if not Path(self.srt).is_file():
            raise SkylocError(f"{self.path}: no telemetry file {self.srt} beside it")
        if self.rate_hz <= 0:
            raise SkylocError(f"{self.path}: frame rate must be positive, not {self.rate_hz}")
        self.entries = parse_srt(Path(self.srt))
        length, covered = video_seconds(self.path), self.entries[-1].end
        if length is not None and covered + 1.0 + 0.05 * length < length:  # the last fix would hold for the rest
            raise SkylocError(f"{self.srt}: its telemetry covers {covered:.1f} s of the {length:.1f} s of {self.path} "
                              "(another video's .SRT?)")
        self._starts = [e.start for e in self.entries]
        with_alt = [e for e in self.entries if e.alt is not None]
        self.altitude_datum = with_alt[0].datum if with_alt else "unknown"
        self.description = self.description or f"video {self.path} with {self.srt}"

    def entry_at(self, t: float) -> SrtEntry | None:
        i = bisect.bisect_right(self._starts, t) - 1
        if i < 0:
            return None
        e = self.entries[i]
        return e if t <= e.end + 1e-6 or i == len(self.entries) - 1 else None

    def frames(self) -> Iterator[LiveFrame]:
        capture = cv2.VideoCapture(str(self.path))
        if not capture.isOpened():
            raise SkylocError(f"{self.path}: OpenCV cannot open the video")
        fps = capture.get(cv2.CAP_PROP_FPS) or 30.0
        try:
            index, next_t = 0, 0.0
            while True:
                ok = capture.grab()
                if not ok:
                    break
                t = index / fps
                index += 1
                if t + 1e-6 < next_t:
                    continue
                next_t += 1.0 / self.rate_hz
                ok, bgr = capture.retrieve()
                if not ok:
                    continue
                entry = self.entry_at(t)
                fix = None
                when = t
                if entry is not None:
                    when = entry.utc if entry.utc is not None else t
                    if entry.lat is not None and entry.lon is not None:
                        fix = Fix(entry.lat, entry.lon, entry.alt if entry.alt is not None else 0.0, when)
                yield LiveFrame(when, f"{self.path.stem}_{index - 1:06d}", fix,
                                image=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), truth=fix)
        finally:
            capture.release()
