"""The online loop: frames in flight order → sub-maps closed → models trained and stored at once.

Along the track (the papers' way, `[submap] kind = "track"`) nothing is retrained: each sub-map's models are
fitted the moment it closes and never touched again, so learning a second flight into the same map only
appends. In cells (`kind = "cells"`, `skyloc.submap.CellSegmenter`) a sub-map is a square of the ground, and a
revisit (later in the flight, or a later flight) joins its cell: that one sub-map is refitted on its old and new
frames and written again under the same id. Cells trade "nothing retrained" for sub-maps that do not overlap;
only the revisited cell is ever refitted. Whole-map baselines (estimator scope "map", e.g. `single`) are
refitted by definition: their one model on every frame of the map at the end of each `learn`. Continual
estimators (scope "continual": AR1* latent replay, PoseNet + EWC) update one model at every sub-map close (in
cells, on the revisit's new frames); its state is written atomically each time, and a snapshot goes into the
sub-map's file when the estimator localises with the model of the searched sub-map.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from tqdm import tqdm

from skyloc import mapstore
from skyloc.config import Config
from skyloc.describe import Describer, make_describer
from skyloc.errors import SkylocError
from skyloc.estimators import learnt_rows, make_estimator
from skyloc.flight import Anchor, Flight, Frame, flight_enu, path_length
from skyloc.learnt import Group, LearntFrame, cell_keyframes, read_cell
from skyloc.registration import camera, factorfit, intrinsics, offset, packing, posefit, register, tagcheck
from skyloc.submap import Cell, CellSegmenter, Segmenter, cell_of, keyframe_indices

# Each frame is registered with this many frames before it in its sub-map (and so as many after); in a cell,
# whose frames come from passes over the same ground, with the 2 × REFINE_REACH nearest frames of the cell.
REFINE_REACH = 2


@dataclass
class LearnReport:
    map_dir: Path
    frames_used: int
    skipped: list[tuple[str, str]]
    new_submaps: list[mapstore.SubmapRecord]  # sub-maps created (as first written)
    path_length_m: float
    describe_ms: float  # mean per frame
    train_ms: list[float] = field(default_factory=list)  # per new sub-map: close → models on disk
    global_train_ms: float | None = None  # whole-map estimators: the refit at the end of the flight
    refits: int = 0  # cells: times a cell's sub-map was refitted on a revisit
    too_close: int = 0  # frames not learnt: nearer the last learnt frame than submap.min_spacing_m
    tag_offset: offset.TagOffset | None = None  # the GPS tags' offset from the images, where the map measures it


def check_compatible(manifest: mapstore.Manifest, config: Config, map_dir: Path) -> None:
    """A map's sub-maps must all share one descriptor and estimator: refuse to append with others.

    The runtime that runs the backbone does not change its features, and the rule for a registered frame's
    height (`estimator.height`) is applied when localising, so they may differ.
    """
    old = Config.from_dict(manifest.config, where=str(map_dir / mapstore.MANIFEST))
    for part in ("descriptor", "estimator"):
        was, now = dataclasses.asdict(getattr(old, part)), dataclasses.asdict(getattr(config, part))
        for settings in (was, now):
            settings.pop("runtime", None)
            settings.pop("height", None)
        if was != now:
            differ = ", ".join(f"{part}.{k} = {was[k]!r}, not {now.get(k)!r}" for k in was if was[k] != now.get(k))
            raise SkylocError(f"{map_dir}: map was learnt with {differ}; learn into a new map instead (or leave out "
                              "what changed: without --config a map keeps its own settings)")


class Learner:
    """Feed frames one at a time (`add`); call `finish` at the end of the flight to close what is still open."""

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
        s = config.submap
        self.cells = s.kind == "cells"
        # cells of this grid that already have a sub-map (earlier flights); a grid of another side is not joined
        self._cell_records = {tuple(r.cell): r.id for r in self.manifest.submaps
                              if r.cell is not None and r.cell_m == s.cell_m}
        self.segmenter = Segmenter(s.length_m, s.min_frames)
        self.cell_segmenter = CellSegmenter(s.cell_m, s.min_frames, set(self._cell_records))
        self.next_id = max((r.id for r in self.manifest.submaps), default=-1) + 1
        self.new_submaps: list[mapstore.SubmapRecord] = []
        self.written: list[mapstore.SubmapRecord] = []  # every sub-map write, new or refitted, in order
        self.refits = 0
        self.path_length_m = 0.0  # of the frames added so far, across sub-maps
        self._previous: np.ndarray | None = None  # the last added frame's position
        self.last_learnt: np.ndarray | None = None  # ENU of the last learnt frame (set by a caller that resumes)
        self.too_close = 0  # frames `wants` turned away (nearer the last learnt frame than submap.min_spacing_m)
        self._rotations = tuple(config.descriptor.learn_rotations)
        self._open = Group()  # along the track
        self._groups: dict[Cell, Group] = {}  # in cells: the cells with frames not yet written
        self._state: dict[str, np.ndarray] | None = None  # a continual estimator's state, as last saved
        if self.estimator.scope == "continual" and self.manifest.global_model is not None:
            self._state = mapstore.load_global_model(self.map_dir, self.manifest)
        self._camera = config.estimator.refine and config.estimator.placement == "camera"
        self._posing = posefit.SessionPoses(config.estimator.check_fit, config.estimator.prior_straight_deg,
                                            anchor_cap=config.estimator.pose_anchor_frames)
        self._registrar = register.make_registrar(config.estimator, clahe=self.estimator.inputs != "keypoints")
        # along the track, each closing sub-map's tags checked against the earlier passes (`registration.tagcheck`)
        self._tags = tagcheck.TagCheck(self._registrar) \
            if config.estimator.tag_check and config.estimator.refine and not self.cells else None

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
        """Describe one frame and add it to its sub-map; return the sub-map its arrival closed, if any (along the
        track the frame itself closes the open sub-map; in cells, entering a cell closes the one just left)."""
        enu = self.anchor.to_enu(frame.lat, frame.lon, frame.alt)
        if self._previous is not None:
            self.path_length_m += float(np.linalg.norm(enu - self._previous))
        self._previous = self.last_learnt = enu
        keypoints = self._registrar.detect(image) if self.keep_keypoints else None
        focal = intrinsics.focal_for(frame.path, frame.fov_deg, self.config.estimator.camera_fov_deg) \
            if self._camera else float("nan")
        learnt = LearntFrame(frame.path.name, enu, self.describer.describe_turned(image, self._rotations), keypoints,
                             focal)
        if not self.cells:
            self._join(self._open, learnt, list(range(max(0, len(self._open.frames) - REFINE_REACH),
                                                      len(self._open.frames))))
            return self._write(self._open) if self.segmenter.add(enu) else None
        closing = self.cell_segmenter.add(enu)
        record = self._write(self._groups.pop(closing.cell), closing.cell) if closing else None
        group = self._cell_group(cell_of(enu, self.config.submap.cell_m))
        if group.frames:  # register with the cell's nearest frames, so that closing it stays quick
            gap = np.linalg.norm(np.array([f.enu[:2] for f in group.frames]) - enu[:2], axis=1)
            self._join(group, learnt, sorted(np.argsort(gap, kind="stable")[:2 * REFINE_REACH].tolist()))
        else:
            self._join(group, learnt, [])
        return record

    def _join(self, group: Group, learnt: LearntFrame, partners: list[int]) -> None:
        """Append a frame to a group, registered with the group's frames `partners` when refining."""
        j = len(group.frames)
        if learnt.keypoints is not None and self.config.estimator.refine:
            for i in partners:
                r = self._registrar.register(learnt.keypoints, group.frames[i].keypoints)
                if r is not None:
                    group.offsets[i, j], group.offsets[j, i], group.relations[j, i] = register.relation(
                        r, learnt.keypoints, group.frames[i].keypoints)
                    group.pairs[j, i] = (r.query_xy, r.train_xy)
        group.frames.append(learnt)

    def add_posed(self, cell: Cell, frames: list[LearntFrame], ground_z: float) -> mapstore.SubmapRecord:
        """Frames with exact poses (`LearntFrame.angles`: a prior map's rendered views) join their cell's sub-map
        at once: written new, or the cell's sub-map refitted with them (a second raster, or a cell flown before).
        Not registered with each other: their poses are known, so nothing is fitted for them."""
        if not self.cells:
            raise SkylocError(f"{self.map_dir}: posed frames (a prior map) need sub-maps by place ([submap] kind = "
                              f"\"cells\"), not {self.config.submap.kind!r}")
        group = self._cell_group(cell)  # a learner given posed frames is given no flown ones: nothing is pending
        for frame in frames:
            self._join(group, frame, [])
        if group.ground_z is None:
            group.ground_z = ground_z
        del self._groups[cell]
        return self._write(group, cell)

    def _cell_group(self, cell: Cell) -> Group:
        """The cell's group: pending frames, or on entering a cell that has a sub-map, its frames read back."""
        if cell not in self._groups:
            self._groups[cell] = Group()
            if cell in self._cell_records:
                record = next(r for r in self.manifest.submaps if r.id == self._cell_records[cell])
                self._groups[cell] = read_cell(self.map_dir, record, len(self._rotations))
        return self._groups[cell]

    def _write(self, group: Group, cell: Cell | None = None) -> mapstore.SubmapRecord:
        """Fit a group's models and write its sub-map: a new one, or its cell's, refitted (same id, new file)."""
        t0 = time.perf_counter()
        track = np.array([f.enu for f in group.frames])
        n, turns = len(track), len(self._rotations)
        samples = [f.descriptions[r] for r in range(turns) for f in group.frames]  # rotation-major
        features = np.array([d.feature for d in samples], np.float32)
        positions = np.tile(track, (turns, 1))
        rotations = np.repeat(np.array(self._rotations), n)
        rows = learnt_rows(self.estimator, rotations)  # what the estimator learns; the search keeps every turn
        count = self.config.submap.keyframes
        picks = cell_keyframes(group, track, count) if self.cells else keyframe_indices(n, count)
        keyframes = np.array([r * n + k for r in range(turns) for k in picks])
        keep_thumbnails = self.estimator.scope == "map" or self.cells
        thumbnails = np.array([d.thumbnail for d in samples]) if self.estimator.inputs == "thumbnails" else None
        inputs = features if thumbnails is None else thumbnails
        model = self.estimator.fit(inputs[rows], positions[rows]).to_arrays() if self.per_submap else {}
        submap_id = group.record.id if group.record else self.next_id
        revision = f"-{group.record.revision + 1}" if group.record else ""
        replaced = None
        if self.estimator.scope == "continual":  # state file first, under a new name; the manifest names it below
            fresh = np.tile(np.arange(n) >= group.old, turns) & rows  # the model learns each new frame once
            self._state = self.estimator.update(self._state, inputs[fresh], positions[fresh])
            model = self.estimator.snapshot(self._state)
            replaced = mapstore.stage_global_model(self.map_dir, self.manifest, self.estimator.kind, self._state,
                                                   f"continual-{submap_id:06d}{revision}.npz")
        refine, remembered = {}, None
        if group.frames[0].keypoints is not None:
            keypoints = [f.keypoints for f in group.frames]
            courses = posefit.track_azimuth(track, self.config.estimator.prior_straight_deg)
            wrong = self._tags.flag(track, group.offsets, keypoints, courses) if self._tags else np.zeros(n, bool)
            for key in [key for key in group.offsets if wrong[key[0]] or wrong[key[1]]]:
                group.offsets.pop(key)
                group.relations.pop(key, None)
                group.pairs.pop(key, None)
            factors = factorfit.factors_from_pairs(track, group.offsets, group.relations)
            if self.config.estimator.check_fit and not factorfit.explains_gps(track, group.offsets, factors):
                factors = factorfit.factors_from_pairs(track, group.offsets)  # frame by frame, not tied together
            poses = self._poses(group, track, factors, wrong) if self._camera else None  # fills factors, prior poses
            factors[wrong] = np.nan  # a wrong tag places no query
            if poses is not None:
                poses.angles[wrong] = np.nan
            if self._tags:
                remembered = (track, keypoints, factors, courses)
            refine = packing.pack(keypoints, factors) | (camera.pack(poses) if poses else {})
            if self._tags and self._posing.anchor_cap > 0:
                self._posing.remember(poses, wrong, keypoints)
            fixed = np.array([f.angles is not None for f in group.frames])
            if fixed.any():
                refine["pose_fixed"] = fixed
            if self.cells:
                refine.update(packing.pack_pairs(group.offsets, group.relations))
        submap = mapstore.Submap(submap_id, features, positions, rotations, keyframes,
                                 np.array([samples[k].histogram for k in keyframes], np.float32), model, refine,
                                 thumbnails if keep_thumbnails else None,
                                 np.array([d.histogram for d in samples], np.float32) if self.cells else None)
        names = [f.name for f in group.frames]
        path_m = path_length(track[group.old:]) + (group.record.path_length_m if group.record else 0.0)
        train_ms = (time.perf_counter() - t0) * 1e3
        if group.record is None:
            record = mapstore.save_submap(self.map_dir, self.manifest, submap, names, path_m, train_ms, cell,
                                          self.config.submap.cell_m if cell is not None else None)
            self.new_submaps.append(record)
            self.next_id += 1
            if cell is not None:
                self._cell_records[cell] = record.id
        else:
            record = mapstore.replace_submap(self.map_dir, self.manifest, submap, names, path_m, train_ms)
            self.refits += 1
        if replaced is not None:
            (self.map_dir / replaced).unlink(missing_ok=True)
        if remembered is not None:  # its keypoints read back from the file when the check no longer holds them
            self._tags.remember(*remembered, reload=lambda: packing.unpack(
                mapstore.load_submap(self.map_dir, record).refine)[0])
        self.written.append(record)
        if group is self._open:
            self._open = Group()
        return record

    def _poses(self, group: Group, track: np.ndarray, factors: np.ndarray, wrong: np.ndarray) -> camera.Poses:
        """The sub-map's fitted cameras (`posefit.SessionPoses`; fills `factors` from prior poses), and the next
        sub-maps lengthened to the fitted height's footprint."""
        focal = np.array([f.focal for f in group.frames])
        poses = self._posing.fit(track, group.pairs, np.array([f.keypoints.size for f in group.frames]), focal,
                                 factors, [f.angles for f in group.frames], group.ground_z,
                                 self._anchored(wrong, factors, [f.keypoints for f in group.frames]))
        self._lengthen(focal)
        return poses

    def _anchored(self, wrong: np.ndarray, factors: np.ndarray,
                  keypoints: list[register.Keypoints]) -> list[posefit.Anchor]:
        """The closing sub-map's anchors on earlier sub-maps (`posefit.SessionPoses.anchors`), from the tag check's
        registrations of its frames to earlier frames flown the same way (`estimator.pose_anchor_frames`)."""
        if self._posing.anchor_cap <= 0 or self._tags is None:
            return []
        return self._posing.anchors(self._tags, wrong, factors, keypoints)

    def _lengthen(self, focal: np.ndarray) -> None:
        """Along the track, the next sub-maps span at least `submap.footprints` footprint widths (the fitted heights
        over the focal length in image widths; `SubmapConfig`), and never less than `submap.length_m`."""
        focal = focal[np.isfinite(focal) & (focal > 0)]
        share, heights = self.config.submap.footprints, self._posing.heights
        if share > 0 and heights and len(focal):
            width = float(np.median(heights)) / float(np.median(focal))
            self.segmenter.length_m = max(self.config.submap.length_m, share * width)

    def close(self) -> list[mapstore.SubmapRecord]:
        """Write every sub-map with frames pending now, however few (live: GPS is lost and its frames are needed
        at once); the records written."""
        if not self.cells:
            if not self._open.frames:
                return []
            self.segmenter = Segmenter(self.segmenter.length_m, self.config.submap.min_frames)
            return [self._write(self._open)]
        return [self._write(self._groups.pop(c.cell), c.cell) for c in self.cell_segmenter.flush()]

    def finish(self, flight_entry: dict | None = None) -> None:
        """Close what is open (whatever its length: its frames would be lost otherwise) and record the flight
        with the sub-maps it wrote."""
        self.close()
        entry = flight_entry or {"path_length_m": round(self.path_length_m, 3)}
        self.manifest.flights.append({**entry, "submaps": self.submap_ids()})
        if self.estimator.scope == "map":
            submaps = [mapstore.load_submap(self.map_dir, r) for r in self.manifest.submaps]
            t0 = time.perf_counter()
            rows = [learnt_rows(self.estimator, s.rotations) for s in submaps]
            if self.estimator.inputs == "thumbnails":
                features = np.concatenate([self._thumbnails(s)[r] for s, r in zip(submaps, rows)])
            else:
                features = np.concatenate([s.features[r] for s, r in zip(submaps, rows)])
            positions = np.concatenate([s.positions[r] for s, r in zip(submaps, rows)])
            if self.estimator.inputs == "keypoints":  # one entry per frame, kept in the sub-maps' refine arrays
                features = [k for s in submaps for k in packing.unpack(s.refine)[0]]
                positions = np.concatenate([s.track for s in submaps])
            model = self.estimator.fit(features, positions)
            self.global_train_ms = (time.perf_counter() - t0) * 1e3
            mapstore.save_global_model(self.map_dir, self.manifest, self.estimator.kind, model.to_arrays())
        else:
            mapstore.write_manifest(self.map_dir, self.manifest)

    def measure_tag_offset(self, flight: Flight) -> offset.TagOffset | None:
        """The GPS tags' offset from the images over the whole map (`skyloc.registration.offset`), recorded with
        this flight in the manifest ("tag_offset"); None where the map holds no ground flown both ways."""
        submaps = [mapstore.load_submap(self.map_dir, r) for r in self.manifest.submaps]
        speed = offset.ground_speed(np.array([np.nan if f.time is None else f.time for f in flight.frames]),
                                    flight_enu(flight, self.manifest.anchor))
        tags = offset.measure(submaps, register.make_registrar(self.config.estimator), speed)
        if tags is not None:
            self.manifest.flights[-1]["tag_offset"] = tags.to_json()
            mapstore.write_manifest(self.map_dir, self.manifest)
        return tags

    def submap_ids(self) -> list[int]:
        """The sub-maps this learner wrote (created or refitted), in id order."""
        return sorted({r.id for r in self.written})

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
                        "submap_config": dataclasses.asdict(config.submap),
                        "learnt_at": datetime.now(timezone.utc).isoformat(timespec="seconds")})
        tags = learner.measure_tag_offset(flight) if config.estimator.refine else None
    return LearnReport(Path(map_dir), len(describe_ms), skipped, learner.new_submaps, length,
                       float(np.mean(describe_ms)), [r.train_ms for r in learner.written], learner.global_train_ms,
                       learner.refits, learner.too_close, tags)
