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

    def search(self, histogram: np.ndarray | None, feature: np.ndarray, weigh=None) -> Match:
        """Nearest keyframe's sub-map; `weigh(owners, distances)`, when given, re-scores the distances first."""
        if not self._owners:
            raise ValueError("no sub-map to search")
        if self._matrix is None:  # CNN features are stored normalised: a query costs one matrix-vector product
            self._matrix = np.stack(self._refs) if self.method == "histogram" else normalise(np.stack(self._refs))
        if self.method == "histogram":
            distances = chi2_distances(histogram, self._matrix)
        else:
            distances = np.clip(1.0 - self._matrix @ normalise(feature), 0.0, 2.0)
        best = int(np.argmin(distances if weigh is None else weigh(np.asarray(self._owners), distances)))
        return Match(self._owners[best], float(distances[best]))
