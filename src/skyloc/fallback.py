"""Where a frame nothing registers is placed: the median of its CNN candidate frames' tags, or the sub-map model's
placement where that median is about no one place (docs/registration.md, "The unregistered frames' fallback")."""

from __future__ import annotations

import numpy as np

from skyloc import confidence
from skyloc.search.verify import Verifier

SAME_FRAME = 0.99  # a query this alike a training frame (cosine) is that frame: the model placed it
# … and candidates whose median distance from their median is over this many footprints are about no one place: the
# model places it (the demo's prior: 3.6, where the median was 292 m off; the simulated world 40 m aside: 1.6, where
# it won; the real flights: 0.3–1.1. A choice between the two measured cases, not a fit)
SPREAD_FOOTPRINTS = 2.0


def candidates_median(verifier: Verifier, feature: np.ndarray, enu: np.ndarray,
                      candidates: list | None = None) -> np.ndarray:
    """An unregistered frame's east/north: the median of the CNN's candidate frames' tags (its height kept from
    `enu`, the model's placement); `enu` where the frame is one the map holds (a candidate's feature the same: the
    model fitted it), or where the candidates do not agree on one place (their median distance from their median
    over `SPREAD_FOOTPRINTS` footprints: from far-apart parts of the map, their median lies between them, on no
    frame). `candidates`: the verifier's, where already searched."""
    candidates = verifier.candidates(feature) if candidates is None else candidates
    if not candidates or candidates[0].similarity >= SAME_FRAME:
        return enu
    points, footprint = confidence.candidate_places(verifier, candidates)
    median = np.median(points, axis=0)
    spread = float(np.median(np.linalg.norm(points - median, axis=1)))
    if not np.isfinite(footprint) or spread > SPREAD_FOOTPRINTS * footprint:
        return enu
    return np.array([*median, enu[2]])
