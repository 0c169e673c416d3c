"""The protocols every position estimator follows: features → x, y, z in the map's ENU frame.

An estimator fits on (features, positions) and returns a model that predicts in NumPy and turns into plain
arrays for the map on disk (no pickle). Its `scope` says where its models live:
- "submap": one model per sub-map, fitted the moment the sub-map closes and never touched again;
- "map": one model for the whole map, refitted on every frame of the map at the end of each `learn`;
- "continual": one model updated at every sub-map close (`ContinualEstimator.update`), its state saved
  after each update; with `snapshots` the model as it stood after each sub-map is kept in that sub-map and the
  sub-map search picks one (multi-model), without them the latest state localises every frame.
Its `inputs` say what one row of `fit`'s and `predict`'s first argument is:
- "features": the describer's backbone feature of a sample (N, D) — the papers' SVRs, nearest;
- "thumbnails": the frame's pixels as the describer squashed them, (N, S, S, 3) uint8 — networks that read
  images (BitNet, the 4-layer CNN);
- "keypoints": a list of `skyloc.registration.register.Keypoints`, one per frame — ORB relocalisation.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class Model(Protocol):
    """A fitted estimator: features (N, D) → ENU positions (N, 3)."""

    def predict(self, features: np.ndarray) -> np.ndarray: ...

    def to_arrays(self) -> dict[str, np.ndarray]: ...


class Estimator(Protocol):
    """Fits a model on one sub-map's frames (or a whole map) and rebuilds it from the arrays it saved."""

    kind: str
    scope: str  # "submap" | "map"
    inputs: str  # "features" | "thumbnails" | "keypoints"

    def fit(self, features: np.ndarray, positions: np.ndarray) -> Model: ...

    def load(self, arrays: dict[str, np.ndarray]) -> Model: ...


class ContinualEstimator(Protocol):
    """Updates one model sub-map after sub-map; its state (model and whatever it remembers) is plain arrays."""

    kind: str
    scope: str  # "continual"
    inputs: str
    snapshots: bool  # keep the model after each sub-map in that sub-map, for the search to pick

    def update(self, state: dict[str, np.ndarray] | None, features: np.ndarray,
               positions: np.ndarray) -> dict[str, np.ndarray]: ...

    def snapshot(self, state: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...

    def load(self, arrays: dict[str, np.ndarray]) -> Model: ...
