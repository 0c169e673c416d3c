"""Is a query on the mapped ground at all? Its best keyframe match, against how well the map's own frames matched.

Calibration (per map, from the stored training features, recomputed on load): every training frame's cosine
distance to the nearest keyframe of its own sub-map is a search score the map has seen on its own ground. A
query whose nearest keyframe is farther than the worst of them (`worst`) matches worse than any frame of the map
ever did: `outside_map`. `confidence` falls linearly from 1 at the map's typical score (the median) to 0 at
`worst`. Measured on the CNN feature, whichever sub-map search is configured.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from skyloc.descriptor import normalise


@dataclass(frozen=True)
class Calibration:
    typical: float  # median over training frames of the distance to their sub-map's nearest keyframe
    worst: float  # the largest such distance: beyond it a query is outside the map
    n: int  # training samples it was computed from


def own_scores(features: np.ndarray, keyframes: np.ndarray) -> np.ndarray:
    """Each sample's 1 − cosine to the nearest keyframe of its sub-map, leaving itself out."""
    f = normalise(np.asarray(features, np.float32))
    distances = np.clip(1.0 - f @ f[keyframes].T, 0.0, 2.0)
    distances[keyframes, np.arange(len(keyframes))] = np.inf
    best = distances.min(1)
    return best[np.isfinite(best)]


def calibrate(scores: list[np.ndarray]) -> Calibration:
    """The map's calibration from every sub-map's `own_scores`."""
    values = np.concatenate(scores) if scores else np.zeros(0)
    if len(values) == 0:
        return Calibration(0.0, float("inf"), 0)
    return Calibration(float(np.median(values)), float(values.max()), len(values))


def confidence(distance: float, calibration: Calibration) -> float:
    """1 for a match as good as the map's typical own match, falling to 0 at its worst."""
    if not np.isfinite(distance):
        return 0.0
    span = max(calibration.worst - calibration.typical, 1e-6)
    return float(np.clip((calibration.worst - distance) / span, 0.0, 1.0))
