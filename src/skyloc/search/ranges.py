"""CNN feature-range search (papers 000–002): each sub-map is the per-dimension range of its keyframes' features.

Each sub-map keeps one entry of a "sample vector", the per-dimension minimum and maximum of its keyframes'
(normalised) CNN features, grown as sub-maps close. A query goes to the sub-map whose ranges it fits best. The
papers leave "fits best" open; ours is the Euclidean distance from the query to the sub-map's box (zero inside
it, the amount by which each dimension falls outside its range otherwise), so that a query close to the box
but outside it on a few dimensions still beats one far outside on many. Boxes that both hold the query (rare
in 1,280 dimensions) are told apart by the distance to the box's centre.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from skyloc.descriptor import normalise
from skyloc.search.keyframe import Match


@dataclass
class RangeSearch:
    """Per sub-map, the per-dimension min and max of its keyframes' normalised CNN features."""

    method: str = "ranges"
    _ids: list[int] = field(default_factory=list, init=False)
    _low: list[np.ndarray] = field(default_factory=list, init=False)
    _high: list[np.ndarray] = field(default_factory=list, init=False)
    _boxes: tuple[np.ndarray, np.ndarray] | None = field(default=None, init=False)

    def add(self, submap: int, keyframe_histograms: np.ndarray, keyframe_features: np.ndarray) -> None:
        features = normalise(np.atleast_2d(keyframe_features))
        self._ids.append(submap)
        self._low.append(features.min(0))
        self._high.append(features.max(0))
        self._boxes = None

    def remove(self, submap: int) -> None:
        """Drop a sub-map's box (a cell's sub-map refitted)."""
        keep = [i for i, s in enumerate(self._ids) if s != submap]
        self._ids = [self._ids[i] for i in keep]
        self._low = [self._low[i] for i in keep]
        self._high = [self._high[i] for i in keep]
        self._boxes = None

    def __len__(self) -> int:
        return len(self._ids)

    def distances(self, feature: np.ndarray) -> np.ndarray:
        """Distance of the query (normalised) to each sub-map's box, in the order the sub-maps were added."""
        if not self._ids:
            raise ValueError("no sub-map to search")
        if self._boxes is None:
            self._boxes = np.stack(self._low), np.stack(self._high)
        low, high = self._boxes
        q = normalise(feature)
        outside = np.maximum(low - q, 0.0) + np.maximum(q - high, 0.0)
        distance = np.linalg.norm(outside, axis=1)
        centre = np.linalg.norm(q - (low + high) / 2.0, axis=1)
        return distance + 1e-6 * centre  # ties (query inside several boxes) go to the nearest centre

    def search(self, histogram: np.ndarray | None, feature: np.ndarray, weigh=None) -> Match:
        distances = self.distances(feature)
        ids = np.asarray(self._ids)
        best = int(np.argmin(distances if weigh is None else weigh(ids, distances)))
        return Match(self._ids[best], float(distances[best]))
