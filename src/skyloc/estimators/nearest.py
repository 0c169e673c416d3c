"""The nearest-frame baseline: the GPS position of the most similar training frame (cosine over features)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from skyloc.descriptor import normalise


@dataclass
class NearestModel:
    """The position of the training frame whose features are most similar (cosine)."""

    features: np.ndarray  # (N, D) normalised
    positions: np.ndarray  # (N, 3)

    def nearest(self, features: np.ndarray) -> np.ndarray:
        """Index of the most similar training frame for each query row."""
        return np.argmax(normalise(np.atleast_2d(features)) @ self.features.T, axis=1)

    def predict(self, features: np.ndarray) -> np.ndarray:
        return self.positions[self.nearest(features)]

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"features": self.features, "positions": self.positions}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> NearestModel:
        return cls(np.asarray(a["features"], np.float32), np.asarray(a["positions"], float))


def fit_nearest(features: np.ndarray, positions: np.ndarray) -> NearestModel:
    return NearestModel(normalise(features), np.asarray(positions, float))


@dataclass
class NearestEstimator:
    """Fitted on the whole map when it is opened (its model is the map's own frames, so nothing is stored)."""

    kind: str = "nearest"
    scope: str = "map"
    inputs: str = "features"

    def fit(self, features: np.ndarray, positions: np.ndarray) -> NearestModel:
        return fit_nearest(features, positions)

    def load(self, arrays: dict[str, np.ndarray]) -> NearestModel:
        return NearestModel.from_arrays(arrays)
