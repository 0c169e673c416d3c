"""What `skyloc fly` leaves on disk as it goes: positions.csv (a row per frame, flushed) and track.geojson.

The CSV is opened for appending and each row goes out in one `write` call, so a killed process leaves whole
lines (a torn last line, should the kernel ever leave one, is cut off when the file is reopened). The GeoJSON
(RFC 7946: WGS-84 lon/lat/alt) is rewritten atomically, so it is always the old or the new file.
"""

from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path

from skyloc.mapstore import atomic_write

COLUMNS = ["time", "file", "state", "lat", "lon", "alt", "east", "north", "up", "submap", "confidence",
           "outside_map", "ms", "true_lat", "true_lon", "true_alt", "error_m", "gps"]


class PositionsCsv:
    """positions.csv in `out`, appended to; `rows` holds what it held before (a restart resumes after them)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.rows: list[dict[str, str]] = []
        if self.path.exists():
            data = self.path.read_bytes()
            whole = data[:data.rfind(b"\n") + 1]
            if len(whole) != len(data):  # a torn last line: drop it
                with open(self.path, "r+b") as fh:
                    fh.truncate(len(whole))
            self.rows = list(csv.DictReader(io.StringIO(whole.decode("utf-8"))))
        self.fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        if os.fstat(self.fd).st_size == 0:
            os.write(self.fd, (",".join(COLUMNS) + "\r\n").encode())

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


def write_geojson(path: Path, rows: list[dict[str, str]]) -> None:
    """The estimated track (GPS while learning, vision while localising) and the truth where known."""
    def line(keys: tuple[str, str, str], which: list[dict[str, str]]) -> list[list[float]]:
        return [[float(r[keys[1]]), float(r[keys[0]]), float(r[keys[2]] or 0.0)] for r in which if r[keys[0]]]

    features = []
    estimate = line(("lat", "lon", "alt"), rows)
    if len(estimate) >= 2:
        features.append({"type": "Feature", "properties": {"name": "estimated track"},
                         "geometry": {"type": "LineString", "coordinates": estimate}})
    truth = line(("true_lat", "true_lon", "true_alt"), rows)
    if len(truth) >= 2:
        features.append({"type": "Feature", "properties": {"name": "truth"},
                         "geometry": {"type": "LineString", "coordinates": truth}})
    vision = [r for r in rows if r["state"] == "localise" and r["lat"]]
    if vision:
        features.append({"type": "Feature", "properties": {"name": "vision fixes"},
                         "geometry": {"type": "MultiPoint", "coordinates": line(("lat", "lon", "alt"), vision)}})
    for r in rows:
        if r.get("gps") and r["lat"]:
            features.append({"type": "Feature", "properties": {"name": f"GPS {r['gps']}", "time": r["time"]},
                             "geometry": {"type": "Point", "coordinates": line(("lat", "lon", "alt"), [r])[0]}})
    atomic_write(Path(path), json.dumps({"type": "FeatureCollection", "features": features}).encode())
