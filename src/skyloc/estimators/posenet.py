"""The PoseNet baseline (Kendall et al. 2015, as the papers compare with it): a regression head on the pretrained
backbone, trained on the whole flight at the end of `learn` (scope "map").

The backbone stays frozen: its pooled feature (the describer's, shared with search) feeds a fully connected
layer of 1,024 units (ReLU) and a linear layer regressing x, y, z, as PoseNet's head on GoogLeNet's pool. This
is lighter than PoseNet, which fine-tunes the whole network end to end; on these CPUs and flights of a few
hundred frames the head is what can be trained in flight. Targets are centred on the flight's mean position
and divided by its widest per-axis spread. Adam, lr 1e-3, 100 epochs, batch 32.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from skyloc.errors import SkylocError
from skyloc.estimators.replay import latent
from skyloc.estimators.torchfit import capped, fit_regressor, from_state, scaled_targets, seeded, to_state

HIDDEN = 1024


def pose_head(dim: int) -> nn.Module:
    return nn.Sequential(nn.Linear(dim, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, 3))


@dataclass
class PoseModel:
    """A pose head and the centre/scale its targets were normalised by."""

    head: nn.Module
    centre: np.ndarray  # (3,)
    scale: float

    def predict(self, features: np.ndarray) -> np.ndarray:
        with capped():
            out = self.head.eval()(torch.from_numpy(latent(features))).numpy().astype(float)
        return out * self.scale + self.centre

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {**{f"head.{k}": v for k, v in to_state(self.head).items()},
                "centre": self.centre, "scale": np.array(self.scale)}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> PoseModel:
        if "head.0.weight" not in a or "centre" not in a:
            raise SkylocError("pose model lacks its head or centre arrays")
        head = pose_head(a["head.0.weight"].shape[1])
        from_state(head, {k[len("head."):]: v for k, v in a.items() if k.startswith("head.")})
        return cls(head, np.asarray(a["centre"], float), float(a["scale"]))


@dataclass
class PoseNetEstimator:
    epochs: int = 100
    lr: float = 1e-3
    batch: int = 32
    seed: int = 0
    kind: str = "posenet"
    scope: str = "map"
    inputs: str = "features"

    def fit(self, features: np.ndarray, positions: np.ndarray) -> PoseModel:
        y, centre, scale = scaled_targets(positions)
        x = torch.from_numpy(latent(features))
        with seeded(self.seed):
            head = pose_head(x.shape[1])
            fit_regressor(head, x, y, self.epochs, self.lr, self.batch)
        return PoseModel(head, centre, scale)

    def load(self, arrays: dict[str, np.ndarray]) -> PoseModel:
        return PoseModel.from_arrays(arrays)
