"""The latent replay classifier trained with AR1* (papers 002–004; Pellegrini et al., IROS 2020).

Topological localisation: a frame is given a class, a group of consecutive training frames, and the class's
mean flight coordinate is its position. Each sub-map, as it closes, is one mini-batch of `classes` new classes
(its frames cut into that many consecutive runs; 004 makes a mini-batch every two classes, and two classes
per sub-map is what its three keyframes delimit) and is trained on at once: `epochs` of SGD, batch 128,
cross-entropy, lr 1e-3, on its own patterns mixed with the replay memory.

The latent layer is the backbone's global average pool (the 1280-d pooled feature of EfficientNet-Lite0),
the counterpart of MobileNetV1's pool6 that 004 and Pellegrini et al. replay at. Everything below it is the
frozen pretrained backbone (the one the sub-map search runs anyway, so a latent pattern costs nothing more) and
above it, as above pool6, is the output layer: a linear classifier over every class seen so far, new classes'
rows starting at zero. The replay memory holds `memory` latent patterns balanced over the classes: after each
mini-batch every class keeps memory // classes of them at random (old classes are thinned, new ones sampled
from their patterns), the class-balanced form of AR1*'s "replace memory/i patterns after batch i".

An epoch is counted over a full memory plus the new mini-batch (ceil((memory + new) / 128) SGD steps), whatever the
memory holds yet: the papers' 4 epochs at lr 1e-3 assume mini-batches of hundreds of video frames and a full
1500-pattern memory, where a sub-map here brings 10–40 patterns, so 4 passes over what there is are 4–12 steps
and leave the classifier near its zero start (measured on the demo flight, 35 classes of 55 m: topological
accuracy 0.51 single-model with 4 passes, 0.80 with 4 full-memory epochs; see docs/papers-vs-ours.md).

AR1*'s other two parts are not here: the lower layers are frozen rather than slowed by Synaptic
Intelligence (nothing below the latent layer learns), and the output layer is trained directly, without
CWR*'s consolidated class weights.

`replay` keeps a snapshot of the classifier after each mini-batch in its sub-map (multi-model: the sub-map
search picks it), `replay-single` localises with the one continually updated classifier.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from skyloc.descriptor import normalise
from skyloc.errors import SkylocError
from skyloc.estimators.torchfit import seeded


def latent(features: np.ndarray) -> np.ndarray:
    """The pooled feature, L2-normalised and scaled to unit mean square per dimension (so lr 1e-3 moves logits)."""
    features = np.atleast_2d(features)
    return normalise(features) * np.float32(np.sqrt(features.shape[1]))


@dataclass
class ReplayModel:
    """A linear classifier over latent patterns; class → mean flight coordinate."""

    weight: np.ndarray  # (C, D)
    bias: np.ndarray  # (C,)
    centres: np.ndarray  # (C, 3) mean position of each class's frames

    def classify(self, features: np.ndarray) -> np.ndarray:
        return np.argmax(latent(features) @ self.weight.T + self.bias, axis=1)

    def predict(self, features: np.ndarray) -> np.ndarray:
        return self.centres[self.classify(features)]

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"weight": self.weight, "bias": self.bias, "centres": self.centres}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> ReplayModel:
        try:
            return cls(np.asarray(a["weight"], np.float32), np.asarray(a["bias"], np.float32),
                       np.asarray(a["centres"], float))
        except KeyError as exc:
            raise SkylocError(f"replay model lacks array {exc}") from None


def frame_ranks(positions: np.ndarray) -> np.ndarray:
    """Flight-order index of each sample's frame (samples of one frame at several rotations share its position)."""
    _, first, inverse = np.unique(positions, axis=0, return_index=True, return_inverse=True)
    rank_of_unique = np.argsort(np.argsort(first))
    return rank_of_unique[inverse.ravel()]


