"""Flight paths for the simulator (`skyloc.sim.simulate`): polylines in the ENU frame of the ortho's centre (metres),
with heights above the ground, planned inside the ortho's valid area, and sampled into frame positions.

Why a module of its own: where a simulated flight goes (a lawnmower survey, a gentle S out and back, given waypoints,
the way back aside) is one concept; rendering and writing the frames is another.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from skyloc.errors import SkylocError
from skyloc.flight import check_position
from skyloc.sim.render import Ortho, local_jacobian


def read_waypoints(path: Path, ground_alt: float = 0.0) -> tuple[np.ndarray, np.ndarray | None]:
    """Waypoints CSV (header lat,lon[,alt]) → (N, 2) lat/lon degrees and heights above ground (or None)."""
    path = Path(path)
    try:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise SkylocError(f"{path}: cannot read waypoints ({e.strerror})") from None
    if not rows or not {"lat", "lon"} <= {k.strip().lower() for k in rows[0] if k}:
        raise SkylocError(f"{path}: waypoints need a header with columns lat,lon[,alt] and at least two rows")
    latlon, alts = [], []
    for i, row in enumerate(rows, start=2):
        row = {k.strip().lower(): (v or "").strip() for k, v in row.items() if k}
        try:
            lat, lon = float(row["lat"]), float(row["lon"])
            alt = float(row["alt"]) if row.get("alt") else None
        except ValueError:
            raise SkylocError(f"{path}:{i}: lat/lon/alt is not a number") from None
        check_position(lat, lon, alt if alt is not None else 0.0, f"{path}:{i}")
        latlon.append((lat, lon))
        alts.append(alt)
    if len(latlon) < 2:
        raise SkylocError(f"{path}: at least two waypoints are needed, found {len(latlon)}")
    if all(a is None for a in alts):
        return np.array(latlon), None
    if any(a is None for a in alts):
        raise SkylocError(f"{path}: alt is given for some waypoints but not all")
    heights = np.array(alts) - ground_alt
    if np.any(heights <= 1.0):
        raise SkylocError(f"{path}: a waypoint alt is not above the ground (ground_alt {ground_alt} m)")
    return np.array(latlon), heights


@dataclass
class Grid:
    """Approximate affine map between the ortho's full-res pixels and the ENU frame at its centre (for planning)."""

    px_to_enu: np.ndarray
    enu_to_px: np.ndarray
    safe: np.ndarray  # coarse mask: a footprint centred there stays in the valid area
    to_full: np.ndarray  # coarse pixel → full pixel

    def is_safe(self, en: np.ndarray) -> np.ndarray:
        p = np.linalg.inv(self.to_full) @ self.enu_to_px @ np.vstack([en.T, np.ones(len(en))])
        c, r = np.rint(p[0]).astype(int), np.rint(p[1]).astype(int)
        inside = (c >= 0) & (r >= 0) & (c < self.safe.shape[1]) & (r < self.safe.shape[0])
        out = np.zeros(len(en), bool)
        out[inside] = self.safe[r[inside], c[inside]] > 0
        return out

    def safe_points(self) -> np.ndarray:
        r, c = np.nonzero(self.safe)
        step = max(1, len(r) // 200_000)
        p = self.px_to_enu @ self.to_full @ np.vstack([c[::step], r[::step], np.ones(len(r[::step]))])
        return p[:2].T


def grid(ortho: Ortho, margin_m: float) -> Grid:
    lat, lon = ortho.centre
    x0, y0, jac = local_jacobian(ortho.crs, lat, lon)
    crs_to_enu = np.eye(3)
    crs_to_enu[:2, :2] = np.linalg.inv(jac[0])
    crs_to_enu[:2, 2] = -crs_to_enu[:2, :2] @ [x0[0], y0[0]]
    px_to_enu = crs_to_enu @ ortho.px_to_crs
    k = 0
    while max(ortho.valid.shape) / 2**k > 1024:
        k += 1
    _, valid, to_full = ortho.level(k)
    padded = np.pad(valid, 1)  # off the raster is invalid too
    dist = cv2.distanceTransform(padded, cv2.DIST_L2, 5)[1:-1, 1:-1] * ortho.gsd_m * to_full[0, 0]
    return Grid(px_to_enu, np.linalg.inv(px_to_enu), (dist >= margin_m).astype(np.uint8), to_full)


def lawnmower(grid: Grid, region: np.ndarray | None, spacing: float) -> np.ndarray:
    """Back-and-forth lines along the long side of the region (ENU bbox e0, n0, e1, n1), clipped to the safe area."""
    if region is None:
        pts = grid.safe_points()
        if len(pts) == 0:
            raise SkylocError("lawnmower: the valid area is too small for one footprint")
        region = np.concatenate([pts.min(axis=0), pts.max(axis=0)])
    e0, n0, e1, n1 = region
    along_east = (e1 - e0) >= (n1 - n0)
    a0, a1, b0, b1 = (n0, n1, e0, e1) if along_east else (e0, e1, n0, n1)
    n_lines = int((a1 - a0) // spacing) + 1
    offsets = (a0 + a1) / 2 + (np.arange(n_lines) - (n_lines - 1) / 2) * spacing
    b = np.append(np.arange(b0, b1, 2.0), b1)
    vertices = []
    for a in offsets:
        line = np.stack([b, np.full_like(b, a)], -1) if along_east else np.stack([np.full_like(b, a), b], -1)
        ok = np.nonzero(grid.is_safe(line))[0]
        if len(ok) < 2:
            continue
        start, end = line[ok[0]], line[ok[-1]]
        vertices += [end, start] if len(vertices) % 4 == 2 else [start, end]
    if len(vertices) < 2:
        raise SkylocError("lawnmower: no survey line fits inside the valid area")
    return np.array(vertices)


def gentle_s(grid: Grid) -> np.ndarray:
    """A gentle S along the safe area's long axis, following its centre line."""
    pts = grid.safe_points()
    if len(pts) < 10:
        raise SkylocError("out-and-back: the valid area is too small for the footprint and lateral offset")
    mean = pts.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((pts - mean).T))
    u = vecs[:, -1] if (vecs[0, -1], vecs[1, -1]) >= (0.0, 0.0) else -vecs[:, -1]  # a fixed direction: eastwards
    v = np.array([u[1], -u[0]])  # right of u
    s, q = (pts - mean) @ u, (pts - mean) @ v
    bins = np.floor((s - s.min()) / 10.0).astype(int)
    nb = bins.max() + 1
    qmin, qmax = np.full(nb, np.inf), np.full(nb, -np.inf)
    np.minimum.at(qmin, bins, q)
    np.maximum.at(qmax, bins, q)
    full = np.isfinite(qmin)
    runs = np.split(np.arange(nb), np.nonzero(np.diff(full.astype(int)))[0] + 1)
    run = max((r for r in runs if full[r[0]]), key=len)
    if len(run) < 3:
        raise SkylocError("out-and-back: the valid area is too small for a flight line")
    kernel = np.ones(min(9, len(run))) / min(9, len(run))
    centre = np.convolve(np.pad((qmin[run] + qmax[run]) / 2, len(kernel) // 2, mode="edge"), kernel, "valid")
    half = np.convolve(np.pad((qmax[run] - qmin[run]) / 2, len(kernel) // 2, mode="edge"), kernel, "valid")
    station = s.min() + (run + 0.5) * 10.0
    length = station[-1] - station[0]
    amp = np.minimum(0.5 * half, 0.08 * length) * np.sin(2 * np.pi * (station - station[0]) / max(length, 1e-9))
    line = mean + station[:, None] * u + (centre + amp)[:, None] * v
    ok = grid.is_safe(line)
    runs = np.split(np.arange(len(line)), np.nonzero(np.diff(ok.astype(int)))[0] + 1)
    run = max((r for r in runs if ok[r[0]]), key=len, default=np.array([], int))
    if len(run) < 2:
        raise SkylocError("out-and-back: no flight line fits inside the valid area")
    return line[run]


def offset_reversed(line: np.ndarray, heights: np.ndarray, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """The polyline flown backwards, `offset` metres to the right of its original direction."""
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    s = np.append(np.arange(0.0, cum[-1], 2.0), cum[-1])
    dense = np.stack([np.interp(s, cum, line[:, 0]), np.interp(s, cum, line[:, 1])], -1)
    tangent = np.gradient(dense, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    right = np.stack([tangent[:, 1], -tangent[:, 0]], -1)
    return (dense + offset * right)[::-1], np.interp(s, cum, heights)[::-1]


def sample(line: np.ndarray, heights: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Positions every `step` metres along a polyline, heights, headings (deg from north) and its length."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    line, heights = line[keep], heights[keep]
    cum = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
    length = float(cum[-1])
    if length <= 0:
        raise SkylocError("trajectory: the flight path has zero length")
    s = np.arange(0.0, length + 1e-9, step)

    def at(t):
        return np.stack([np.interp(t, cum, line[:, 0]), np.interp(t, cum, line[:, 1])], -1)

    delta = min(5.0, length / 2)  # heading from ±5 m: turns are smoothed over ~10 m
    d = at(np.minimum(s + delta, length)) - at(np.maximum(s - delta, 0.0))
    heading = np.mod(np.degrees(np.arctan2(d[:, 0], d[:, 1])), 360.0)
    return at(s), np.interp(s, cum, heights), heading, length
