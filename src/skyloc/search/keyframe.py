"""Which sub-map a query image belongs to: nearest keyframe, by χ² over colour histograms or cosine over CNN features.

A query against CNN keyframes is one matrix-vector product; that scan is memory-bound (1,000 sub-maps × 3
keyframes × 2 rotations × 1280 floats = 30 MB a query). Above `PROJECT_ABOVE` keyframes the scan runs in a
`PROJECT_DIM`-d principal subspace of the map's own keyframes (fitted when the search is first used), and the
`SHORTLIST` best are re-ranked exactly: a tenth of the bytes, the same answer unless the true best keyframe
falls outside the shortlist (measured by `benchmarks/bench_pipeline.py`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from skyloc.descriptor import chi2_distances, normalise

PROJECT_ABOVE = 2000
PROJECT_DIM = 128
SHORTLIST = 256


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
    _basis: np.ndarray | None = field(default=None, init=False)  # (D, PROJECT_DIM) when projecting
    _projected: np.ndarray | None = field(default=None, init=False)

    def add(self, submap: int, keyframe_histograms: np.ndarray, keyframe_features: np.ndarray) -> None:
        refs = keyframe_histograms if self.method == "histogram" else keyframe_features
        self._refs.extend(np.asarray(refs, np.float32))
        self._owners.extend([submap] * len(refs))
        self._matrix = self._basis = self._projected = None

    def remove(self, submap: int) -> None:
        """Drop a sub-map's keyframes (a cell's sub-map refitted: its new keyframes are added next)."""
        keep = [i for i, owner in enumerate(self._owners) if owner != submap]
        self._refs = [self._refs[i] for i in keep]
        self._owners = [self._owners[i] for i in keep]
        self._matrix = self._basis = self._projected = None

    def __len__(self) -> int:
        return len(self._owners)

    def _prepare(self) -> None:
        if not self._owners:
            raise ValueError("no sub-map to search")
        if self._matrix is None:  # CNN features are stored normalised: a query costs one matrix-vector product
            self._matrix = np.stack(self._refs) if self.method == "histogram" else normalise(np.stack(self._refs))
            if self.method == "cnn" and len(self._matrix) > PROJECT_ABOVE:
                sample = self._matrix[np.linspace(0, len(self._matrix) - 1, min(len(self._matrix), 4096)).astype(int)]
                _, vectors = np.linalg.eigh(sample.T @ sample)  # ascending: the last are the principal axes
                self._basis = np.ascontiguousarray(vectors[:, -PROJECT_DIM:], np.float32)
                self._projected = np.ascontiguousarray(self._matrix @ self._basis)

    def distances(self, histogram: np.ndarray | None, feature: np.ndarray) -> np.ndarray:
        """Distance from the query to every keyframe, in the order they were added (an exact scan)."""
        self._prepare()
        if self.method == "histogram":
            return chi2_distances(histogram, self._matrix, rotations=self.histogram_rotations)
        return np.clip(1.0 - self._matrix @ normalise(feature), 0.0, 2.0)

    def ranked(self, histogram: np.ndarray | None, feature: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The n nearest keyframes (indices, distances), nearest first; through the shortlist on large CNN maps."""
        self._prepare()
        if self._basis is None:
            distances = self.distances(histogram, feature)
            order = top_k(-distances, n)
            return order, distances[order]
        q = normalise(feature)
        shortlist = top_k(self._projected @ (q @ self._basis), max(SHORTLIST, n))
        distances = np.clip(1.0 - self._matrix[shortlist] @ q, 0.0, 2.0)
        order = top_k(-distances, n)
        return shortlist[order], distances[order]

    def search(self, histogram: np.ndarray | None, feature: np.ndarray, weigh=None) -> Match:
        """Nearest keyframe's sub-map; `weigh(owners, distances)`, when given, re-scores every distance first (an
        exact scan), else large CNN maps go through the shortlist."""
        if weigh is not None:
            distances = self.distances(histogram, feature)
            best = int(np.argmin(weigh(np.asarray(self._owners), distances)))
            return Match(self._owners[best], float(distances[best]))
        index, distance = self.ranked(histogram, feature, 1)
        return Match(self._owners[int(index[0])], float(distance[0]))

    def top_submaps(self, histogram: np.ndarray | None, feature: np.ndarray, k: int) -> list[Match]:
        """The k most similar sub-maps, best first, each at the distance of its nearest keyframe."""
        matches: dict[int, Match] = {}
        for i, d in zip(*self.ranked(histogram, feature, k * 6)):  # a sub-map holds several keyframes
            matches.setdefault(self._owners[int(i)], Match(self._owners[int(i)], float(d)))
        return list(matches.values())[:k]


def top_k(scores: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k highest scores, highest first (a partial sort: O(n), not O(n log n))."""
    k = min(k, len(scores))
    if k <= 0:
        return np.zeros(0, int)
    part = np.argpartition(-scores, k - 1)[:k] if k < len(scores) else np.arange(len(scores))
    return part[np.argsort(-scores[part], kind="stable")]
