"""The UAV cannot teleport: filter vision positions frame to frame, and let the last position steer the search.

Two filters over a sequence of frames, wrapping a localiser (`skyloc.localiser.Localiser`, given as a parameter:
this module sits below it and reads it only through the small `Localises` protocol):
- a constant-velocity Kalman filter on ENU position (white-acceleration process noise), whose measurement
  noise is the fix's own `sigma_m` (`skyloc.confidence`: σ per axis = sigma_m / √2), and where a fix has none
  (NaN) grows as the match's confidence falls (a fix placed by registration has its own, smaller noise); a
  vision fix farther from the prediction than the UAV could have flown (`max_speed_mps` × time since the last
  accepted fix, plus `gate_sigma` standard deviations) is rejected, and after `reset_after` rejections in a row the filter restarts on the vision fix (it was the
  track that was wrong);
- a forward filter over sub-maps: each sub-map's prior is a Gaussian of its distance from the predicted
  position (σ from the filter's covariance), floored at `prior_floor` so strong evidence can still jump;
  the search picks the keyframe minimising distance/τ − log prior (τ: the map's typical own match score).
When GPS is good, `reset` puts the filter on the GPS position, so vision starts from the last fix.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from skyloc.search.outside import Calibration


class Placed(Protocol):
    """What the localiser returns for a frame (`skyloc.localiser.Estimate`, a dataclass): the parts read here."""

    enu: np.ndarray
    confidence: float
    refined: bool


class Localises(Protocol):
    """The parts of `skyloc.localiser.Localiser` the filter reads."""

    submaps: Sequence[Any]  # each with `id` and `track` (n, ≥ 2) ENU metres
    revision: int  # changes whenever `submaps` does
    calibration: Calibration
    manifest: Any  # with `anchor.to_geodetic(enu)`

    def localise(self, image: np.ndarray, weigh: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                 *, hint: Any = None, near: tuple[np.ndarray, float] | None = None) -> Placed: ...


@dataclass
class FilterConfig:
    max_speed_mps: float = 30.0  # the UAV's top speed: the gate
    # std of the white acceleration driving the constant-velocity model: a multirotor's turn (10 m/s reversed in
    # ~5 s). At 2 m/s² the filter, carrying the GPS velocity into the loss, lagged the turn home for 5 frames once
    # fixes were weighed by their own sigma_m (tests/test_live.py: filtered mean 1.9 m against 1.2 m raw); on
    # benchmarks/bench_live.py --replay max --speed-mps 24 the way home's filtered mean / median / p90: 1.2 / 1.0 /
    # 1.6 m at 4, 1.6 / 1.3 / 2.2 m at 2 (frame by frame 1.1 / 1.0 / 1.7 m)
    accel_mps2: float = 4.0
    sigma_m: float = 15.0  # std of a vision fix of confidence 1 (per axis), for fixes without their own sigma_m
    # std of a fix placed by registration (per axis): measured 1.0 m median, frame by frame, on the way home of
    # benchmarks/bench_live.py; with sigma_m instead the filter took tens of seconds to follow the turn home
    # (filtered median 6.5 m against 1.0 m frame by frame)
    refined_sigma_m: float = 2.0  # (for fixes without their own sigma_m)
    min_confidence: float = 0.1  # a fix's std is sigma_m / max(confidence, this)
    gate_sigma: float = 3.0
    reset_after: int = 5  # rejected fixes in a row before the filter restarts on vision
    prior_floor: float = 1e-3  # smallest sub-map prior
    prior_margin_m: float = 20.0  # added to the filter's σ for the sub-map prior (sub-maps are not points)
    gps_sigma_m: float = 3.0  # std of a GPS fix given to `reset`


@dataclass
class Filtered:
    estimate: Placed  # the filtered position (an Estimate: enu, lat/lon/alt, confidence, outside_map)
    raw: Placed  # frame by frame, as the localiser gave it
    sigma_m: float  # horizontal std of the filtered position
    rejected: bool  # the vision fix failed the gate (the position is the prediction)


def fix_sigma(estimate: Placed, c: FilterConfig) -> float:
    """Per-axis std (metres) of a vision fix: its sigma_m / √2 (sigma_m is radial), else the confidence rule."""
    sigma_m = getattr(estimate, "sigma_m", float("nan"))
    if np.isfinite(sigma_m) and sigma_m > 0:
        return float(sigma_m) / np.sqrt(2.0)
    return c.refined_sigma_m if estimate.refined else c.sigma_m / max(estimate.confidence, c.min_confidence)


class SequenceFilter:
    def __init__(self, localiser: Localises, config: FilterConfig | None = None) -> None:
        self.localiser = localiser
        self.config = config or FilterConfig()
        self.x: np.ndarray | None = None  # e, n, u, ve, vn, vu
        self.P = np.zeros((6, 6))
        self.t = 0.0  # time of the state
        self.t_accepted = 0.0  # time of the last accepted fix
        self.rejections = 0
        self._tracks: tuple[np.ndarray, np.ndarray] | None = None
        self._tracks_revision = -1  # the localiser's revision the tracks were read at

    def reset(self, enu: np.ndarray, time: float, velocity: np.ndarray | None = None) -> None:
        """Put the filter on a known position (GPS)."""
        c = self.config
        v = np.zeros(3) if velocity is None else np.asarray(velocity, float)
        if self.x is not None and velocity is None and time > self.t:
            v = (np.asarray(enu, float) - self.x[:3]) / (time - self.t)
            if np.linalg.norm(v) > c.max_speed_mps:
                v = np.zeros(3)
        self.x = np.concatenate([np.asarray(enu, float), v])
        self.P = np.diag([c.gps_sigma_m ** 2] * 3 + [(c.gps_sigma_m / max(time - self.t, 1.0)) ** 2 + 1.0] * 3)
        self.t = self.t_accepted = time
        self.rejections = 0

    def predict(self, time: float) -> None:
        dt = max(time - self.t, 0.0)
        F = np.eye(6)
        F[:3, 3:] = dt * np.eye(3)
        q = self.config.accel_mps2 ** 2
        Q = np.zeros((6, 6))
        Q[:3, :3], Q[:3, 3:], Q[3:, :3], Q[3:, 3:] = (dt ** 4 / 4 * q * np.eye(3), dt ** 3 / 2 * q * np.eye(3),
                                                      dt ** 3 / 2 * q * np.eye(3), dt ** 2 * q * np.eye(3))
        self.x, self.P, self.t = F @ self.x, F @ self.P @ F.T + Q, time

    def weigh(self, owners: np.ndarray, distances: np.ndarray) -> np.ndarray:
        """Keyframe distances re-scored by each sub-map's prior around the predicted position."""
        if self.x is None:
            return distances
        points, point_owner = self._submap_points()
        c = self.config
        sigma = np.sqrt(self.P[0, 0] + self.P[1, 1]) + c.prior_margin_m
        gap = np.linalg.norm(points - self.x[:2], axis=1)
        ids = np.unique(point_owner)
        nearest = {int(i): float(gap[point_owner == i].min()) for i in ids}
        d = np.array([nearest.get(int(o), np.inf) for o in owners])
        log_prior = np.log(np.exp(-0.5 * (d / sigma) ** 2) + c.prior_floor)
        tau = max(self.localiser.calibration.typical, 0.01)
        return distances / tau - log_prior

    def near(self) -> tuple[np.ndarray, float] | None:
        """The predicted east/north and its 1-σ (metres, radial) for a map opened by area (`skyloc.tiles`); None
        with no track yet or after a rejected fix (lost: the localiser searches the whole map)."""
        if self.x is None or self.rejections:
            return None
        return self.x[:2].copy(), float(np.sqrt(self.P[0, 0] + self.P[1, 1]))

    def _submap_points(self) -> tuple[np.ndarray, np.ndarray]:
        submaps = self.localiser.submaps
        if self._tracks is None or self._tracks_revision != self.localiser.revision:
            self._tracks = (np.concatenate([s.track[:, :2] for s in submaps]),
                            np.concatenate([[s.id] * len(s.track) for s in submaps]))
            self._tracks_revision = self.localiser.revision
        return self._tracks

    def localise(self, image: np.ndarray, time: float, hint: Any = None) -> Filtered:
        """Localise one frame taken at `time` (seconds) and fold it into the track; `hint`: what the aircraft
        knows of the frame (`skyloc.hint.Hint`: altitude, heading), handed to the localiser."""
        c = self.config
        if self.x is not None:
            self.predict(time)
        raw = self.localiser.localise(image, self.weigh, hint=hint, near=self.near())
        sigma = fix_sigma(raw, c)
        rejected = False
        if self.x is None:
            self.x = np.concatenate([raw.enu, np.zeros(3)])
            self.P = np.diag([sigma ** 2] * 3 + [(c.max_speed_mps / 2) ** 2] * 3)
            self.t = self.t_accepted = time
        else:
            innovation = raw.enu - self.x[:3]
            reach = (c.max_speed_mps * max(time - self.t_accepted, 0.0)
                     + c.gate_sigma * np.sqrt(self.P[0, 0] + self.P[1, 1] + 2 * sigma ** 2))
            rejected = bool(np.linalg.norm(innovation[:2]) > reach)
            if rejected:
                self.rejections += 1
                if self.rejections >= c.reset_after:  # the track, not vision, was wrong: start again from vision
                    self.x = np.concatenate([raw.enu, np.zeros(3)])
                    self.P = np.diag([sigma ** 2] * 3 + [(c.max_speed_mps / 2) ** 2] * 3)
                    self.t_accepted, self.rejections, rejected = time, 0, False
            else:
                H = np.hstack([np.eye(3), np.zeros((3, 3))])
                S = H @ self.P @ H.T + sigma ** 2 * np.eye(3)
                K = self.P @ H.T @ np.linalg.inv(S)
                self.x = self.x + K @ innovation
                self.P = (np.eye(6) - K @ H) @ self.P
                self.t_accepted, self.rejections = time, 0
        lat, lon, alt = self.localiser.manifest.anchor.to_geodetic(self.x[:3])
        sigma_h = float(np.sqrt(self.P[0, 0] + self.P[1, 1]))  # radial, as sigma_m
        estimate = dataclasses.replace(raw, enu=self.x[:3].copy(), lat=float(lat), lon=float(lon), alt=float(alt),
                                       confidence=raw.confidence * (0.5 if rejected else 1.0), sigma_m=sigma_h)
        return Filtered(estimate, raw, sigma_h, rejected)
