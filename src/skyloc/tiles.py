"""A map opened by area: only the sub-maps within a radius of the aircraft in memory, for priors of large areas.

A prior of 100 km² holds tens of thousands of views; what the search needs of them (`mapstore.open_index`) is
hundreds of MB, and the own-match calibration of the whole map is O(views²). With `search.radius_m` set, a
`Localiser` holds a window: the sub-maps whose centre lies within the radius of the window's centre. Their
arrays are read from MAP/index.npz memory-mapped (`IndexRows`: the index's arrays are stored uncompressed, so
only their rows' pages are read), and opening costs what the window holds, not what the map does. The window
follows the sequence filter's predicted position (re-centred once the prediction is more than half the radius
from its centre, so every sub-map within half the radius of it is held); where no position is known, or the
filter is lost, the keyframes of every sub-map are searched (`Tiles.best`, built on first use) and the window
becomes the sub-maps the whole map's verification would take its candidates from, so the frame is placed as on
the whole map. An old map without an index gains one at its first opening, as before.
"""

from __future__ import annotations

import contextlib
import struct
import zipfile
from pathlib import Path

import numpy as np

from skyloc import mapstore
from skyloc.search.keyframe import Recogniser

SMALL = 1 << 20  # bytes: an index array this small is read whole, a larger one memory-mapped


def stored_arrays(path: Path) -> dict[str, np.ndarray]:
    """The arrays of an uncompressed .npz (as np.savez writes) without reading them: large ones memory-mapped
    read-only (reading some rows reads only their pages), small ones read. Raises ValueError where a member is
    compressed or not a plain .npy. Unlike np.load, nothing checks the zip's CRCs here."""
    out = {}
    with zipfile.ZipFile(path) as z, open(path, "rb") as f:
        for info in z.infolist():
            if info.compress_type != zipfile.ZIP_STORED or not info.filename.endswith(".npy"):
                raise ValueError(f"{info.filename}: not a stored .npy member")
            f.seek(info.header_offset)
            local = f.read(30)
            if local[:4] != b"PK\x03\x04":
                raise ValueError(f"{info.filename}: bad local header")
            name_len, extra_len = struct.unpack("<HH", local[26:30])
            f.seek(info.header_offset + 30 + name_len + extra_len)
            version = np.lib.format.read_magic(f)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read(f)
            if dtype.hasobject:
                raise ValueError(f"{info.filename}: object array")
            nbytes = int(np.prod(shape)) * dtype.itemsize
            order = "F" if fortran else "C"
            if nbytes < SMALL:
                a = np.frombuffer(f.read(nbytes), dtype).reshape(shape, order=order)
            else:
                a = np.memmap(path, dtype, "r", f.tell(), shape, order)
            out[info.filename[:-len(".npy")]] = a
    return out


class IndexRows:
    """MAP/index.npz memory-mapped (`stored_arrays`): each sub-map's `light` arrays read when asked for, so what
    opening costs does not grow with the map's area (`skyloc.tiles`)."""

    def __init__(self, arrays: dict[str, np.ndarray]) -> None:
        self.arrays = arrays
        n = len(arrays["ids"])
        pairs = zip(arrays["ids"].tolist(), arrays["sha256"].tolist())
        self.at = {(int(i), str(h)): k for k, (i, h) in enumerate(pairs)}
        self.spans: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # key → (first row, rows) per sub-map
        for key in mapstore.INDEX_KEYS:
            if key in arrays:
                rows = arrays[f"{key}#rows"].astype(np.int64)
                ends = np.cumsum(np.maximum(rows, 0))
                if len(rows) != n or (n and ends[-1] != len(arrays[key])):
                    raise ValueError(f"{key}: row counts do not add up")
                self.spans[key] = (ends - np.maximum(rows, 0), rows)
        if any(k not in self.spans for k in mapstore.INDEXED):
            raise ValueError("index lacks a sub-map array")

    def find(self, record: mapstore.SubmapRecord) -> int | None:
        """Where the index holds this record's sub-map (same id and hash), else None."""
        return self.at.get((record.id, record.sha256))

    def rows(self, k: int, key: str) -> np.ndarray | None:
        """Sub-map k's rows of one array (read into memory), None where it has none."""
        first, rows = self.spans[key]
        return None if rows[k] < 0 else np.array(self.arrays[key][first[k]:first[k] + rows[k]])

    def submap(self, k: int) -> mapstore.Submap:
        """Sub-map k as `light` gives it."""
        main = [self.rows(k, key) for key in mapstore.INDEXED]
        refine = {key: a for key in mapstore.INDEXED_REFINE if f"refine.{key}" in self.spans
                  and (a := self.rows(k, f"refine.{key}")) is not None}
        return mapstore.Submap(int(self.arrays["ids"][k]), *main, {}, refine)


