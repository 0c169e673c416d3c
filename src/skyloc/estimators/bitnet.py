"""BitNet (paper 001) and the unbinarised 4-layer network (000/001): a small CNN on the frame's pixels → x, y, z.

Four 3×3 convolutions (stride 2, batch norm, ReLU), global average pooling, one fully connected layer with three
outputs. BitNet binarises the convolution weights, W̃ = Sign(W − mean W), scaled back by β = mean |W − mean W|,
with the straight-through estimator for their gradients, and quantises each convolution's input activations to
b = 8 bits, x̃ = Clip(x·Q_b/γ, −Q_b + ε, Q_b − ε), Q_b = 2^(b−1), γ = max |x| (per sample), rounded to
the integers of that range with a straight-through gradient, and rescaled by γ/Q_b after the convolution
(BitNet's dequantisation). Targets are centred on the sub-map's mean position and divided by its
largest per-axis spread, so one learning rate suits every sub-map. Adam, lr 1e-3, 100 epochs.

On disk a BitNet convolution is its packed sign bits and β (1 bit per weight); the 4-layer network's are float32.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import nn

from skyloc.estimators.torchfit import capped, fit_regressor, from_state, scaled_targets, seeded, to_state

CHANNELS = (16, 32, 64, 64)
BITS = 8
EPS = 1e-5


class SignSTE(torch.autograd.Function):
    """Sign(W − mean W) forward (0 counts as +1); the gradient passes straight through (identity)."""

    @staticmethod
    def forward(ctx, w: torch.Tensor) -> torch.Tensor:
        return torch.where(w - w.mean() >= 0, 1.0, -1.0).to(w.dtype)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        return grad


def binarise(w: torch.Tensor) -> torch.Tensor:
    """W̃ = Sign(W − mean W), with the straight-through estimator."""
    return SignSTE.apply(w)


class RoundSTE(torch.autograd.Function):
    """Round to the nearest integer of the b-bit range [−Q_b + 1, Q_b − 1]; the gradient passes straight through."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, q: float) -> torch.Tensor:
        return torch.clamp(torch.round(x), -q + 1, q - 1)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        return grad, None


def absmax_scale(x: torch.Tensor, bits: int = BITS, eps: float = EPS) -> tuple[torch.Tensor, torch.Tensor]:
    """x̃ = Clip(x·Q_b/γ, −Q_b + ε, Q_b − ε), Q_b = 2^(b−1), γ = max |x| per sample (001's formula); (x̃, γ)."""
    q = 2.0 ** (bits - 1)
    gamma = x.detach().abs().flatten(1).amax(1).clamp_min(eps).view(-1, *([1] * (x.dim() - 1)))
    return torch.clamp(x * q / gamma, -q + eps, q - eps), gamma


def quantise(x: torch.Tensor, bits: int = BITS, eps: float = EPS) -> tuple[torch.Tensor, torch.Tensor]:
    """`absmax_scale`, rounded to b-bit integers (straight-through): the activations a BitNet convolution sees."""
    scaled, gamma = absmax_scale(x, bits, eps)
    return RoundSTE.apply(scaled, 2.0 ** (bits - 1)), gamma


class BitConv2d(nn.Conv2d):
    """A convolution with binarised weights on 8-bit activations, dequantised by β·γ / Q_b.

    Loaded from disk (`fixed_beta` set) its weights are the stored signs (±1) and β is the stored one."""

    fixed_beta: float | None = None

    def signs_and_beta(self) -> tuple[torch.Tensor, float]:
        w = self.weight
        if self.fixed_beta is not None:
            return w, self.fixed_beta
        return binarise(w), float((w - w.mean()).abs().mean().detach())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        signs, beta = self.signs_and_beta()
        xq, gamma = quantise(x)
        y = nn.functional.conv2d(xq, signs, None, self.stride, self.padding)
        y = y * (beta * gamma / 2.0 ** (BITS - 1))
        return y + self.bias.view(1, -1, 1, 1) if self.bias is not None else y


