"""Is a query on the mapped ground at all? Its best keyframe match, against how well the map's own frames matched.

A query's match is its cosine distance to the nearest training sample of the map (any frame, any learnt
rotation). Calibration (per map, from the stored training features, recomputed on load): every training
sample's distance to the nearest *other* frame of its sub-map is a match the map's own ground gave. A query
whose best match is worse than the worst of them (`worst`) matches worse than any frame of the map ever did:
`outside_map`. `confidence` falls linearly from 1 at the map's typical own match (the median) to 0 at `worst`.
Measured on the CNN feature, whichever sub-map search is configured.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from skyloc.descriptor import normalise


@dataclass(frozen=True)
class Calibration:
    typical: float  # median over training samples of the distance to the nearest other frame of their sub-map
    worst: float  # the largest such distance: beyond it a query is outside the map
    n: int  # training samples it was computed from


def own_scores(features: np.ndarray, n_frames: int) -> np.ndarray:
    """Each sample's 1 − cosine to the nearest sample of another frame of its sub-map (samples rotation-major)."""
    f = normalise(np.asarray(features, np.float32))
    frame = np.arange(len(f)) % n_frames
    distances = np.clip(1.0 - f @ f.T, 0.0, 2.0)
    distances[frame[:, None] == frame[None, :]] = np.inf
    best = distances.min(1) if len(f) else np.zeros(0)
    return best[np.isfinite(best)]


def calibrate(scores: list[np.ndarray]) -> Calibration:
    """The map's calibration from every sub-map's `own_scores`."""
    values = np.concatenate(scores) if scores else np.zeros(0)
    if len(values) == 0:
        return Calibration(0.0, float("inf"), 0)
    return Calibration(float(np.median(values)), float(values.max()), len(values))


def confidence(distance: float, calibration: Calibration) -> float:
    """1 for a match as good as the map's typical own match, falling to 0 at its worst; 0.5 when the map has no
    frame to calibrate on (only one-frame sub-maps)."""
    if not np.isfinite(distance):
        return 0.0
    if not np.isfinite(calibration.worst):
        return 0.5
    span = max(calibration.worst - calibration.typical, 1e-6)
    return float(np.clip((calibration.worst - distance) / span, 0.0, 1.0))
