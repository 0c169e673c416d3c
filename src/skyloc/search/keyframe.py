"""Which sub-map a query image belongs to: nearest keyframe, by χ² over colour histograms or cosine over CNN features."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from skyloc.descriptor import chi2_distances, normalise


@dataclass
class Match:
    submap: int
    distance: float  # to the nearest keyframe (χ² or 1 − cosine): lower is more similar


@dataclass
class Recogniser:
    """Keyframe descriptors of every sub-map, grown as sub-maps close."""

    method: str  # "histogram" | "cnn"
    histogram_rotations: int = 1  # 1: the papers' χ²; 4: the least χ² under the corner layout's four rotations
    _refs: list[np.ndarray] = field(default_factory=list, init=False)
    _owners: list[int] = field(default_factory=list, init=False)
    _matrix: np.ndarray | None = field(default=None, init=False)

    def add(self, submap: int, keyframe_histograms: np.ndarray, keyframe_features: np.ndarray) -> None:
        refs = keyframe_histograms if self.method == "histogram" else keyframe_features
        self._refs.extend(np.asarray(refs, np.float32))
        self._owners.extend([submap] * len(refs))
        self._matrix = None

    def __len__(self) -> int:
        return len(self._owners)

    def distances(self, histogram: np.ndarray | None, feature: np.ndarray) -> np.ndarray:
        """Distance from the query to every keyframe, in the order they were added."""
        if not self._owners:
            raise ValueError("no sub-map to search")
        if self._matrix is None:  # CNN features are stored normalised: a query costs one matrix-vector product
            self._matrix = np.stack(self._refs) if self.method == "histogram" else normalise(np.stack(self._refs))
        if self.method == "histogram":
            return chi2_distances(histogram, self._matrix, rotations=self.histogram_rotations)
        return np.clip(1.0 - self._matrix @ normalise(feature), 0.0, 2.0)

    def search(self, histogram: np.ndarray | None, feature: np.ndarray, weigh=None) -> Match:
        """Nearest keyframe's sub-map; `weigh(owners, distances)`, when given, re-scores the distances first."""
        distances = self.distances(histogram, feature)
        best = int(np.argmin(distances if weigh is None else weigh(np.asarray(self._owners), distances)))
        return Match(self._owners[best], float(distances[best]))

    def top_submaps(self, histogram: np.ndarray | None, feature: np.ndarray, k: int) -> list[Match]:
        """The k most similar sub-maps, best first, each at the distance of its nearest keyframe."""
        distances = self.distances(histogram, feature)
        order = top_k(-distances, min(len(distances), k * 6))  # a sub-map holds several keyframes
        matches: dict[int, Match] = {}
        for i in order:
            matches.setdefault(self._owners[i], Match(self._owners[i], float(distances[i])))
        return list(matches.values())[:k]


def top_k(scores: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k highest scores, highest first (a partial sort: O(n), not O(n log n))."""
    k = min(k, len(scores))
    if k <= 0:
        return np.zeros(0, int)
    part = np.argpartition(-scores, k - 1)[:k] if k < len(scores) else np.arange(len(scores))
    return part[np.argsort(-scores[part], kind="stable")]
