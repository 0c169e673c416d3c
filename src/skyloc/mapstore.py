"""The learnt map on disk: a directory with a versioned JSON manifest and one .npz of plain arrays per sub-map.

    MAP/manifest.json        format, version, skyloc's version, config, ENU anchor, backbone, flights, sub-maps
                             (file + sha256)
    MAP/submaps/000000.npz   samples (features, positions, rotations), keyframes, keyframe histograms,
                             model arrays ("model.*"), keypoints when refining ("refine.*")
    MAP/submaps/000003-2.npz a cell's sub-map as refitted for the 2nd time (`[submap] kind = "cells"`)
    MAP/global.npz           the whole-flight model of the `single` baseline, when there is one
    MAP/index.npz            what opening the map needs of every sub-map, in one file (a cache, see below)

Every file is written to a temporary name, fsynced and renamed, and the manifest is rewritten only after the
files it names are complete: killing the process at any moment leaves a map that opens with every sub-map
that was closed before the kill. A refitted sub-map (a cell revisited) is written under a new name, then the
manifest names it, then the old file goes: a kill leaves the old sub-map or the new one, whole (at worst an
unnamed new file that the next refit overwrites). Nothing is pickled; arrays load with allow_pickle=False.

A map this skyloc cannot read as it was written is refused on reading its manifest (`skyloc.mapversion`).

Opening a map reads MAP/index.npz (`open_index`): every sub-map's features, positions, rotations, keyframes,
keyframe histograms and camera poses, concatenated into a few arrays, each sub-map's under its id and the sha256
the manifest gives its file. Models and keypoints stay in the sub-map files, read when a sub-map is a candidate
(`skyloc.localiser`). The index is derived data, never named by the manifest: a sub-map it lacks (or holds
under another hash: refitted since) is read from its file and the index rewritten (atomically, best effort),
so an old map opens as before and a kill at any moment leaves an index that is whole or ignored (zip CRCs).
The index's arrays are stored uncompressed, so `IndexRows` can memory-map them and read only the rows of the
sub-maps asked for (a map opened by area, `skyloc.tiles.IndexRows`).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import io
import json
import os
import tempfile
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from skyloc import __version__, mapversion
from skyloc.errors import MapError, SkylocError
from skyloc.flight import Anchor, check_position

FORMAT = "skyloc-map"
VERSION = 2  # 2: sub-map records say their cell and revision (spatial sub-maps); version 1 maps read as track
READS = (1, 2)
# Settings whose default changed after maps were learnt without them: a map that stores none keeps the value it
# was learnt with (its training keypoints' convention, and sigma_m's constants sized on it), not today's default
LEARNT_WITHOUT = {"estimator": {"refine_orb_centres": False},
                  "confidence": {"formal_k": 1.5, "misfit_k": 1.0, "georef_k": 6.0, "lever_px": 0.0}}
MANIFEST = "manifest.json"
INDEX = "index.npz"
INDEX_VERSION = 1
INDEXED = ("features", "positions", "rotations", "keyframes", "keyframe_histograms")  # Submap fields
# ... and refine arrays: image sizes, pixel → ground factors, camera poses (not keypoints or pairs)
INDEXED_REFINE = ("size", "factors", "pose_angles", "pose_centres", "pose_focal", "pose_ground_z", "pose_tilt_rms",
                  "pose_fixed")
INDEX_KEYS = INDEXED + tuple(f"refine.{k}" for k in INDEXED_REFINE)  # the index's arrays, by these names


@dataclass
class SubmapRecord:
    """What the manifest says of one closed sub-map."""

    id: int
    file: str
    sha256: str
    n_frames: int
    keyframes: list[int]  # frame indices
    frames: list[str]
    path_length_m: float
    train_ms: float
    cell: list[int] | None = None  # the grid cell (east, north index) of a cell sub-map, None along the track
    cell_m: float | None = None  # the side of that cell's grid
    revision: int = 0  # times the sub-map was refitted (a cell revisited)


@dataclass
class Manifest:
    config: dict[str, Any]
    anchor: Anchor
    altitude_datum: str
    backbone: dict[str, Any]
    submaps: list[SubmapRecord] = field(default_factory=list)
    flights: list[dict[str, Any]] = field(default_factory=list)
    global_model: dict[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": VERSION, "skyloc_version": __version__, "config": self.config,
                "anchor": asdict(self.anchor), "altitude_datum": self.altitude_datum, "backbone": self.backbone,
                "flights": self.flights, "submaps": [asdict(s) for s in self.submaps], "global_model": self.global_model}


# The turns of a frame that a model fitted across a sub-map's samples learns (every estimator but the nearest
# frame; the ranges search's per-dimension boxes): the frame as seen and turned 180°, as a flight home over the
# outbound track sees it. Not the quarter turns, learnt for the nearest-keyframe searches (a query under any
# heading finds its sub-map): four copies of a frame under one label cost the whole-map networks accuracy, and
# widen every box of the ranges search until the boxes hold every query (docs/robustness.md, "Which samples").
FITTED_TURNS = (0, 180)


def fitted(rotations: np.ndarray) -> np.ndarray:
    """Which samples a fitted model learns, from the rotation each was learnt turned by: those at FITTED_TURNS."""
    return np.isin(np.asarray(rotations), FITTED_TURNS)


@dataclass
class Submap:
    """One sub-map's arrays, as loaded from its file.

    A sample is a frame as learnt at one rotation: samples are rotation-major (every frame at 0°, then every
    frame at the next angle …), so `positions[rotations == 0]` is the track in flight order. The nearest-keyframe
    searches and the verifier use every sample; what fits a model across them learns those at `FITTED_TURNS`.
    """

    id: int
    features: np.ndarray  # (m, D) backbone features of every sample
    positions: np.ndarray  # (m, 3) ENU metres of each sample's frame
    rotations: np.ndarray  # (m,) degrees the sample's frame was turned by
    keyframes: np.ndarray  # (k,) sample indices of the keyframes (at every rotation)
    keyframe_histograms: np.ndarray  # (k, H)
    model: dict[str, np.ndarray]  # the estimator's arrays, empty for estimators without per-sub-map models
    refine: dict[str, np.ndarray] = field(default_factory=dict)  # keypoints for registration (registration.register)
    thumbnails: np.ndarray | None = None  # (m, S, S, 3) uint8 per sample, kept for whole-map networks on pixels
    histograms: np.ndarray | None = None  # (m, H) per sample, kept in cells to pick keyframes again on a refit

    @property
    def track(self) -> np.ndarray:
        """Positions of the frames in flight order, (n, 3)."""
        return self.positions[self.rotations == 0]


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, data: bytes) -> None:
    """Write bytes so that `path` holds either its old content or all of `data`, never a part."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def read_npz(path: Path, sha256: str | None = None) -> dict[str, np.ndarray]:
    """Load plain arrays, checking the file's hash against the manifest's when given."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise MapError(f"{path}: cannot read map file ({exc.strerror})") from None
    if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256:
        raise MapError(f"{path}: map file does not match its manifest hash (corrupted or replaced)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files}
    except (ValueError, OSError) as exc:
        raise MapError(f"{path}: not a valid map array file ({exc})") from None


def write_manifest(map_dir: Path, manifest: Manifest) -> None:
    atomic_write(map_dir / MANIFEST, json.dumps(manifest.to_json(), indent=1).encode())


def read_manifest(map_dir: Path) -> Manifest:
    path = Path(map_dir) / MANIFEST
    if not path.exists():
        raise SkylocError(f"{map_dir}: not a skyloc map (no {MANIFEST}); create one with `skyloc learn FLIGHT --map {map_dir}`")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SkylocError(f"{path}: manifest is not valid JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise SkylocError(f"{path}: not a skyloc map manifest")
    mapversion.check_readable(path, data, READS)
    try:
        for part, values in LEARNT_WITHOUT.items():
            for key, value in values.items():
                data["config"].setdefault(part, {}).setdefault(key, value)
        manifest = Manifest(config=data["config"], anchor=Anchor(**data["anchor"]), altitude_datum=data["altitude_datum"],
                            backbone=data["backbone"], submaps=[SubmapRecord(**s) for s in data["submaps"]],
                            flights=data["flights"], global_model=data["global_model"])
    except (KeyError, TypeError, AttributeError) as exc:
        raise SkylocError(f"{path}: manifest is missing or has malformed fields ({exc})") from None
    anchor = (manifest.anchor.lat, manifest.anchor.lon, manifest.anchor.alt)
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in anchor):
        raise SkylocError(f"{path}: anchor must hold numbers lat, lon, alt (got {data['anchor']})")
    check_position(*anchor, f"{path}: anchor")
    return manifest


def _submap_bytes(submap: Submap) -> bytes:
    arrays = {"features": submap.features.astype(np.float32), "positions": submap.positions,
              "rotations": submap.rotations, "keyframes": submap.keyframes,
              "keyframe_histograms": submap.keyframe_histograms.astype(np.float32)}
    arrays.update({f"model.{k}": v for k, v in submap.model.items()})
    arrays.update({f"refine.{k}": v for k, v in submap.refine.items()})
    if submap.thumbnails is not None:
        arrays["thumbnails"] = submap.thumbnails
    if submap.histograms is not None:
        arrays["histograms"] = submap.histograms.astype(np.float32)
    return npz_bytes(arrays)


def _record(submap: Submap, name: str, data: bytes, frames: list[str], path_length_m: float, train_ms: float,
            cell: list[int] | None, cell_m: float | None, revision: int) -> SubmapRecord:
    """What the manifest says of a sub-map file just written."""
    return SubmapRecord(id=submap.id, file=name, sha256=hashlib.sha256(data).hexdigest(), n_frames=len(frames),
                        keyframes=[int(k) for k in submap.keyframes if submap.rotations[k] == 0], frames=frames,
                        path_length_m=round(path_length_m, 3), train_ms=round(train_ms, 3), cell=cell, cell_m=cell_m,
                        revision=revision)


def save_submap(map_dir: Path, manifest: Manifest, submap: Submap, frames: list[str],
                path_length_m: float, train_ms: float, cell: tuple[int, int] | None = None,
                cell_m: float | None = None) -> SubmapRecord:
    """Write a closed sub-map's file, then the manifest that names it."""
    data = _submap_bytes(submap)
    name = f"submaps/{submap.id:06d}.npz"
    atomic_write(map_dir / name, data)
    record = _record(submap, name, data, frames, path_length_m, train_ms,
                     None if cell is None else [int(c) for c in cell], cell_m, 0)
    manifest.submaps.append(record)
    write_manifest(map_dir, manifest)
    return record