class FourLayerNet(nn.Module):
    """4 × (conv 3×3 stride 2 → batch norm → ReLU), global average pool, FC → 3."""

    def __init__(self, binary: bool) -> None:
        super().__init__()
        conv = BitConv2d if binary else nn.Conv2d
        layers: list[nn.Module] = []
        previous = 3
        for channels in CHANNELS:
            layers += [conv(previous, channels, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(channels),
                       nn.ReLU()]
            previous = channels
        self.features = nn.Sequential(*layers)
        self.head = nn.Linear(previous, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x).mean(dim=(2, 3)))


def to_input(thumbnails: np.ndarray, size: int) -> torch.Tensor:
    """(N, S, S, 3) uint8 → (N, 3, size, size) float32 scaled to about ±2."""
    thumbnails = np.asarray(thumbnails)
    if thumbnails.ndim == 3:
        thumbnails = thumbnails[None]
    if thumbnails.shape[1:3] != (size, size):
        thumbnails = np.stack([cv2.resize(t, (size, size), interpolation=cv2.INTER_AREA) for t in thumbnails])
    x = torch.from_numpy(np.ascontiguousarray(thumbnails)).permute(0, 3, 1, 2).float()
    return (x / 255.0 - 0.5) / 0.25


@dataclass
class NetModel:
    """A trained 4-layer network (BitNet or not) and the centre/scale its targets were normalised by."""

    net: FourLayerNet
    binary: bool
    input_size: int
    centre: np.ndarray  # (3,)
    scale: float

    def predict(self, thumbnails: np.ndarray) -> np.ndarray:
        with capped():
            out = self.net.eval()(to_input(thumbnails, self.input_size)).numpy().astype(float)
        return out * self.scale + self.centre

    def to_arrays(self) -> dict[str, np.ndarray]:
        arrays = {"binary": np.array(self.binary), "input_size": np.array(self.input_size),
                  "centre": self.centre, "scale": np.array(self.scale)}
        binarised = {f"{n}.weight": m for n, m in self.net.named_modules() if isinstance(m, BitConv2d) and self.binary}
        for name, value in to_state(self.net).items():
            if name in binarised:  # 1 bit per weight, and β: exactly what the forward pass uses
                with capped():  # the threads a prediction uses: a reduction's last bit depends on them
                    signs, beta = binarised[name].signs_and_beta()
                arrays[f"{name}.bits"] = np.packbits(signs.detach().numpy().ravel() > 0)
                arrays[f"{name}.shape"] = np.array(value.shape)
                arrays[f"{name}.beta"] = np.array(beta, np.float64)
            else:
                arrays[name] = value
        return arrays

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> NetModel:
        binary = bool(a["binary"])
        state = {k: v for k, v in a.items() if k not in ("binary", "input_size", "centre", "scale")
                 and not k.endswith((".bits", ".shape", ".beta"))}
        betas = {}
        for key in [k for k in a if k.endswith(".bits")]:
            name = key[:-len(".bits")]
            shape = tuple(int(s) for s in a[f"{name}.shape"])
            signs = np.unpackbits(a[key])[:int(np.prod(shape))].reshape(shape)
            state[name] = np.where(signs, 1.0, -1.0).astype(np.float32)
            betas[name[:-len(".weight")]] = float(a[f"{name}.beta"])
        net = FourLayerNet(binary)
        from_state(net, state)
        for name, module in net.named_modules():
            if name in betas:
                module.fixed_beta = betas[name]
        return cls(net, binary, int(a["input_size"]), np.asarray(a["centre"], float), float(a["scale"]))


@dataclass
class NetEstimator:
    """Fits a 4-layer network per sub-map (`scope` "submap") or on the whole map ("map"), on the frames' pixels."""

    binary: bool
    epochs: int = 100
    lr: float = 1e-3
    input_size: int = 128
    batch: int = 32
    seed: int = 0
    kind: str = "bitnet"
    scope: str = "submap"
    inputs: str = "thumbnails"

    def fit(self, thumbnails: np.ndarray, positions: np.ndarray) -> NetModel:
        y, centre, scale = scaled_targets(positions)
        x = to_input(thumbnails, self.input_size)
        with seeded(self.seed):
            net = FourLayerNet(self.binary)
            fit_regressor(net, x, y, self.epochs, self.lr, self.batch)
        return NetModel(net.eval(), self.binary, self.input_size, centre, scale)

    def load(self, arrays: dict[str, np.ndarray]) -> NetModel:
        return NetModel.from_arrays(arrays)
