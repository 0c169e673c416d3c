"""What the torch estimators share: seeded, thread-capped training of a regressor, and state dicts as plain arrays."""

from __future__ import annotations

import contextlib
from typing import Callable, Iterator

import numpy as np
import torch
from torch import nn

from skyloc.errors import SkylocError

THREADS = 1  # training and prediction run beside the flight's own work (description, search): on 2 busy cores
# a second torch thread made a training step of the pose head 6 times slower (61 vs 10 ms), and a 4-layer
# network's prediction 10-100 times slower (300-800 ms vs 3-50 ms), not faster


@contextlib.contextmanager
def capped() -> Iterator[None]:
    """Torch capped at THREADS threads (and no autograd) for a prediction."""
    threads = torch.get_num_threads()
    torch.set_num_threads(min(threads, THREADS))
    try:
        with torch.no_grad():
            yield
    finally:
        torch.set_num_threads(threads)


@contextlib.contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Reproducible initialisation and shuffling, with torch capped at THREADS threads."""
    threads = torch.get_num_threads()
    torch.set_num_threads(min(threads, THREADS))
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            yield
    finally:
        torch.set_num_threads(threads)


def scaled_targets(positions: np.ndarray) -> tuple[torch.Tensor, np.ndarray, float]:
    """Targets (p − centre) / scale as a float tensor, with the centre and scale: zero mean, the widest axis of
    unit spread (so one learning rate suits a 50 m sub-map and a 5 km flight)."""
    positions = np.asarray(positions, float)
    centre, scale = positions.mean(0), float(max(positions.std(0).max(), 1.0))
    return torch.from_numpy((positions - centre) / scale).float(), centre, scale


def fit_regressor(net: nn.Module, x: torch.Tensor, y: torch.Tensor, epochs: int, lr: float, batch: int,
                  penalty: Callable[[], torch.Tensor] | None = None) -> None:
    """Adam on mean squared error, shuffled mini-batches, `epochs` passes; `penalty()` is added to each loss."""
    optimiser = torch.optim.Adam(net.parameters(), lr=lr)
    net.train()
    for _ in range(epochs):
        for index in torch.randperm(len(x)).split(batch):
            if len(index) < 2 and len(x) >= 2:  # batch norm needs two samples; fold a lone last one away
                continue
            optimiser.zero_grad()
            loss = nn.functional.mse_loss(net(x[index]), y[index])
            if penalty is not None:
                loss = loss + penalty()
            loss.backward()
            optimiser.step()
    net.eval()


def to_state(net: nn.Module) -> dict[str, np.ndarray]:
    """Parameters and buffers as float32/int64 arrays, by their state-dict names."""
    return {k: v.detach().cpu().numpy().copy() for k, v in net.state_dict().items()}


def from_state(net: nn.Module, arrays: dict[str, np.ndarray]) -> None:
    """Load arrays saved by `to_state`; a missing or misshapen one is a SkylocError."""
    try:
        net.load_state_dict({k: torch.from_numpy(np.asarray(v).copy()) for k, v in arrays.items()})
    except (RuntimeError, KeyError) as exc:
        raise SkylocError(f"model arrays do not fit the network ({str(exc).splitlines()[0]})") from None
