"""Frames with GPS, flights, and the local metric frame (ENU, metres) they are learnt in."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pymap3d

from skyloc.errors import SkylocError


@dataclass(frozen=True)
class Frame:
    """One camera frame and where GPS says it was taken (WGS-84 lat/lon in degrees, alt in metres)."""

    path: Path
    lat: float
    lon: float
    alt: float
    time: float | None = None  # seconds (POSIX, or the camera's local clock read as UTC) when known
    fov_deg: float | None = None  # the camera's horizontal field of view, when the source says (a manifest column)


@dataclass
class Flight:
    """Frames in time order, plus what the reader skipped and which altitude datum `alt` is in."""

    frames: list[Frame]
    source: Path
    altitude_datum: str = "unknown"  # "msl", "takeoff", "ellipsoid" or "unknown"
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (file, reason)


def check_position(lat: float, lon: float, alt: float, where: str) -> None:
    """Raise SkylocError naming `where` if a position is NaN or out of range."""
    for name, value in (("lat", lat), ("lon", lon), ("alt", alt)):
        if not math.isfinite(value):
            raise SkylocError(f"{where}: {name} is not a finite number ({value!r})")
    if not -90.0 <= lat <= 90.0:
        raise SkylocError(f"{where}: latitude {lat} is outside [-90, 90]")
    if not -180.0 <= lon <= 180.0:
        raise SkylocError(f"{where}: longitude {lon} is outside [-180, 180]")
    if not -1000.0 <= alt <= 20000.0:
        raise SkylocError(f"{where}: altitude {alt} m is outside [-1000, 20000]")


@dataclass(frozen=True)
class Anchor:
    """Origin of the local East-North-Up frame: the first frame of the map."""

    lat: float
    lon: float
    alt: float

    def to_enu(self, lat, lon, alt) -> np.ndarray:
        """Geodetic (arrays or scalars) → ENU metres, shape (..., 3)."""
        e, n, u = pymap3d.geodetic2enu(lat, lon, alt, self.lat, self.lon, self.alt)
        return np.stack([np.asarray(e, float), np.asarray(n, float), np.asarray(u, float)], axis=-1)

    def to_geodetic(self, enu: np.ndarray) -> np.ndarray:
        """ENU metres, shape (..., 3) → lat, lon, alt, shape (..., 3)."""
        enu = np.asarray(enu, float)
        lat, lon, alt = pymap3d.enu2geodetic(enu[..., 0], enu[..., 1], enu[..., 2], self.lat, self.lon, self.alt)
        return np.stack([np.asarray(lat, float), np.asarray(lon, float), np.asarray(alt, float)], axis=-1)


def flight_enu(flight: Flight, anchor: Anchor) -> np.ndarray:
    """Positions of a flight's frames in the anchor's ENU frame, shape (N, 3)."""
    if not flight.frames:
        return np.zeros((0, 3))
    geo = np.array([(f.lat, f.lon, f.alt) for f in flight.frames], float)
    return anchor.to_enu(geo[:, 0], geo[:, 1], geo[:, 2])


def path_length(enu: np.ndarray) -> float:
    """Length in metres of the polyline through ENU positions."""
    if len(enu) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(enu, axis=0), axis=1).sum())
