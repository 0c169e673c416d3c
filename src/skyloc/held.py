"""What a Localiser holds of its sub-maps' files: their models and keypoints, read when first needed.

A lazy `skyloc.localiser.Localiser` reads only the map's index on opening; a sub-map's model and keypoints are read
from its file when it is first a candidate (`Held`), and kept for the sub-maps used last. The verifier reads a
sub-map's keypoints frame by frame through `LazyKeypoints`, the estimate its model through `Models`.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Callable

import numpy as np

from skyloc import mapstore
from skyloc.errors import SkylocError
from skyloc.estimators import Model
from skyloc.registration import packing, register


class Held:
    """The models and keypoints of sub-maps read from their files, for the `capacity` used last (None: all)."""

    def __init__(self, map_dir: Path, estimator, models: bool, capacity: int | None) -> None:
        self.map_dir, self.estimator, self.models, self.capacity = map_dir, estimator, models, capacity
        self._by_file: OrderedDict[str, tuple[list[register.Keypoints] | None, Model | None]] = OrderedDict()

    def keep(self, record: mapstore.SubmapRecord, s: mapstore.Submap) -> None:
        keypoints = packing.unpack(s.refine)[0] if "offsets" in s.refine else None
        self._by_file[record.file] = (keypoints, self.estimator.load(s.model) if self.models else None)
        while self.capacity is not None and len(self._by_file) > self.capacity:
            self._by_file.popitem(last=False)

    def get(self, record: mapstore.SubmapRecord) -> tuple[list[register.Keypoints] | None, Model | None]:
        if record.file not in self._by_file:
            self.keep(record, mapstore.load_submap(self.map_dir, record))
        self._by_file.move_to_end(record.file)
        return self._by_file[record.file]

    def model(self, record: mapstore.SubmapRecord) -> Model:
        """The sub-map's model; where its file was replaced since (a cell refitted by a learner writing while the
        map is open, whose record has not been taken in yet), the model of the sub-map as the manifest now names it."""
        try:
            return self.get(record)[1]
        except SkylocError:
            newer = next((r for r in mapstore.read_manifest(self.map_dir).submaps if r.id == record.id), None)
            if newer is None or (self.map_dir / record.file).exists():
                raise
            return self.get(newer)[1]


class Models(dict):
    """Sub-map id → model: what was set here, else the sub-map's model as `load(id)` gives it (not stored here)."""

    def __init__(self, load: Callable[[int], Model]) -> None:
        super().__init__()
        self._load = load

    def __missing__(self, submap: int) -> Model:
        return self._load(submap)


class LazyKeypoints:
    """A sub-map's keypoints for the verifier, frame by frame, read from its file on first use. Where the file was
    replaced since (the cell refitted by a learner writing while the map is open), its frames have no keypoints
    (nothing registers to them) until the new record is taken in (`Localiser.add_submap`)."""

    def __init__(self, held: Held, record: mapstore.SubmapRecord, sizes: np.ndarray) -> None:
        self.held, self.record, self.sizes = held, record, sizes

    def __len__(self) -> int:
        return len(self.sizes)

    def __getitem__(self, i: int) -> register.Keypoints:
        try:
            keypoints = self.held.get(self.record)[0]
        except SkylocError:
            if (self.held.map_dir / self.record.file).exists():
                raise
            keypoints = None
        if keypoints is None:
            return register.Keypoints(np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8),
                                      (int(self.sizes[i][0]), int(self.sizes[i][1])))
        return keypoints[i]
