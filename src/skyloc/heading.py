"""The true heading of a test flight's frames, to score the heading that registration gives.

Truth comes from the simulator's manifest (`yaw_deg`: compass azimuth of the body's nose, which is the image's
"up") or from DJI's XMP in the frames (`GimbalYawDegree`: where the camera's top points, for a nadir camera
the image's "up"; `FlightYawDegree`: the aircraft's nose). Frames without truth get NaN.
"""

from __future__ import annotations

import csv

import numpy as np

from skyloc.flight import Flight
from skyloc.io.folder import DJI_YAWS, dji_yaws


def true_headings(flight: Flight) -> dict[str, np.ndarray]:
    """Per truth source present in the flight, degrees clockwise from north per frame (NaN where missing)."""
    found: dict[str, np.ndarray] = {}
    yaw = manifest_column(flight, "yaw_deg")
    if yaw is not None:
        found["yaw_deg"] = yaw
    dji = [dji_yaws(fr.path) for fr in flight.frames]
    for name in DJI_YAWS:
        values = np.array([d.get(name.lower(), np.nan) for d in dji])
        if np.isfinite(values).any():
            found[name] = values
    return found


def manifest_column(flight: Flight, name: str) -> np.ndarray | None:
    """A numeric column of the flight's manifest CSV per frame (NaN where missing), None without that column."""
    source = flight.source
    if not (source.is_file() and source.suffix.lower() == ".csv"):
        return None
    with open(source, newline="") as f:
        rows = {r["file"].split("/")[-1]: r for r in csv.DictReader(f)}
    if not rows or name not in next(iter(rows.values())):
        return None
    return np.array([_float(rows.get(fr.path.name, {}).get(name)) for fr in flight.frames])


def heading_error(estimate_deg: np.ndarray, truth_deg: np.ndarray) -> np.ndarray:
    """Absolute angular difference in degrees, 0–180 (NaN where either is unknown)."""
    return np.abs((np.asarray(estimate_deg, float) - np.asarray(truth_deg, float) + 180.0) % 360.0 - 180.0)


def _float(text: str | None) -> float:
    try:
        return float(str(text).strip())
    except ValueError:
        return float("nan")