def train(model: ReplayModel, x: np.ndarray, y: np.ndarray, epochs: int, lr: float, batch: int,
          epoch_patterns: int = 0) -> ReplayModel:
    """SGD on cross-entropy over every class, shuffled mini-batches; an epoch is ceil(max(len(x), epoch_patterns) /
    batch) steps (passes over x repeat, each reshuffled, until the epoch's steps are done)."""
    layer = nn.Linear(x.shape[1], len(model.centres))
    with torch.no_grad():
        layer.weight.copy_(torch.from_numpy(model.weight))
        layer.bias.copy_(torch.from_numpy(model.bias))
    optimiser = torch.optim.SGD(layer.parameters(), lr=lr)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y.astype(np.int64))
    steps, done = epochs * -(-max(len(xt), epoch_patterns) // batch), 0
    while done < steps:
        for index in torch.randperm(len(xt)).split(batch):
            optimiser.zero_grad()
            nn.functional.cross_entropy(layer(xt[index]), yt[index]).backward()
            optimiser.step()
            done += 1
            if done == steps:
                break
    return ReplayModel(layer.weight.detach().numpy().copy(), layer.bias.detach().numpy().copy(), model.centres)


def balanced_memory(x: np.ndarray, y: np.ndarray, size: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of at most `size` patterns, size // classes (or all it has) of each class, at random."""
    classes = np.unique(y)
    if not len(classes) or size <= 0:
        return np.zeros(0, int)
    quota = max(size // len(classes), 1)
    keep = [rng.permutation(np.flatnonzero(y == c))[:quota] for c in classes]
    return np.sort(np.concatenate(keep))[:size]


@dataclass
class ReplayEstimator:
    """One classifier updated at every sub-map close (scope "continual"), with a latent replay memory."""

    snapshots: bool = True
    classes: int = 2  # per mini-batch (sub-map)
    memory: int = 1500
    epochs: int = 4
    lr: float = 1e-3
    batch: int = 128
    seed: int = 0
    kind: str = "replay"
    scope: str = "continual"
    inputs: str = "features"

    def update(self, state: dict[str, np.ndarray] | None, features: np.ndarray,
               positions: np.ndarray) -> dict[str, np.ndarray]:
        """Train on one mini-batch (a closed sub-map's samples) plus the memory; the new state, memory included."""
        x_new = latent(features)
        positions = np.asarray(positions, float)
        if state is None:
            state = {"weight": np.zeros((0, x_new.shape[1]), np.float32), "bias": np.zeros(0, np.float32),
                     "centres": np.zeros((0, 3)), "memory": np.zeros((0, x_new.shape[1]), np.float32),
                     "memory_class": np.zeros(0, np.int64), "frame_positions": np.zeros((0, 3)),
                     "frame_class": np.zeros(0, np.int64), "batches": np.array(0)}
        ranks = frame_ranks(positions)
        n_frames = int(ranks.max()) + 1
        k = min(self.classes, n_frames)
        first = len(state["centres"])
        y_new = first + ranks * k // n_frames
        centres = np.array([positions[y_new == c].mean(0) for c in range(first, first + k)])
        old = ReplayModel.from_arrays(state)
        model = ReplayModel(np.concatenate([old.weight, np.zeros((k, x_new.shape[1]), np.float32)]),
                            np.concatenate([old.bias, np.zeros(k, np.float32)]), np.concatenate([old.centres, centres]))
        x = np.concatenate([x_new, state["memory"]]).astype(np.float32)
        y = np.concatenate([y_new, state["memory_class"]])
        batches = int(state["batches"]) + 1
        with seeded(self.seed + batches):  # epochs as over a full memory plus the new patterns (see the docstring)
            model = train(model, x, y, self.epochs, self.lr, self.batch, self.memory + len(x_new))
        keep = balanced_memory(x, y, self.memory, np.random.default_rng(self.seed + batches))
        frames = np.unique(ranks, return_index=True)[1]  # one sample per frame, in flight order
        return {**model.to_arrays(), "memory": x[keep], "memory_class": y[keep],
                "frame_positions": np.concatenate([state["frame_positions"], positions[frames]]),
                "frame_class": np.concatenate([state["frame_class"], y_new[frames]]), "batches": np.array(batches)}

    def snapshot(self, state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The classifier as it is after this mini-batch, for its sub-map (multi-model); nothing for single."""
        return ReplayModel.from_arrays(state).to_arrays() if self.snapshots else {}

    def load(self, arrays: dict[str, np.ndarray]) -> ReplayModel:
        return ReplayModel.from_arrays(arrays)


def topological_accuracy(state: dict[str, np.ndarray], truth: np.ndarray, given: np.ndarray) -> float:
    """Share of test frames given the right class: the class of the training frame nearest the frame's GPS,
    against the class the classifier gave (`ReplayModel.classify`)."""
    truth = np.atleast_2d(truth)
    nearest = np.argmin(np.linalg.norm(truth[:, None] - state["frame_positions"][None], axis=2), axis=1)
    return float(np.mean(state["frame_class"][nearest] == np.asarray(given)))
