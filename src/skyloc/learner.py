"""The online loop: frames in flight order → sub-maps closed → models trained and stored at once.

Nothing is retrained: each sub-map's models are fitted the moment it closes and never touched again, so
learning a second flight into the same map only appends. Whole-map baselines (estimator scope "map", e.g.
`single`) are the exception by definition: their one model is refitted on every frame of the map at the end
of each `learn`. Continual estimators (scope "continual": AR1* latent replay, PoseNet + EWC) update one model
at every sub-map close; its state is written atomically each time, and a snapshot goes into the sub-map's
file when the estimator localises with the model of the searched sub-map.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from tqdm import tqdm

from skyloc import mapstore, register
from skyloc.config import Config
from skyloc.describe import Describer, Description, make_describer
from skyloc.errors import SkylocError
from skyloc.estimators import make_estimator
from skyloc.flight import Anchor, Flight, Frame, path_length
from skyloc.submap import Segmenter, keyframe_indices

REFINE_REACH = 2  # each frame is registered with this many frames before it (and so as many after)


@dataclass
class LearnReport:
    map_dir: Path
    frames_used: int
    skipped: list[tuple[str, str]]
    new_submaps: list[mapstore.SubmapRecord]
    path_length_m: float
    describe_ms: float  # mean per frame
    train_ms: list[float] = field(default_factory=list)  # per new sub-map: close → models on disk
    global_train_ms: float | None = None  # whole-map estimators: the refit at the end of the flight
    too_close: int = 0  # frames not learnt: nearer the last learnt frame than submap.min_spacing_m


def check_compatible(manifest: mapstore.Manifest, config: Config, map_dir: Path) -> None:
    """A map's sub-maps must all share one descriptor and estimator: refuse to append with others.

    The runtime that runs the backbone does not change its features, so it may differ.
    """
    old = Config.from_dict(manifest.config, where=str(map_dir / mapstore.MANIFEST))
    for part in ("descriptor", "estimator"):
        was, now = dataclasses.asdict(getattr(old, part)), dataclasses.asdict(getattr(config, part))
        for settings in (was, now):
            settings.pop("runtime", None)
        if was != now:
            raise SkylocError(f"{map_dir}: map was learnt with {part} {was}, not {now}; learn into a new map instead")


class Learner:
    """Feed frames one at a time (`add`); call `finish` at the end of the flight to close the last sub-map."""

    def __init__(self, map_dir: Path, config: Config, describer: Describer, first: Frame, altitude_datum: str) -> None:
        self.map_dir = Path(map_dir)
        self.config = config
        self.describer = describer
        self.estimator = make_estimator(config.estimator)
        self.per_submap = self.estimator.scope == "submap"
        self.keep_keypoints = config.estimator.refine or self.estimator.inputs == "keypoints"
        self.global_train_ms: float | None = None
        if (self.map_dir / mapstore.MANIFEST).exists():
            self.manifest = mapstore.read_manifest(self.map_dir)
            check_compatible(self.manifest, config, self.map_dir)
            known = {self.manifest.altitude_datum, altitude_datum} - {"unknown"}
            if len(known) > 1:
                raise SkylocError(f"{map_dir}: map altitudes are {self.manifest.altitude_datum}, "
                                  f"the flight's are {altitude_datum}; they cannot be mixed")
            for part in ("submap", "search"):  # may change from one flight to the next
                self.manifest.config[part] = dataclasses.asdict(getattr(config, part))
        else:
            self.manifest = mapstore.Manifest(
                config=config.to_dict(), anchor=Anchor(first.lat, first.lon, first.alt), altitude_datum=altitude_datum,
                backbone={"name": describer.backbone.name, "dim": describer.backbone.dim})
        self.anchor = self.manifest.anchor
        self.segmenter = Segmenter(config.submap.length_m, config.submap.min_frames)
        self.next_id = max((s.id for s in self.manifest.submaps), default=-1) + 1
        self.new_submaps: list[mapstore.SubmapRecord] = []
        self.path_length_m = 0.0  # of the frames added so far, across sub-maps
        self._previous: np.ndarray | None = None  # the last added frame's position
        self.last_learnt: np.ndarray | None = None  # ENU of the last learnt frame (set by a caller that resumes)
        self.too_close = 0  # frames `wants` turned away (nearer the last learnt frame than submap.min_spacing_m)
        self._rotations = tuple(config.descriptor.learn_rotations)
        self._names: list[str] = []
        self._positions: list[np.ndarray] = []
        self._descriptions: list[list[Description]] = []  # per frame, one per rotation
        self._keypoints: list[register.Keypoints] = []  # per frame, when refining
        self._offsets: dict[tuple[int, int], complex] = {}  # (i, j): frame j's centre in frame i, in pixels
        self._state: dict[str, np.ndarray] | None = None  # a continual estimator's state, as last saved
        if self.estimator.scope == "continual" and self.manifest.global_model is not None:
            self._state = mapstore.load_global_model(self.map_dir, self.manifest)
        self._relations: dict[tuple[int, int], complex] = {}  # (i, j): m with factor_i = factor_j · m
        self._registrar = register.make_registrar(config.estimator, clahe=self.estimator.inputs != "keypoints")

    def wants(self, frame: Frame) -> bool:
        """Whether `frame` is to be learnt: at least `submap.min_spacing_m` from the last learnt frame (asked
        before the image is even read; a frame turned away is counted in `too_close`)."""
        spacing = self.config.submap.min_spacing_m
        if self.last_learnt is None or spacing <= 0:
            return True
        if np.linalg.norm(self.anchor.to_enu(frame.lat, frame.lon, frame.alt) - self.last_learnt) >= spacing:
            return True
        self.too_close += 1
        return False

    def add(self, frame: Frame, image: np.ndarray) -> mapstore.SubmapRecord | None:
        """Describe one frame and add it to the open sub-map; return the sub-map it closed, if any."""
        descriptions = self.describer.describe_turned(image, self._rotations)
        enu = self.anchor.to_enu(frame.lat, frame.lon, frame.alt)
        if self._previous is not None:
            self.path_length_m += float(np.linalg.norm(enu - self._previous))
        self._previous = self.last_learnt = enu
        self._names.append(frame.path.name)
        self._positions.append(enu)
        self._descriptions.append(descriptions)
        if self.keep_keypoints:  # register with the last frames now, so closing the sub-map stays quick
            new = self._registrar.detect(image)
            j = len(self._keypoints)
            for i in range(max(0, j - REFINE_REACH), j if self.config.estimator.refine else 0):
                pair = register.pair_relation(new, self._keypoints[i], self._registrar)
                if pair is not None:
                    self._offsets[i, j], self._offsets[j, i], self._relations[j, i] = pair
            self._keypoints.append(new)
        return self._close() if self.segmenter.add(enu) else None

    def _close(self) -> mapstore.SubmapRecord:
        t0 = time.perf_counter()
        track = np.array(self._positions)
        n, turns = len(track), len(self._rotations)
        samples = [frame[r] for r in range(turns) for frame in self._descriptions]  # rotation-major
        features = np.array([d.feature for d in samples], np.float32)
        positions = np.tile(track, (turns, 1))
        keyframes = np.array([r * n + k for r in range(turns)
                              for k in keyframe_indices(n, self.config.submap.keyframes)])
        thumbnails = np.array([d.thumbnail for d in samples]) if self.estimator.inputs == "thumbnails" else None
        inputs = features if thumbnails is None else thumbnails
        model = self.estimator.fit(inputs, positions).to_arrays() if self.per_submap else {}
        replaced = None
        if self.estimator.scope == "continual":  # state file first, under a new name; the manifest names it below
            self._state = self.estimator.update(self._state, inputs, positions)
            model = self.estimator.snapshot(self._state)
            replaced = mapstore.stage_global_model(self.map_dir, self.manifest, self.estimator.kind, self._state,
                                                   f"continual-{self.next_id:06d}.npz")
        refine = {}
        if self._keypoints:
            refine = register.pack(self._keypoints, register.factors_from_pairs(track, self._offsets, self._relations))
        submap = mapstore.Submap(self.next_id, features, positions, np.repeat(np.array(self._rotations), n), keyframes,
                                 np.array([samples[k].histogram for k in keyframes], np.float32), model, refine,
                                 thumbnails if self.estimator.scope == "map" else None)
        record = mapstore.save_submap(self.map_dir, self.manifest, submap, self._names, path_length(track),
                                      train_ms=(time.perf_counter() - t0) * 1e3)
        if replaced is not None:
            (self.map_dir / replaced).unlink(missing_ok=True)
        self.new_submaps.append(record)
        self.next_id += 1
        self._names, self._positions, self._descriptions, self._keypoints, self._offsets = [], [], [], [], {}
        self._relations = {}
        return record

    def close(self) -> mapstore.SubmapRecord | None:
        """Close the open sub-map now, if it holds frames (live: GPS is lost and its frames are needed at once)."""
        if not self._names:
            return None
        self.segmenter = Segmenter(self.config.submap.length_m, self.config.submap.min_frames)
        return self._close()

    def finish(self, flight_entry: dict | None = None) -> None:
        """Close the open sub-map (whatever its length: its frames would be lost otherwise) and record the flight."""
        if self._names:
            self._close()
        self.manifest.flights.append(flight_entry or {"path_length_m": round(self.path_length_m, 3),
                                                      "submaps": [r.id for r in self.new_submaps]})
        if self.estimator.scope == "map":
            submaps = [mapstore.load_submap(self.map_dir, r) for r in self.manifest.submaps]
            t0 = time.perf_counter()
            if self.estimator.inputs == "thumbnails":
                features = np.concatenate([self._thumbnails(s) for s in submaps])
            else:
                features = np.concatenate([s.features for s in submaps])
            positions = np.concatenate([s.positions for s in submaps])
            if self.estimator.inputs == "keypoints":  # one entry per frame, kept in the sub-maps' refine arrays
                features = [k for s in submaps for k in register.unpack(s.refine)[0]]
                positions = np.concatenate([s.track for s in submaps])
            model = self.estimator.fit(features, positions)
            self.global_train_ms = (time.perf_counter() - t0) * 1e3
            mapstore.save_global_model(self.map_dir, self.manifest, self.estimator.kind, model.to_arrays())
        else:
            mapstore.write_manifest(self.map_dir, self.manifest)

    def _thumbnails(self, submap: mapstore.Submap) -> np.ndarray:
        if submap.thumbnails is None:
            raise SkylocError(f"{self.map_dir}: sub-map {submap.id} was learnt without thumbnails; "
                              f"learn into a new map for estimator {self.estimator.kind}")
        return submap.thumbnails


def learn(flight: Flight, map_dir: Path, config: Config, describer: Describer | None = None,
          progress: bool = True) -> LearnReport:
    """Learn a flight into a map (created, or appended to), frame by frame in flight order."""
    if not flight.frames:
        raise SkylocError(f"{flight.source}: flight has no frames")
    describer = describer or make_describer(config.descriptor)
    keypoints = config.estimator.refine or make_estimator(config.estimator).inputs == "keypoints"
    longer_side = config.estimator.refine_image_px if keypoints else 0
    skipped = list(flight.skipped)
    describe_ms: list[float] = []
    with mapstore.locked(map_dir):
        learner = Learner(map_dir, config, describer, flight.frames[0], flight.altitude_datum)
        for frame in tqdm(flight.frames, desc="learn", unit="frame", disable=not progress):
            if not learner.wants(frame):
                continue
            t0 = time.perf_counter()
            try:
                image = describer.load(frame.path, longer_side)
            except SkylocError as exc:  # one bad frame in a long flight: skip it, count it, say so at the end
                skipped.append((frame.path.name, str(exc)))
                continue
            learner.add(frame, image)
            describe_ms.append((time.perf_counter() - t0) * 1e3)
        if not describe_ms:
            raise SkylocError(f"{flight.source}: no frame of the flight could be read")
        length = learner.path_length_m
        learner.finish({"source": str(flight.source), "frames": len(describe_ms), "skipped": len(skipped),
                        "too_close": learner.too_close,
                        "altitude_datum": flight.altitude_datum, "path_length_m": round(length, 3),
                        "submaps": [r.id for r in learner.new_submaps],
                        "submap_config": dataclasses.asdict(config.submap),
                        "learnt_at": datetime.now(timezone.utc).isoformat(timespec="seconds")})
    return LearnReport(Path(map_dir), len(describe_ms), skipped, learner.new_submaps, length,
                       float(np.mean(describe_ms)), [r.train_ms for r in learner.new_submaps], learner.global_train_ms,
                       learner.too_close)
