"""Cutting a trajectory into sub-maps as it is flown, and picking each sub-map's keyframes.

Two ways: along the track (`Segmenter`, the papers': a sub-map is a stretch of path, and nothing is ever
retrained), or by place (`CellSegmenter`: a sub-map is a square cell of the ground, and a revisit joins the
cell it revisits, whose sub-map is then refitted on its old and new frames: only that cell is retrained).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

Cell = tuple[int, int]  # (east, north) index of a square of the grid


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


def cell_of(enu: np.ndarray, cell_m: float) -> Cell:
    """The grid cell holding an ENU position: squares of side `cell_m`, cell (0, 0) centred on the map's anchor
    (the first frame learnt: centred, its line of flight does not run along a cell's edge)."""
    return math.floor(float(enu[0]) / cell_m + 0.5), math.floor(float(enu[1]) / cell_m + 0.5)


@dataclass
class Closing:
    """A cell's pending frames to learn now: into a new sub-map, or into the cell's sub-map (a revisit)."""

    cell: Cell
    frames: list[int]  # indices of the frames fed to `CellSegmenter.add`, in flight order
    revisit: bool  # the cell already had a sub-map: refit it on its old frames and these


@dataclass
class CellSegmenter:
    """Online segmentation by place: feed ENU positions in flight order; `add` says which cell's frames close.

    Frames accumulate in the cell the UAV is in. When it leaves the cell, the cell's pending frames close: into
    the cell's sub-map when it has one (a revisit: the caller refits it), else into a new sub-map once the cell
    has gathered at least `min_frames` (fewer stay pending for a later visit). `flush` closes whatever is
    pending, at the end of a flight or when its frames are needed at once. `mapped` holds the cells that
    already have a sub-map (from earlier flights of the map; cells closed here join it).
    """

    cell_m: float
    min_frames: int
    mapped: set[Cell] = field(default_factory=set)
    _pending: dict[Cell, list[int]] = field(default_factory=dict, init=False)
    _current: Cell | None = field(default=None, init=False)
    _count: int = field(default=0, init=False)

    def add(self, enu: np.ndarray) -> Closing | None:
        """Add one frame (index: the number of frames added before it); the closing its arrival causes, if any.
        The frame itself is never part of that closing: it has just entered its cell."""
        cell = cell_of(enu, self.cell_m)
        closing = None
        if self._current is not None and cell != self._current:
            closing = self._close(self._current, force=False)
        self._current = cell
        self._pending.setdefault(cell, []).append(self._count)
        self._count += 1
        return closing

    def pending(self, cell: Cell) -> list[int]:
        """Frames waiting in a cell (not yet in any sub-map)."""
        return list(self._pending.get(cell, []))

    def flush(self) -> list[Closing]:
        """Close every cell with pending frames, however few."""
        return [c for c in (self._close(cell, force=True) for cell in list(self._pending)) if c is not None]

    def _close(self, cell: Cell, force: bool) -> Closing | None:
        frames = self._pending.get(cell, [])
        revisit = cell in self.mapped
        if not frames or not (force or revisit or len(frames) >= self.min_frames):
            return None
        del self._pending[cell]
        self.mapped.add(cell)
        return Closing(cell, frames, revisit)

    @property
    def open_frames(self) -> int:
        """Frames pending in any cell."""
        return sum(len(f) for f in self._pending.values())


def spread_keyframes(track: np.ndarray, count: int) -> list[int]:
    """Keyframes of a cell, spread over its ground: the frame nearest the cell's frames' mean, then each time
    the frame farthest from those chosen (flight order says little in a cell flown over in several passes)."""
    track = np.asarray(track, float)[:, :2]
    if len(track) == 0:
        return []
    chosen = [int(np.argmin(np.linalg.norm(track - track.mean(0), axis=1)))]
    gap = np.linalg.norm(track - track[chosen[0]], axis=1)
    while len(chosen) < min(count, len(track)):
        chosen.append(int(np.argmax(gap)))
        gap = np.minimum(gap, np.linalg.norm(track - track[chosen[-1]], axis=1))
    return sorted(chosen)


def keyframe_indices(n_frames: int, count: int) -> list[int]:
    """Evenly spaced keyframes, always the first and the last: 3 gives first, middle, last."""
    if n_frames <= 0:
        return []
    if count == 1:
        return [n_frames // 2]
    return sorted({int(round(i)) for i in np.linspace(0, n_frames - 1, min(count, n_frames))})
