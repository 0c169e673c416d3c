"""PoseNet + EWC (the papers' continual baseline, 003): one pose head trained sub-map after sub-map, with
elastic weight consolidation (Kirkpatrick et al. 2017) holding the weights that mattered to earlier sub-maps.

The head is PoseNet's (`skyloc.estimators.posenet`) on the frozen backbone feature. At each sub-map close it is
trained on that sub-map alone (Adam, lr 1e-3, `epochs`), its loss plus λ/2 · Σ F_i (θ_i − θ*_i)², where θ* are
the weights after the previous sub-map and F the diagonal Fisher information summed over the previous
sub-maps (of the head as a unit-variance Gaussian over x, y, z: the mean squared gradient of each output).
Targets are positions in the map's frame divided by SCALE_M: a continual model cannot centre on a flight it
has not seen yet. The state (weights, Fisher) is saved after every update; the head localises every frame
(single model, scope "continual", no search).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from skyloc.estimators.posenet import PoseModel, pose_head
from skyloc.estimators.replay import latent
from skyloc.estimators.torchfit import fit_regressor, from_state, seeded, to_state

SCALE_M = 100.0  # one sub-map's length: targets of a few units across a flight of kilometres


def fisher(head: nn.Module, x: torch.Tensor) -> dict[str, torch.Tensor]:
    """Diagonal Fisher information of the head as a unit-variance Gaussian over x, y, z: the mean over samples of
    Σ_k (∂f_k/∂θ)². (The loss gradient's square, the "empirical" Fisher, vanishes once a sub-map is fitted.)"""
    total = {n: torch.zeros_like(p) for n, p in head.named_parameters()}
    for i in range(len(x)):
        out = head(x[i:i + 1])[0]
        for k in range(len(out)):
            head.zero_grad()
            out[k].backward(retain_graph=k < len(out) - 1)
            for n, p in head.named_parameters():
                total[n] += p.grad.detach() ** 2
    return {n: t / len(x) for n, t in total.items()}


@dataclass
class EwcEstimator:
    epochs: int = 100
    lr: float = 1e-3
    batch: int = 32
    ewc_lambda: float = 1000.0
    seed: int = 0
    snapshots: bool = False
    kind: str = "posenet-ewc"
    scope: str = "continual"
    inputs: str = "features"

    def update(self, state: dict[str, np.ndarray] | None, features: np.ndarray,
               positions: np.ndarray) -> dict[str, np.ndarray]:
        """Train on one sub-map with the EWC penalty of the earlier ones; the new state (weights and Fisher)."""
        x = torch.from_numpy(latent(features))
        y = torch.from_numpy(np.asarray(positions, float) / SCALE_M).float()
        updates = int(state["updates"]) + 1 if state else 1
        with seeded(self.seed + updates):
            head = pose_head(x.shape[1])
            penalty = None
            if state is not None:
                from_state(head, {k[len("head."):]: v for k, v in state.items() if k.startswith("head.")})
                anchor = {n: p.detach().clone() for n, p in head.named_parameters()}
                weight = {n: torch.from_numpy(state[f"fisher.{n}"]) for n in anchor}

                def penalty() -> torch.Tensor:
                    return self.ewc_lambda / 2 * sum((weight[n] * (p - anchor[n]) ** 2).sum()
                                                     for n, p in head.named_parameters())
            fit_regressor(head, x, y, self.epochs, self.lr, self.batch, penalty)
            new = fisher(head, x)
        arrays = {f"head.{k}": v for k, v in to_state(head).items()}
        for n, f in new.items():
            arrays[f"fisher.{n}"] = (f + torch.from_numpy(state[f"fisher.{n}"]) if state else f).numpy()
        return {**arrays, "centre": np.zeros(3), "scale": np.array(SCALE_M), "updates": np.array(updates)}

    def snapshot(self, state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {}

    def load(self, arrays: dict[str, np.ndarray]) -> PoseModel:
        return PoseModel.from_arrays(arrays)
