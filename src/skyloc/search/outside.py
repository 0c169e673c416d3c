"""Is a query on the mapped ground at all? Its best match in the map, against the map's own frames' best matches.

A query's match is its cosine distance to the nearest training sample of the map (any frame, any learnt
rotation). Calibration (per map, from the stored training features, recomputed on load and kept up to date
as sub-maps join): every training sample's distance to the nearest sample of *another* frame of the map is a
match the map's own ground gave. A query whose best match is worse than the worst of them (`worst`) matches
worse than any frame of the map ever did: `outside_map`. `confidence` falls linearly from 1 at the map's typical
own match (the median) to 0 at `worst`. Measured on the CNN feature, whichever sub-map search is configured.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from skyloc.descriptor import normalise


@dataclass(frozen=True)
class Calibration:
    typical: float  # median over training samples of the distance to the nearest sample of another frame
    worst: float  # the largest such distance: beyond it a query is outside the map
    n: int  # training samples it was computed from


class OwnMatches:
    """The map's training samples (normalised features) and each one's best match among the other frames."""

    def __init__(self, dim: int) -> None:
        self.features = np.zeros((0, dim), np.float32)
        self.frame = np.zeros(0, np.int64)  # which frame each sample is (a frame has one sample per rotation)
        self.owner = np.zeros(0, np.int64)  # which sub-map each sample is in
        self.best = np.zeros(0, np.float32)
        self.best_owner = np.zeros(0, np.int64)  # the sub-map of each sample's best match
        self._frames = 0

    def add(self, features: np.ndarray, n_frames: int, submap: int = -1) -> None:
        """One sub-map's samples (rotation-major, `n_frames` frames): O(samples × map samples) to update."""
        f = normalise(features)
        frame = self._frames + np.arange(len(f)) % max(n_frames, 1)
        within = np.clip(1.0 - f @ f.T, 0.0, 2.0)
        within[frame[:, None] == frame[None, :]] = np.inf
        best = within.min(1) if len(f) else np.zeros(0, np.float32)
        best_owner = np.full(len(f), submap, np.int64)
        if len(self.features) and len(f):
            cross = np.clip(1.0 - f @ self.features.T, 0.0, 2.0)
            nearer = cross.min(1) < best
            best_owner[nearer] = self.owner[cross.argmin(1)[nearer]]
            best = np.minimum(best, cross.min(1))
            taken = cross.min(0) < self.best
            self.best_owner[taken] = submap
            self.best = np.minimum(self.best, cross.min(0))
        self.features = np.concatenate([self.features, f])
        self.frame = np.concatenate([self.frame, frame])
        self.owner = np.concatenate([self.owner, np.full(len(f), submap, np.int64)])
        self.best = np.concatenate([self.best, best]).astype(np.float32)
        self.best_owner = np.concatenate([self.best_owner, best_owner])
        self._frames += n_frames

    def remove(self, submap: int) -> None:
        """Drop a sub-map's samples (a cell's sub-map refitted: it is added again); the samples whose best
        match was among them find theirs again: O(those × map samples)."""
        keep = self.owner != submap
        self.features, self.frame, self.owner = self.features[keep], self.frame[keep], self.owner[keep]
        self.best, self.best_owner = self.best[keep], self.best_owner[keep]
        lost = np.flatnonzero(self.best_owner == submap)
        if len(lost):
            d = np.clip(1.0 - self.features[lost] @ self.features.T, 0.0, 2.0)
            d[self.frame[lost][:, None] == self.frame[None, :]] = np.inf
            self.best[lost] = d.min(1)
            self.best_owner[lost] = self.owner[d.argmin(1)]

    def nearest(self, feature: np.ndarray) -> float:
        """A query's match: 1 − cosine to the nearest training sample."""
        return float(np.clip(1.0 - (self.features @ normalise(feature)).max(), 0.0, 2.0)) if len(self.features) else 2.0

    def calibration(self) -> Calibration:
        finite = self.best[np.isfinite(self.best)]
        if len(finite) == 0:  # a map of one frame: nothing to compare with
            return Calibration(0.0, float("inf"), 0)
        return Calibration(float(np.median(finite)), float(finite.max()), len(finite))


def confidence(distance: float, calibration: Calibration) -> float:
    """1 for a match as good as the map's typical own match, falling to 0 at its worst; 0.5 when the map has no
    frame to calibrate on (a single frame)."""
    if not np.isfinite(distance):
        return 0.0
    if not np.isfinite(calibration.worst):
        return 0.5
    span = max(calibration.worst - calibration.typical, 1e-6)
    return float(np.clip((calibration.worst - distance) / span, 0.0, 1.0))
