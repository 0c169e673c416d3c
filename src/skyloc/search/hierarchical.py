"""Hierarchical sub-map search (paper 002): a fast coarse stage proposes candidates, a finer stage decides.

002 runs a small CNN (MobileNet) to shortlist sub-maps and a large one (InceptionV4) to pick among them. Here
the coarse stage is the colour histogram (χ² to every keyframe: 1,440 numbers, no CNN needed), which shortlists
the `candidates` sub-maps of its nearest keyframes, and the fine stage is cosine similarity of the CNN feature
to those sub-maps' keyframes only. With one backbone pass per frame feeding both search and pose, the fine
stage costs no extra network; what the shortlist buys is robustness: the CNN cannot pick a sub-map whose
colours are nothing like the query's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from skyloc.descriptor import chi2_distances, normalise
from skyloc.search.keyframe import Match

CANDIDATES = 3


@dataclass
class HierarchicalSearch:
    """Histogram shortlist of `candidates` sub-maps, then the CNN keyframe nearest by cosine among them."""

    candidates: int = CANDIDATES
    method: str = "hierarchical"
    _histograms: list[np.ndarray] = field(default_factory=list, init=False)
    _features: list[np.ndarray] = field(default_factory=list, init=False)
    _owners: list[int] = field(default_factory=list, init=False)
    _matrices: tuple[np.ndarray, np.ndarray, np.ndarray] | None = field(default=None, init=False)

    def add(self, submap: int, keyframe_histograms: np.ndarray, keyframe_features: np.ndarray) -> None:
        if len(keyframe_histograms) != len(keyframe_features):
            raise ValueError("one histogram and one feature per keyframe")
        self._histograms.extend(np.asarray(keyframe_histograms, np.float32))
        self._features.extend(normalise(np.atleast_2d(keyframe_features)))
        self._owners.extend([submap] * len(keyframe_features))
        self._matrices = None

    def remove(self, submap: int) -> None:
        """Drop a sub-map's keyframes (a cell's sub-map refitted)."""
        keep = [i for i, owner in enumerate(self._owners) if owner != submap]
        self._histograms = [self._histograms[i] for i in keep]
        self._features = [self._features[i] for i in keep]
        self._owners = [self._owners[i] for i in keep]
        self._matrices = None

    def __len__(self) -> int:
        return len(self._owners)

    def shortlist(self, histogram: np.ndarray) -> list[int]:
        """The coarse stage: the first `candidates` distinct sub-maps in order of their nearest keyframe by χ²."""
        histograms, _, owners = self._arrays()
        order = owners[np.argsort(chi2_distances(histogram, histograms), kind="stable")]
        _, first = np.unique(order, return_index=True)
        return [int(s) for s in order[np.sort(first)][: self.candidates]]

    def search(self, histogram: np.ndarray | None, feature: np.ndarray, weigh=None) -> Match:
        if histogram is None:
            raise ValueError("hierarchical search needs the query's colour histogram")
        _, features, owners = self._arrays()
        keep = np.isin(owners, self.shortlist(histogram))
        distances = np.clip(1.0 - features[keep] @ normalise(feature), 0.0, 2.0)
        best = int(np.argmin(distances if weigh is None else weigh(owners[keep], distances)))
        return Match(int(owners[keep][best]), float(distances[best]))

    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self._owners:
            raise ValueError("no sub-map to search")
        if self._matrices is None:
            self._matrices = np.stack(self._histograms), np.stack(self._features), np.array(self._owners)
        return self._matrices
