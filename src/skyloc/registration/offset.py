"""The GPS tags' offset from the images, in the aircraft's frame, as the map measures it (a camera–GPS lag).

Where a frame's GPS tag is not where its image was taken, but off by the same vector b in the aircraft's own frame
on every frame (a camera–GPS time lag: b = −v·Δt along the flight; a camera pitched on a fixed-wing: h·tan θ), a
map learnt flying one way is shifted rigidly by b and nothing in its images can see it. Flown both ways over the
same ground it can: a frame placed by registration to a frame flown the other way lands off its own tag by
r = R(ψ_j)·b − R(ψ_i)·b (ψ the frames' headings, R turning (along, across) into east/north), −2·R(ψ_i)·b when
ψ_j = ψ_i + 180°. Here every pair of training frames of different sub-maps, flown at least `MIN_GAP_DEG` apart
over common ground, is registered; each frame is placed by PnP on the other's ground points
(`skyloc.registration.camera.locate`), and b is the robust least-squares solution of those residuals.

The fit is made in the frame of each image's "up" (the heading a registration sees, for the query too); b is
reported along the flight and to its right, turned by the map's mount angle (the circular mean of image "up" less
the GPS track over its frames: 0 for a camera whose "up" is the nose, ±90° for one mounted across; a crab angle
adds to it). A lag is along the flight; the lag equivalent is −along / ground speed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from skyloc.registration import camera, packing, posefit, register

if TYPE_CHECKING:
    from skyloc.mapstore import Submap

MIN_GAP_DEG = 120.0  # pairs flown at least this far apart in heading (opposite directions: the residual is 2b)
NEAR = 0.35  # ... whose tags lie within this share of the footprint's width (enough common ground to register)
MIN_PLACED = 8  # fewer placements (frames placed on frames flown the other way): the offset is not measured
LOSS_M = 3.0  # residuals beyond this (metres) are down-weighted (soft L1): a pair placed by one weak registration
MAX_PAIRS = 400  # at most this many pairs are registered (the nearest first): a bounded cost at learn time


@dataclass
class TagOffset:
    """The tags' offset from the images in the aircraft's frame (metres: along the flight, to its right), its
    formal 1-σ, the registrations it rests on (each frame of a pair placed on the other), and the equivalent
    camera–GPS lag at the flight's ground speed (seconds: positive where the tag is where the camera was that long
    before the image; NaN without a speed)."""

    along_m: float
    across_m: float
    sigma_m: float
    registrations: int
    mount_deg: float = 0.0  # image "up" less the direction of flight (circular mean over the map's frames)
    speed_mps: float = float("nan")
    lag_s: float = float("nan")

    def to_json(self) -> dict[str, float | int]:
        return {k: (round(v, 3) if isinstance(v, float) and np.isfinite(v) else v) for k, v in asdict(self).items()
                if not (isinstance(v, float) and not np.isfinite(v))}

    @classmethod
    def from_json(cls, data: dict | None) -> TagOffset | None:
        if not data:
            return None
        return cls(float(data["along_m"]), float(data["across_m"]), float(data["sigma_m"]), int(data["registrations"]),
                   float(data.get("mount_deg", 0.0)), float(data.get("speed_mps", float("nan"))),
                   float(data.get("lag_s", float("nan"))))

    @property
    def significant(self) -> bool:
        """Larger than twice its 1-σ: there is an offset to speak of."""
        return bool(np.hypot(self.along_m, self.across_m) > 2.0 * self.sigma_m)

    def vector(self, heading_deg: float) -> np.ndarray:
        """The offset in east/north metres for a frame whose image "up" points at `heading_deg`."""
        return turn(heading_deg - self.mount_deg) @ np.array([self.along_m, self.across_m])

    def summary(self) -> str:
        """One line for `skyloc learn`."""
        lag = f", {self.lag_s:+.2f} s of camera–GPS lag at {self.speed_mps:.1f} m/s" if np.isfinite(self.lag_s) else ""
        size = "" if self.significant else ": not significant"
        return (f"GPS tags off the images by {self.along_m:+.1f} m along the flight, {self.across_m:+.1f} m to its "
                f"right (± {self.sigma_m:.1f} m, from {self.registrations} registrations between frames flown opposite ways"
                f"{lag}){size}")


def turn(heading_deg: float) -> np.ndarray:
    """(along, right) → (east, north) for a heading (compass degrees)."""
    h = np.radians(heading_deg)
    return np.array([[np.sin(h), np.cos(h)], [np.cos(h), -np.sin(h)]])


def measure(submaps: list[Submap], registrar: register.Registrar, speed_mps: float = float("nan")) -> TagOffset | None:
    """The tag offset from registrations between frames flown different ways (see the module docstring); None where
    fewer than MIN_PLACED such placements succeed (one direction learnt: the offset is not observable)."""
    frames = []  # (sub-map, frame, keypoints, factor, tag, heading, poses)
    mount = []  # per frame, image "up" less the GPS track (unit complex)
    for s in submaps:
        if not s.refine or "pose_angles" not in s.refine:
            continue
        keypoints, factors = packing.unpack(s.refine)
        poses = camera.unpack(s.refine)
        track = posefit.track_azimuth(s.track)
        for i, (k, f) in enumerate(zip(keypoints, factors)):
            if np.isfinite(f) and poses.known(i):
                up = f * 1j
                frames.append((s.id, i, k, f, s.track[i], float(np.degrees(np.arctan2(up.real, up.imag))), poses))
                if np.isfinite(track[i]):
                    mount.append(np.exp(1j * (np.arctan2(up.real, up.imag) - track[i])))
    if len(frames) < 2:
        return None
    tags = np.array([f[4][:2] for f in frames])
    width = np.median([abs(f[3]) * f[2].size[0] for f in frames])  # the footprint's width, metres
    heading = np.array([f[5] for f in frames])
    pairs = []
    for a, b in cKDTree(tags).query_pairs(NEAR * width):
        gap = abs((heading[b] - heading[a] + 180.0) % 360.0 - 180.0)
        if gap >= MIN_GAP_DEG and frames[a][0] != frames[b][0]:
            pairs.append((float(np.linalg.norm(tags[a] - tags[b])), a, b))
    rows, residuals = [], []
    for _, a, b in sorted(pairs)[:MAX_PAIRS]:
        for i, j in ((a, b), (b, a)):
            r = _placed(frames[i], frames[j], registrar)
            if r is not None:
                rows.append(turn(heading[j]) - turn(heading[i]))
                residuals.append(r)
    if len(rows) < MIN_PLACED:
        return None
    A, r = np.concatenate(rows), np.concatenate(residuals)
    fit = least_squares(lambda b: A @ b - r, np.zeros(2), loss="soft_l1", f_scale=LOSS_M)
    spread = float(np.median(np.abs(fit.fun))) * 1.4826  # robust per-residual σ
    try:
        sigma = float(np.sqrt(np.trace(np.linalg.inv(A.T @ A)))) * spread
    except np.linalg.LinAlgError:
        return None
    mount_deg = float(np.degrees(np.angle(np.mean(mount)))) if mount else 0.0
    along, across = (float(v) for v in turn(-mount_deg).T @ turn(0.0) @ fit.x)  # image-up frame → flight frame
    lag = -along / speed_mps if np.isfinite(speed_mps) and speed_mps > 0 else float("nan")
    return TagOffset(along, across, sigma, len(rows), mount_deg, speed_mps, lag)


def _placed(query: tuple, train: tuple, registrar: register.Registrar) -> np.ndarray | None:
    """Where training frame `query`, registered to frame `train` and placed by PnP on its ground points, lies off
    its own tag (east, north metres); None where it does not register or the pose is not plausible."""
    _, i, kq, _, tag, _, poses_q = query
    _, j, kt, _, _, _, poses_t = train
    registration = registrar.register(kq, kt)
    if registration is None:
        return None
    ground = poses_t.ground(j, registration.train_xy, kt.size)
    pose = camera.locate(registration.query_xy, ground, camera.matrix(poses_q.focal[i], kq.size), poses_t.tilt_rms)
    if pose is None or not camera.plausible(pose, np.array([poses_t.centres[j, 2] - poses_t.ground_z]),
                                            poses_t.ground_z):
        return None
    return pose.centre[:2] - np.asarray(tag[:2], float)


def ground_speed(times: np.ndarray, positions: np.ndarray) -> float:
    """The median ground speed (m/s) between consecutive frames with increasing times; NaN without times."""
    times = np.asarray(times, float)
    ok = np.isfinite(times)
    if ok.sum() < 2:
        return float("nan")
    t, p = times[ok], np.asarray(positions, float)[ok, :2]
    dt, dd = np.diff(t), np.linalg.norm(np.diff(p, axis=0), axis=1)
    good = dt > 0
    return float(np.median(dd[good] / dt[good])) if good.any() else float("nan")
