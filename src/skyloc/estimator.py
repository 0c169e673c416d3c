"""Position estimators: descriptor features → x, y, z in the map's ENU frame.

Every estimator fits on (features, positions) and returns a model that predicts in NumPy and
turns into plain arrays for the map on disk (no pickle). `svr` is the papers' headline method: three RBF
SVRs (x, y, z) per sub-map, C = 100, targets centred per sub-map. `nearest` returns the position of the most
similar training frame. The `single` baseline is `svr` fitted on the whole flight at once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from sklearn.svm import SVR

from skyloc.config import EstimatorConfig
from skyloc.descriptor import normalise


class Model(Protocol):
    """A fitted estimator: features (N, D) → ENU positions (N, 3)."""

    def predict(self, features: np.ndarray) -> np.ndarray: ...

    def to_arrays(self) -> dict[str, np.ndarray]: ...


class Estimator(Protocol):
    """Fits a model on one sub-map's frames (or a whole flight) and rebuilds it from the arrays it saved."""

    kind: str

    def fit(self, features: np.ndarray, positions: np.ndarray) -> Model: ...

    def load(self, arrays: dict[str, np.ndarray]) -> Model: ...


@dataclass
class SvrModel:
    """Three RBF SVRs sharing one support set: prediction is one kernel row times a (K, 3) coefficient matrix."""

    support: np.ndarray  # (K, D) float32, normalised features of the support vectors (union over x, y, z)
    dual: np.ndarray  # (K, 3) dual coefficients, zero where a vector supports only some axes
    intercept: np.ndarray  # (3,)
    centre: np.ndarray  # (3,) mean position of the training frames (targets were centred on it)
    gamma: float

    def predict(self, features: np.ndarray) -> np.ndarray:
        x = normalise(np.atleast_2d(features))
        sq = (x * x).sum(1)[:, None] + (self.support * self.support).sum(1)[None, :] - 2.0 * x @ self.support.T
        kernel = np.exp(-self.gamma * np.maximum(sq, 0.0))
        return kernel @ self.dual + self.intercept + self.centre

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"support": self.support, "dual": self.dual, "intercept": self.intercept,
                "centre": self.centre, "gamma": np.array(self.gamma)}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> SvrModel:
        return cls(np.asarray(a["support"], np.float32), np.asarray(a["dual"], float), np.asarray(a["intercept"], float),
                   np.asarray(a["centre"], float), float(a["gamma"]))


def fit_svr(features: np.ndarray, positions: np.ndarray, C: float = 100.0, epsilon: float = 0.1) -> SvrModel:
    """Fit x, y, z SVRs (RBF, gamma = 1 / (D · var(X)), sklearn's 'scale') on centred positions."""
    x = normalise(features).astype(np.float64)
    positions = np.asarray(positions, float)
    centre = positions.mean(0)
    if len(x) < 2:  # an SVR needs two samples; one frame predicts its own position
        return SvrModel(x[:0].astype(np.float32), np.zeros((0, 3)), np.zeros(3), centre, 1.0)
    variance = float(x.var())
    gamma = 1.0 / (x.shape[1] * variance) if variance > 0 else 1.0
    dual = np.zeros((len(x), 3))
    intercept = np.zeros(3)
    for axis in range(3):
        svr = SVR(kernel="rbf", C=C, epsilon=epsilon, gamma=gamma).fit(x, positions[:, axis] - centre[axis])
        dual[svr.support_, axis] = svr.dual_coef_[0]
        intercept[axis] = svr.intercept_[0]
    used = np.flatnonzero(np.abs(dual).sum(1) > 0)
    return SvrModel(x[used].astype(np.float32), dual[used], intercept, centre, gamma)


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
class SvrEstimator:
    C: float = 100.0
    epsilon: float = 0.1
    kind: str = "svr"

    def fit(self, features: np.ndarray, positions: np.ndarray) -> SvrModel:
        return fit_svr(features, positions, self.C, self.epsilon)

    def load(self, arrays: dict[str, np.ndarray]) -> SvrModel:
        return SvrModel.from_arrays(arrays)


@dataclass
class NearestEstimator:
    kind: str = "nearest"

    def fit(self, features: np.ndarray, positions: np.ndarray) -> NearestModel:
        return fit_nearest(features, positions)

    def load(self, arrays: dict[str, np.ndarray]) -> NearestModel:
        return NearestModel.from_arrays(arrays)


def make_estimator(config: EstimatorConfig) -> Estimator:
    """The estimator of a configured kind: `svr` per sub-map, `single` the same SVRs on the whole flight."""
    if config.kind in ("svr", "single"):
        return SvrEstimator(config.C, config.epsilon_m)
    return NearestEstimator()
