"""What `skyloc fly` leaves on disk as it goes: positions.csv (a row per frame, flushed) and track.geojson.

`Written` writes each row to both: the CSV at once, the GeoJSON rebuilt from a few bytes a frame (`Track`) at most
every `every_s` and rarely enough that rebuilding takes at most `share` of the time (its file written and fsynced
in a thread, so the frame does not wait for the disk).

The CSV is opened for appending and each row goes out in one `write` call, so a killed process leaves whole
lines (a torn last line, should the kernel ever leave one, is cut off when the file is reopened). The GeoJSON
(RFC 7946: WGS-84 lon/lat/alt) is rewritten atomically, so it is always the old or the new file.
"""

from __future__ import annotations

import csv
import io
import json
import os
import threading
import time as clock
from pathlib import Path

from skyloc.mapstore import atomic_write

COLUMNS = ["time", "file", "state", "lat", "lon", "alt", "east", "north", "up", "submap", "confidence",
           "outside_map", "ms", "true_lat", "true_lon", "true_alt", "error_m", "gps"]


class PositionsCsv:
    """positions.csv in `out`, appended to; `take_earlier` gives what it held before (a restart resumes after them)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._earlier: list[dict[str, str]] = []
        if self.path.exists():
            data = self.path.read_bytes()
            whole = data[:data.rfind(b"\n") + 1]
            if len(whole) != len(data):  # a torn last line: drop it
                with open(self.path, "r+b") as fh:
                    fh.truncate(len(whole))
            self._earlier = list(csv.DictReader(io.StringIO(whole.decode("utf-8"))))
        self.fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        if os.fstat(self.fd).st_size == 0:
            os.write(self.fd, (",".join(COLUMNS) + "\r\n").encode())

    def take_earlier(self) -> list[dict[str, str]]:
        """The rows the file held when opened (once: they are not kept)."""
        rows, self._earlier = self._earlier, []
        return rows

    def write(self, row: dict[str, object]) -> None:
        buffer = io.StringIO()
        csv.DictWriter(buffer, fieldnames=COLUMNS).writerow({k: _text(row.get(k)) for k in COLUMNS})
        os.write(self.fd, buffer.getvalue().encode())

    def close(self) -> None:
        os.fsync(self.fd)
        os.close(self.fd)


def _text(value: object) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return f"{value:.9g}" if abs(value) < 1000 else f"{value:.3f}"
    return str(value)


class Track:
    """What track.geojson draws, kept small: each position as its JSON text (some 40 bytes a frame, not the row)."""

    def __init__(self) -> None:
        self.estimate: list[str] = []  # GPS while learning, vision while localising
        self.truth: list[str] = []
        self.vision: list[str] = []
        self.events: list[tuple[str, str, str]] = []  # GPS transitions: (what, time, position)

    def add(self, row: dict[str, object]) -> None:
        """One frame's row (as written to positions.csv, or as read back from it)."""
        here = _coordinate(row.get("lat"), row.get("lon"), row.get("alt"))
        if here is None:
            return
        self.estimate.append(here)
        if row.get("state") == "localise":
            self.vision.append(here)
        truth = _coordinate(row.get("true_lat"), row.get("true_lon"), row.get("true_alt"))
        if truth is not None:
            self.truth.append(truth)
        if row.get("gps"):
            self.events.append((str(row["gps"]), str(row["time"]), here))

    def geojson(self) -> bytes:
        """The FeatureCollection (RFC 7946: [lon, lat, alt]) as UTF-8."""
        def feature(name: str, kind: str, coordinates: str, extra: str = "") -> str:
            return (f'{{"type": "Feature", "properties": {{"name": {json.dumps(name)}{extra}}}, '
                    f'"geometry": {{"type": "{kind}", "coordinates": {coordinates}}}}}')

        features = []
        if len(self.estimate) >= 2:
            features.append(feature("estimated track", "LineString", f"[{','.join(self.estimate)}]"))
        if len(self.truth) >= 2:
            features.append(feature("truth", "LineString", f"[{','.join(self.truth)}]"))
        if self.vision:
            features.append(feature("vision fixes", "MultiPoint", f"[{','.join(self.vision)}]"))
        for what, time, here in self.events:
            features.append(feature(f"GPS {what}", "Point", here, f', "time": {json.dumps(time)}'))
        return f'{{"type": "FeatureCollection", "features": [{", ".join(features)}]}}'.encode()


def _coordinate(lat: object, lon: object, alt: object) -> str | None:
    """[lon, lat, alt] as JSON text; None where the row has no position."""
    if lat is None or lat == "" or lon is None or lon == "":
        return None
    return f"[{float(lon):.8f},{float(lat):.8f},{float(alt or 0.0):.3f}]"


def write_geojson(path: Path, data: bytes) -> None:
    """Replace track.geojson atomically (readers see the old or the new file)."""
    atomic_write(Path(path), data)


class Written:
    """positions.csv and track.geojson in `out`, as a flight writes them (module docstring)."""

    def __init__(self, out: Path, every_s: float, share: float) -> None:
        self.csv = PositionsCsv(out / "positions.csv")
        self.track = Track()
        self.path = out / "track.geojson"
        self.every_s, self.share = every_s, share
        self._every, self._last = every_s, 0.0
        self._thread: threading.Thread | None = None

    def write(self, row: dict[str, object]) -> float | None:
        """Write one row; the milliseconds this frame spent rebuilding the GeoJSON, where it did."""
        self.csv.write(row)
        self.track.add(row)
        now = clock.monotonic()
        busy = self._thread is not None and self._thread.is_alive()
        if now - self._last < self._every or busy:
            return None
        t0 = clock.perf_counter()
        data = self.track.geojson()
        self._thread = threading.Thread(target=write_geojson, args=(self.path, data), name="skyloc-geojson",
                                        daemon=True)  # its fsync is not the frame's
        self._thread.start()
        took = (clock.perf_counter() - t0) * 1e3
        self._last = now
        self._every = max(self.every_s, took / 1e3 / self.share)
        return took

    def close(self) -> None:
        """Close the CSV and wait for a GeoJSON still being written."""
        self.csv.close()
        if self._thread:
            self._thread.join()

    def write_track(self) -> None:
        """The whole track, written now (at the end of the flight)."""
        write_geojson(self.path, self.track.geojson())