def replace_submap(map_dir: Path, manifest: Manifest, submap: Submap, frames: list[str],
                   path_length_m: float, train_ms: float) -> SubmapRecord:
    """Write a refitted sub-map (same id) under a new file name, then the manifest naming it in place of the old
    file, then delete the old file: a kill at any moment leaves the old sub-map or the new one, never a part."""
    index, old = next((i, r) for i, r in enumerate(manifest.submaps) if r.id == submap.id)
    data = _submap_bytes(submap)
    name = f"submaps/{submap.id:06d}-{old.revision + 1}.npz"
    atomic_write(map_dir / name, data)
    record = _record(submap, name, data, frames, path_length_m, train_ms, old.cell, old.cell_m, old.revision + 1)
    manifest.submaps[index] = record
    write_manifest(map_dir, manifest)
    (map_dir / old.file).unlink(missing_ok=True)
    return record


def load_submap(map_dir: Path, record: SubmapRecord) -> Submap:
    a = read_npz(Path(map_dir) / record.file, record.sha256)
    try:
        model = {k[len("model."):]: v for k, v in a.items() if k.startswith("model.")}
        refine = {k[len("refine."):]: v for k, v in a.items() if k.startswith("refine.")}
        return Submap(record.id, a["features"], a["positions"], a["rotations"], a["keyframes"],
                      a["keyframe_histograms"], model, refine, a.get("thumbnails"), a.get("histograms"))
    except KeyError as exc:
        raise MapError(f"{Path(map_dir) / record.file}: map file lacks array {exc}") from None


