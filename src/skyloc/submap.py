"""Cutting a trajectory into sub-maps as it is flown, and picking each sub-map's keyframes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Segmenter:
    """Online segmentation: feed ENU positions in flight order; `add` says when the current sub-map closes.

    A sub-map closes on the frame after which the path since its first frame exceeds `length_m`, provided it
    holds at least `min_frames` frames. The next frame starts the next sub-map.
    """

    length_m: float
    min_frames: int
    _count: int = field(default=0, init=False)
    _path_m: float = field(default=0.0, init=False)
    _last: np.ndarray | None = field(default=None, init=False)

    def add(self, enu: np.ndarray) -> bool:
        """Add one frame to the open sub-map; True if that frame closes it."""
        enu = np.asarray(enu, float)
        if self._last is not None and self._count:
            self._path_m += float(np.linalg.norm(enu - self._last))
        self._last = enu
        self._count += 1
        if self._path_m > self.length_m and self._count >= self.min_frames:
            self._count, self._path_m = 0, 0.0
            return True
        return False

    @property
    def open_frames(self) -> int:
        """Frames in the sub-map not yet closed."""
        return self._count


def keyframe_indices(n_frames: int, count: int) -> list[int]:
    """Evenly spaced keyframes, always the first and the last: 3 gives first, middle, last."""
    if n_frames <= 0:
        return []
    if count == 1:
        return [n_frames // 2]
    return sorted({int(round(i)) for i in np.linspace(0, n_frames - 1, min(count, n_frames))})