def index_rows(map_dir: Path) -> IndexRows | None:
    """MAP/index.npz as `IndexRows`; None where it is missing, of another version or malformed."""
    path = Path(map_dir) / mapstore.INDEX
    if not path.exists():
        return None
    try:
        arrays = stored_arrays(path)
        if int(arrays["version"]) != mapstore.INDEX_VERSION:
            return None
        return IndexRows(arrays)
    except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile, EOFError, struct.error):
        return None


class Tiles:
    """Every sub-map's bounds, and its `light` arrays on demand (from the memory-mapped index, or as given when
    taken in since opening); the global keyframe search."""

    def __init__(self, map_dir: Path, records: list[mapstore.SubmapRecord]) -> None:
        self.map_dir, self.records = Path(map_dir), list(records)
        index, given = index_rows(map_dir), {}
        if not self._whole(index):  # none yet, stale, or not memory-mappable (compressed): written again
            submaps = mapstore.open_index(map_dir, self.records)
            index = index_rows(map_dir)
            if not self._whole(index):
                with contextlib.suppress(OSError):
                    mapstore.write_index(map_dir, self.records, submaps)
                index = index_rows(map_dir)
            if not self._whole(index):
                index, given = None, {r.id: s for r, s in zip(self.records, submaps)}
        self.index = index
        # where the index could not be written (a read-only map): the sub-maps as read from their files
        self._given: dict[int, mapstore.Submap] = given
        self.boxes = np.array([self._box(r) for r in self.records]).reshape(-1, 4)
        self._keyframes: Recogniser | None = None

    def _whole(self, index: IndexRows | None) -> bool:
        return index is not None and all(index.find(r) is not None for r in self.records)

    def _box(self, record: mapstore.SubmapRecord) -> np.ndarray:
        """East/north bounds (min e, min n, max e, max n) of the sub-map's frames: a cell's square from the
        manifest; a sub-map along the track: its frames' (from the index)."""
        if record.cell is not None and record.cell_m:
            low = np.asarray(record.cell, float) * record.cell_m
            return np.concatenate([low, low + record.cell_m])
        track = self.submap(record).track[:, :2]
        return np.concatenate([track.min(0), track.max(0)])

    def _gaps(self, en: np.ndarray) -> np.ndarray:
        """Each sub-map's distance from `en` (0 inside its box)."""
        en = np.asarray(en, float)[:2]
        return np.linalg.norm(np.maximum(0.0, np.maximum(self.boxes[:, :2] - en, en - self.boxes[:, 2:])), axis=1)

    def submap(self, record: mapstore.SubmapRecord) -> mapstore.Submap:
        """The record's sub-map as `mapstore.light` gives it."""
        if record.id in self._given:
            return self._given[record.id]
        return self.index.submap(self.index.find(record))

    def _keyframe_features(self, record: mapstore.SubmapRecord) -> np.ndarray:
        """The record's keyframes' features: from the index, only their rows read."""
        if record.id in self._given:
            s = self._given[record.id]
            return s.features[s.keyframes]
        k = self.index.find(record)
        first = self.index.spans["features"][0][k]
        return np.array(self.index.arrays["features"][first + self.index.rows(k, "keyframes")])

    def within(self, en: np.ndarray, radius_m: float) -> list[mapstore.SubmapRecord]:
        """The records of the sub-maps whose frames' bounds come within `radius_m` of `en` (every sub-map with a
        frame that near, and some more); the nearest one where none does."""
        gap = self._gaps(en)
        inside = np.flatnonzero(gap <= radius_m)
        return [self.records[k] for k in (inside if len(inside) else [int(np.argmin(gap))])]

    def add(self, record: mapstore.SubmapRecord, s: mapstore.Submap) -> None:
        """A sub-map taken in since opening (live learning; a cell refitted replaces its record)."""
        held = next((k for k, r in enumerate(self.records) if r.id == record.id), None)
        if held is None:
            self.records.append(record)
            self.boxes = np.vstack([self.boxes, np.zeros(4)])
            held = len(self.records) - 1
        self.records[held] = record
        self._given[record.id] = s
        self.boxes[held] = self._box(record)
        self._keyframes = None

    def best(self, feature: np.ndarray, n: int) -> list[mapstore.SubmapRecord]:
        """The records of the `n` sub-maps most like the query by keyframe among every sub-map's (the whole map:
        its keyframes are read once, at the first search that needs them), best first."""
        if self._keyframes is None:
            self._keyframes = Recogniser("cnn")
            for r in self.records:
                features = self._keyframe_features(r)
                self._keyframes.add(r.id, features, features)
        at = {r.id: r for r in self.records}
        return [at[m.submap] for m in self._keyframes.top_submaps(None, feature, n)]