def light(submap: Submap) -> Submap:
    """What opening a map needs of a sub-map (the index's part): no model, keypoints, thumbnails or histograms."""
    return Submap(submap.id, submap.features, submap.positions, submap.rotations, submap.keyframes,
                  submap.keyframe_histograms, {}, {k: submap.refine[k] for k in INDEXED_REFINE if k in submap.refine})


def open_index(map_dir: Path, records: list[SubmapRecord]) -> list[Submap]:
    """The records' sub-maps as `light` gives them: from MAP/index.npz where it holds them (same id and hash),
    else from their files, and then the index rewritten for these records (best effort: a read-only map is read
    from its files again at the next opening)."""
    stored = _read_index(Path(map_dir) / INDEX)
    submaps = [stored.get((r.id, r.sha256)) for r in records]
    missing = [i for i, s in enumerate(submaps) if s is None]
    for i in missing:
        submaps[i] = light(load_submap(map_dir, records[i]))
    if missing:
        with contextlib.suppress(OSError):
            write_index(map_dir, records, submaps)
    return submaps


def write_index(map_dir: Path, records: list[SubmapRecord], submaps: list[Submap]) -> None:
    """MAP/index.npz for these records' `light` sub-maps: per array, the sub-maps' rows concatenated and each
    sub-map's row count (-1: it has none). Not written where an array's type or shape differs between sub-maps
    (such a map is read from its files)."""
    arrays = {"version": np.array(INDEX_VERSION), "ids": np.array([r.id for r in records], np.int64),
              "sha256": np.array([r.sha256 for r in records])}
    for key in INDEX_KEYS:
        parts = [_indexed(s, key) for s in submaps]
        present = [a for a in parts if a is not None]
        if not present:
            continue
        if any(a.ndim == 0 or a.dtype != present[0].dtype or a.shape[1:] != present[0].shape[1:] for a in present):
            return
        arrays[key] = np.concatenate(present)
        arrays[f"{key}#rows"] = np.array([-1 if a is None else len(a) for a in parts], np.int64)
    atomic_write(Path(map_dir) / INDEX, npz_bytes(arrays))


