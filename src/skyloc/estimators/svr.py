"""Three RBF SVRs (x, y, z) per sub-map, C = 100, targets centred per sub-map: the papers' headline method.

The `single` baseline is the same SVRs fitted on the whole map at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.svm import SVR

from skyloc.descriptor import normalise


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
class SvrEstimator:
    C: float = 100.0
    epsilon: float = 0.1
    kind: str = "svr"
    scope: str = "submap"
    inputs: str = "features"

    def fit(self, features: np.ndarray, positions: np.ndarray) -> SvrModel:
        return fit_svr(features, positions, self.C, self.epsilon)

    def load(self, arrays: dict[str, np.ndarray]) -> SvrModel:
        return SvrModel.from_arrays(arrays)
