"""Pretrained CNN global descriptors, their runtimes and weights: a frame → one pooled feature vector.

- `networks`: the feature networks (ResNet18, EfficientNet-Lite0 up to the global pool), each an entry of `BACKBONES`
  with its weights' input scaling, so adding one is one entry;
- `runtime`: a backbone exported once to ONNX, cached in the user's cache directory and run by onnxruntime (fast
  on CPU), in torch where that is not possible; its weights read as plain tensors and checked key by key.

`make_backbone` builds the one a map's `[descriptor]` names; `skyloc.describe` runs it on every frame.
"""

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from skyloc.backbones.networks import BACKBONES
from skyloc.backbones.runtime import CnnBackbone, Images
from skyloc.errors import SkylocError

__all__ = ["BACKBONES", "RUNTIMES", "Backbone", "make_backbone"]

RUNTIMES = ("auto", "onnx", "torch")


@runtime_checkable
class Backbone(Protocol):
    """A global image descriptor: RGB uint8 frames in, float32 (N, dim) features out."""

    name: str
    dim: int
    input_size: int

    def preprocess(self, images: Images) -> np.ndarray:
        """RGB uint8 images -> the network's NCHW float32 input batch."""
        ...

    def forward_batch(self, x: np.ndarray) -> np.ndarray:
        """A preprocessed NCHW float32 batch -> float32 (N, dim) pooled features."""
        ...

    def describe(self, images: Images) -> np.ndarray:
        """RGB uint8 images -> float32 (N, dim) pooled features (not L2-normalised)."""
        ...


def make_backbone(name: str = "efficientnet-lite0", weights_path: Path | None = None, runtime: str = "auto",
                  input_size: int = 224, threads: int | None = None) -> Backbone:
    """The named backbone with its weights; runtime "auto" (onnx, else torch with a warning), "onnx" or "torch".

    `threads` sets onnxruntime's intra-op threads (default: all CPUs); the torch runtime keeps torch's setting.
    """
    spec = BACKBONES.get(name)
    if spec is None:
        raise SkylocError(f"unknown backbone {name!r}: choose one of {', '.join(BACKBONES)}")
    if runtime not in RUNTIMES:
        raise SkylocError(f"unknown runtime {runtime!r}: choose one of {', '.join(RUNTIMES)}")
    if not isinstance(input_size, int) or input_size < 32:
        raise SkylocError(f"{name}: input size must be an integer of at least 32, got {input_size!r}")
    if weights_path is None:
        if spec.default_weights is None:
            raise SkylocError(spec.needs_weights)
        weights = spec.default_weights()
    else:
        weights = Path(weights_path).expanduser()
    if not weights.is_file():
        raise SkylocError(f"{weights}: weights file not found")
    return CnnBackbone(name, spec, weights, runtime, input_size, threads)