def _indexed(s: Submap, key: str) -> np.ndarray | None:
    return s.refine.get(key[len("refine."):]) if key.startswith("refine.") else getattr(s, key)


def _read_index(path: Path) -> dict[tuple[int, str], Submap]:
    """(id, sha256) → light sub-map, from MAP/index.npz; empty when it is missing, corrupt or of another version."""
    if not path.exists():
        return {}
    try:
        with np.load(path, allow_pickle=False) as npz:
            a = {k: npz[k] for k in npz.files}
        if int(a["version"]) != INDEX_VERSION:
            return {}
        n = len(a["ids"])
        fields: dict[str, list[np.ndarray | None]] = {}
        for key in INDEX_KEYS:
            if key not in a:
                fields[key] = [None] * n
                continue
            rows = a[f"{key}#rows"]
            ends = np.cumsum(np.maximum(rows, 0))
            if len(rows) != n or (n and ends[-1] != len(a[key])):
                return {}
            fields[key] = [None if r < 0 else a[key][e - r:e] for r, e in zip(rows.tolist(), ends.tolist())]
        index = {}
        for i, (submap, sha) in enumerate(zip(a["ids"].tolist(), a["sha256"].tolist())):
            main = [fields[k][i] for k in INDEXED]
            if any(m is None for m in main):
                return {}
            refine = {k: fields[f"refine.{k}"][i] for k in INDEXED_REFINE if fields[f"refine.{k}"][i] is not None}
            index[submap, sha] = Submap(submap, *main, {}, refine)
        return index
    except (OSError, ValueError, KeyError, TypeError, IndexError, zipfile.BadZipFile, EOFError):
        return {}


def save_global_model(map_dir: Path, manifest: Manifest, kind: str, arrays: dict[str, np.ndarray]) -> None:
    data = npz_bytes(arrays)
    atomic_write(map_dir / "global.npz", data)
    manifest.global_model = {"kind": kind, "file": "global.npz", "sha256": hashlib.sha256(data).hexdigest()}
    write_manifest(map_dir, manifest)


def stage_global_model(map_dir: Path, manifest: Manifest, kind: str, arrays: dict[str, np.ndarray],
                       file: str) -> str | None:
    """Write a new whole-map model file under a new name and name it in the manifest, which the caller writes
    next (a continual model after a sub-map: the old manifest still names the old file, whole, until then).
    Returns the file it replaces, to delete once the manifest is written."""
    data = npz_bytes(arrays)
    atomic_write(map_dir / file, data)
    old = manifest.global_model["file"] if manifest.global_model else None
    manifest.global_model = {"kind": kind, "file": file, "sha256": hashlib.sha256(data).hexdigest()}
    return old if old != file else None


def load_global_model(map_dir: Path, manifest: Manifest) -> dict[str, np.ndarray]:
    if manifest.global_model is None:
        raise SkylocError(f"{map_dir}: map has no whole-flight model (learn it with --estimator single)")
    return read_npz(Path(map_dir) / manifest.global_model["file"], manifest.global_model["sha256"])


def map_bytes(map_dir: Path) -> int:
    """Bytes of every file in the map."""
    return sum(p.stat().st_size for p in Path(map_dir).rglob("*") if p.is_file())


@contextlib.contextmanager
def locked(map_dir: Path) -> Iterator[None]:
    """Hold an exclusive lock on the map so that two `learn` runs never interleave their writes."""
    Path(map_dir).mkdir(parents=True, exist_ok=True)
    with open(Path(map_dir) / ".lock", "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SkylocError(f"{map_dir}: map is being written by another skyloc process") from None
        yield
