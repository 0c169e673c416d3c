"""One frame → its descriptors: one backbone pass (feeds search and pose) and, when asked, the colour histogram."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from skyloc.backbones import Backbone, make_backbone
from skyloc.config import DescriptorConfig
from skyloc.descriptor import check_rgb, colour_histogram
from skyloc.io.image import image_size, load_image, pick_reduce

ROTATE = {90: cv2.ROTATE_90_CLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_COUNTERCLOCKWISE}


@dataclass
class Description:
    feature: np.ndarray  # (D,) backbone feature, raw (estimators normalise)
    histogram: np.ndarray | None  # (5·prod(bins),) or None when not asked for
    ms: dict[str, float] = field(default_factory=dict)  # backbone, histogram
    thumbnail: np.ndarray | None = None  # (S, S, 3) uint8: the frame as squashed for the CNN (networks on pixels)


@dataclass
class Describer:
    backbone: Backbone
    bins: tuple[int, int, int] = (8, 12, 3)

    def load(self, path: Path, longer_side: int = 0) -> np.ndarray:
        """Decode a frame at the smallest size whose longer side still covers the CNN input and `longer_side`
        (JPEG decodes reduced: several times faster than decoding in full)."""
        width, height = image_size(path)
        return load_image(path, pick_reduce(max(width, height), max(self.backbone.input_size, longer_side)))

    def describe(self, image: np.ndarray, histogram: bool = True) -> Description:
        """Squash the frame to the CNN's square input once; the backbone and the histogram both read that."""
        t0 = time.perf_counter()
        check_rgb(image)
        size = self.backbone.input_size
        if image.shape[:2] != (size, size):
            image = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
        feature = self.backbone.describe([image])[0]
        t1 = time.perf_counter()
        hist = colour_histogram(image, self.bins) if histogram else None
        t2 = time.perf_counter()
        return Description(feature, hist, {"backbone": (t1 - t0) * 1e3, "histogram": (t2 - t1) * 1e3}, image)

    def describe_turned(self, image: np.ndarray, rotations: tuple[int, ...]) -> list[Description]:
        """Descriptions of the frame turned clockwise by each angle (0, 90, 180, 270 degrees)."""
        return [self.describe(image if r == 0 else cv2.rotate(image, ROTATE[r])) for r in rotations]


def make_describer(config: DescriptorConfig) -> Describer:
    weights = Path(config.weights) if config.weights else None
    backbone = make_backbone(config.backbone, weights_path=weights, runtime=config.runtime, input_size=config.input_size)
    return Describer(backbone, tuple(config.histogram_bins))
