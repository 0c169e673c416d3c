"""Geometric verification of the sub-map search: the sub-map the image geometrically agrees with.

The CNN (or histogram) search picks the sub-map of the most similar keyframe; a wrong one puts a frame hundreds
of metres off, and nothing says so. Here the candidates are the training frames most like the query by CNN
feature, across every sub-map (the frames of the `submaps` best sub-maps by keyframe, then the `k` best of
those frames): the query is registered to each (local features + RANSAC, `registration.register`), and the verified
inliers re-rank them. The chosen sub-map is the best-supported candidate's; the position is the inlier-weighted
median of the candidates that agree with it, the heading their inlier-weighted circular mean. With placement
"camera" the candidates' inlier matches, cast onto the ground through their frames' fitted poses, place the query's
camera instead (`registration.camera.locate`: position, height and heading): one PnP over the agreeing
candidates' matches (fusion "joint"), or a PnP per candidate and their inlier-weighted median ("median"); the
similarity median stays where no pose is plausible or the sub-maps have no poses. When nothing verifies the caller
falls back to the plain search and its estimator, and says so; before that, a query that registers nowhere is
tried once more as a dense query (contrast stretched, a training frame's keypoint count) on the candidates, their
neighbours along their tracks and wider candidates (`docs/registration.md`, "Frames that register nowhere"). With
`enough`, registering stops at the first candidate with that many inliers (cheaper; the fusion of several
registrations is what it gives up). On a map that measured its GPS tags' offset from the images
(`registration.offset`), the candidates flown the other way may be corrected by it (`correct`; off by default).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from skyloc.descriptor import normalise
from skyloc.registration import camera, offset, packing, register
from skyloc.search.keyframe import Recogniser
from skyloc.search.prepare import ROTATION_INVARIANT, Candidate, FrameSet, Prepared, stretched

if TYPE_CHECKING:
    from skyloc.config import EstimatorConfig
    from skyloc.mapstore import Submap

AGREE_M = 10.0  # candidates placing the query within this of the best one's placement are fused with it
POSE_AGREE_M = 20.0  # fusion "median": per-candidate poses within this of the best-supported one's are fused
PYRAMID = (1.5, 0.7)  # without a measured height, where nothing registers: the query enlarged by these (it flew
# higher, lower than learnt or than the height held from the last GPS fix)
# Where nothing registers (and `search`): the hinted stages once more on the candidates of this many times k from
# this many times the sub-maps (NAIP 2012 → 2018 at 1,350 m: 81 % of the frames register on the CNN's best 8
# candidates, 100 % on the best 24 of 16 sub-maps; `docs/registration.md`); then the dense query on the candidates,
# their neighbours along their tracks and these
WIDEN = 3
# A cascade's learned stage without a heading: the query turned by the CNN's best quarter turn, then by these on top
# (the CNN's turn is a guess where the ground looks alike turned: Brighton's DJI_0020 over forest canopy, ranked
# turned 180° from its best candidate; XFeat matches within about ±20°)
QUARTERS = (0.0, 90.0, 180.0, 270.0)


class Stage(NamedTuple):
    """One way of detecting the query, tried only where the stages before it registered nowhere (`_stages`)."""

    registrar: register.Registrar
    second: bool  # against the training frames' second (cascade) keypoints
    scales: list[float]  # further enlargements tried in turn (the pyramid's)
    inverted: bool  # the query's intensities inverted
    dense: bool = False  # the query's contrast stretched, detected with a training frame's keypoint count
    upright: bool = False  # ORB steered to each candidate's heading, against its upright descriptors
    turns: tuple[float, ...] = (0.0,)  # further turns of the query tried in turn, on top of each candidate's own


@dataclass
class Verified:
    submap: int
    frame: int
    en: np.ndarray  # (2,) east, north metres (fused)
    heading_deg: float
    inliers: int  # of the best registration
    registered: int  # candidates that registered and agree
    pose: camera.QueryPose | None = None  # the PnP pose (centre with height, attitude), when it placed the query
    spread_m: float = 0.0  # inlier-weighted RMS distance of the agreeing candidates' placements from `en`
    rival_m: float = 0.0  # distance from `en` of the best-supported candidate that does not agree (0: none)
    rival_share: float = 0.0  # its inliers over the best registration's (0: none)
    m_per_px: float = float("nan")  # ground metres per query pixel of the best registration (its frame's factor)


class Verifier:
    """Candidate frames by CNN across sub-maps, registered to the query, re-ranked by inliers."""

    def __init__(self, registrar: register.Registrar, k: int = 4, submaps: int = 4, enough: int = 0,
                 placement: str = "camera", search: bool = True, fusion: str = "joint", correct: bool = False,
                 dense_features: int = 0, upright: bool = False, level_beyond_tilt: float = 0.0,
                 unroll_spread_deg: float = 1.0) -> None:
        self.recogniser = Recogniser("cnn")  # over the sub-maps' keyframes, whatever the plain search
        self.registrar = registrar
        self.k, self.n_submaps = k, submaps
        self.enough = enough  # stop registering candidates once one has this many inliers (0: register all k)
        self.placement = placement
        self.fusion = fusion  # "joint": one PnP over the agreeing candidates; "median": one each, fused (`_pose`)
        self.search = search  # where nothing registers and no height is measured: try a small pyramid of scales
        self.correct = correct  # candidates flown the other way corrected by the map's measured tag offset
        # the dense retry's keypoint count (a training frame's; 0: the query's own)
        self.dense_features = dense_features or registrar.n_features
        self.upright = upright  # ORB: a query with a heading that registers nowhere steered to each candidate's
        self.level_beyond_tilt = level_beyond_tilt  # a pose tilted past this × its sub-maps' largest: held level
        self.unroll_spread_deg = unroll_spread_deg  # the camera rolling less: one-way sub-maps' common roll off
        self.fitted: dict[int, camera.Poses] = {}  # the sub-maps' poses as fitted
        self._unrolled = True  # the frames' poses are `camera.unroll_map`'s of `fitted`
        self.offset: offset.TagOffset | None = None  # the map's measured tag offset (`registration.offset`)
        self.frames: dict[int, FrameSet] = {}

    @classmethod
    def from_config(cls, estimator: EstimatorConfig, clahe: bool = True) -> Verifier:
        """The verifier a map's `[estimator]` settings name, with the query's registrar (`Localiser` and
        `benchmarks/bench_pipeline.py` both build theirs here). `clahe`: equalise before detection (not for
        estimators that read keypoints themselves)."""
        registrar = register.make_registrar(estimator, clahe=clahe, query=True)
        return cls(registrar, estimator.verify_k, estimator.verify_submaps, estimator.verify_enough,
                   estimator.placement, estimator.refine_search, estimator.pose_fusion, estimator.tag_offset,
                   estimator.refine_features, estimator.refine_upright, estimator.level_beyond_tilt,
                   estimator.unroll_spread_deg)

    def add_submap(self, s: Submap) -> None:
        """A stored sub-map's frames join (a no-op for sub-maps learnt without keypoints)."""
        if s.refine:
            self.add(s.id, s.features[s.keyframes], s.features, *packing.unpack(s.refine), s.track,
                     camera.unpack(s.refine), s.rotations)

    def add(self, submap: int, keyframe_features: np.ndarray, features: np.ndarray,
            keypoints: list[register.Keypoints], factors: np.ndarray, track: np.ndarray,
            poses: camera.Poses | None = None, rotations: np.ndarray | None = None, normalised: bool = False) -> None:
        """A sub-map's frames; `rotations`: the degrees each feature row was learnt turned by (rotation-major);
        `normalised`: `features` are normalised already (kept as given, not copied)."""
        self.recogniser.add(submap, keyframe_features, keyframe_features)
        turns = None if rotations is None else np.asarray(rotations, float)[::len(track)]
        self.frames[submap] = FrameSet(features if normalised else normalise(features), keypoints, factors, track,
                                       poses, turns)
        self.fitted.pop(submap, None)
        if poses is not None:
            self.fitted[submap] = poses
        self._unrolled = False

    def remove(self, submap: int) -> None:
        """Drop a sub-map's frames (a cell's sub-map refitted: it is added again)."""
        self.recogniser.remove(submap)
        self.frames.pop(submap, None)
        self.fitted.pop(submap, None)
        self._unrolled = False

    def candidates(self, feature: np.ndarray, widen: int = 1) -> list[Candidate]:
        """The k training frames most like the query, from the best sub-maps by keyframe, best first (`widen`:
        k and the sub-maps that many times over)."""
        q = normalise(feature)
        found: list[Candidate] = []
        for match in self.recogniser.top_submaps(None, feature, widen * self.n_submaps):
            frames = self.frames.get(match.submap)
            if frames is None:
                continue
            found.extend(frames.candidates(match.submap, q))
        found.sort(key=lambda c: -c.similarity)
        return found[:widen * self.k]

    def neighbours(self, candidates: list[Candidate], feature: np.ndarray) -> list[Candidate]:
        """The frames just before and after each candidate along its sub-map's track (flight order), in the
        candidates' order, none of them a candidate: the ground beside what the CNN found. A query that overlaps its
        most alike frames too little to register (flown aside of them, or between) may overlap these more."""
        q = normalise(feature)
        seen = {(c.submap, c.frame) for c in candidates}
        found: list[Candidate] = []
        for c in candidates:
            frames = self.frames[c.submap]
            for j in (c.frame - 1, c.frame + 1):
                if 0 <= j < len(frames.track) and (c.submap, j) not in seen:
                    seen.add((c.submap, j))
                    found.append(frames.candidates(c.submap, q, j)[0])
        return found

    def verify(self, query: register.Keypoints | None, feature: np.ndarray, image: np.ndarray | None = None,
               up: float = float("nan"), heading_deg: float = float("nan"), up_assumed: bool = False,
               attitude: tuple[float, float] = (float("nan"), float("nan")),
               candidates: list[Candidate] | None = None) -> Verified | None:
        """Register the query to each candidate frame; None when none registers with a known pixel → ground map.

        With the query's `image`, its keypoints are re-detected on the image turned and scaled to each candidate
        (`prepare`): to the candidate's heading from `heading_deg` (the query's, compass degrees) and to its ground
        resolution from `up` (the query camera's ENU height); where nothing registers (`search`), the query with its
        intensities inverted, then, where no height is known (or `up_assumed`: a height held from the last GPS fix,
        not measured), a small pyramid of scales (`_stages`); still nowhere, the hinted stages on WIDEN times the
        candidates; still nowhere, the dense query (its contrast stretched, a training frame's keypoint count) on the
        candidates, their neighbours along their tracks (`neighbours`) and the wider ones, each of its registrations
        checked against the heading (`_turns_as_headed`); last, only where every try of the first method registered
        nowhere, a cascade's second (learned) method on the candidates and the wider ones. `candidates`: the CNN's
        (`candidates`), where the caller has them already.
        `attitude`: the query camera's roll and pitch (radians) where known, for its pose
        (`registration.camera.locate`).
        `query` None (with `image`): its plain keypoints are detected only where a candidate needs them (a query
        turned to every candidate's heading never does)."""
        if self.unroll_spread_deg and not self._unrolled:  # one-way sub-maps' common roll off (`camera.unroll_map`)
            for k, poses in camera.unroll_map(self.fitted, self.unroll_spread_deg).items():
                self.frames[k].poses = poses
            self._unrolled = True
        candidates = self.candidates(feature) if candidates is None else candidates
        placed: list[tuple[Candidate, register.Placement, register.Registration]] = []
        if image is None:
            self._register(candidates, lambda c: query, self.registrar, False, placed)
        else:
            stages = self._stages(not np.isfinite(up) or up_assumed, bool(np.isfinite(heading_deg)))
            prepared: list[Prepared | None] = [None] * len(stages)  # each stage's query detections, kept

            def run(chosen: list[Candidate], which) -> None:
                for k in which:
                    if placed:  # before the stage's detection: a later stage runs only where nothing registered
                        return
                    stage = stages[k]
                    if prepared[k] is None:
                        source = 255 - image if stage.inverted else stretched(image) if stage.dense else image
                        prepared[k] = Prepared(self.frames, stage.registrar, source,
                                               None if stage.inverted or stage.dense or stage.upright else query,
                                               stage.second, up, heading_deg, stage.upright)
                    for turn in stage.turns:
                        turned = chosen if not turn else [replace(c, turn_deg=(c.turn_deg + turn) % 360)
                                                          for c in chosen]
                        for scale in stage.scales:
                            if placed:
                                return
                            self._register(turned, lambda c: prepared[k].keypoints(c, scale), stage.registrar,
                                           stage.second, placed, heading_deg if stage.dense else float("nan"),
                                           stage.upright)

            dense = [k for k, stage in enumerate(stages) if stage.dense]
            learned = [k for k, stage in enumerate(stages) if stage.second]  # a cascade's: after every first-method try
            first = [k for k in range(len(stages)) if k not in dense and k not in learned]
            run(candidates, first)
            wider: list[Candidate] = []
            if not placed and self.search:  # the CNN's ranking can miss the place (NAIP across years: 19 % of frames)
                wider = [c for c in self.candidates(feature, WIDEN) if c not in candidates]
                run(wider, [k for k in first if stages[k].scales == [1.0] and not stages[k].inverted])
                if not placed:  # the dense query, on the candidates, the ground beside them and the wider ones
                    beside = self.neighbours(candidates, feature)
                    tried = {(c.submap, c.frame) for c in candidates + beside}
                    run(candidates + beside + [c for c in wider if (c.submap, c.frame) not in tried], dense)
            run(candidates + wider, learned)
        if not placed:
            return None
        # the query's heading: the aircraft's where known, else as the best-supported registration turns the query
        query_heading = heading_deg if np.isfinite(heading_deg) else max(placed, key=lambda cpr: cpr[1].inliers)[1] \
            .heading_deg
        placed = [(c, self._corrected(c, p, query_heading), r) for c, p, r in placed]
        best_c, best, _ = max(placed, key=lambda cpr: cpr[1].inliers)
        agree = [cpr for cpr in placed if np.linalg.norm(cpr[1].en - best.en) <= AGREE_M]
        fused = register.fuse([p for _, p, _ in agree])
        size = query.size if query is not None else (image.shape[1], image.shape[0])
        pose = None
        if self.placement == "camera":
            pose = self._pose(size, placed if self.fusion == "median" else agree, attitude, query_heading)
        en = fused.en if pose is None else pose.centre[:2].copy()
        heading = fused.heading_deg if pose is None else pose.heading_deg
        return Verified(best_c.submap, best_c.frame, en, heading, best.inliers, len(agree), pose,
                        *_agreement(placed, agree, en, best.inliers),
                        abs(self.frames[best_c.submap].factors[best_c.frame]))

    def _stages(self, scales: bool, heading: bool) -> list[Stage]:
        """The query's detections in the order tried, each only where the ones before registered nowhere: the first
        method as hinted; with `upright` and a `heading` known, ORB steered to each candidate's heading against its
        upright descriptors; with `search`, the first method on the query with its intensities inverted (a thermal
        palette can show bright what the learnt imagery shows dark, and neither ORB's nor XFeat's descriptors survive
        that: one detection), then, with `scales` (no height measured), a
        small pyramid of scales about the hinted one (a height held from the last GPS fix is wrong once the UAV
        climbs), last (after the wider retry, `verify`) the dense query (`prepare.stretched`, detected with
        `dense_features`, one detection): a training frame holds that many keypoints, a query fewer (`refine_query_features`, as good
        where the two overlap well), and where it overlaps a training frame by half (flown 40 m aside at 80 m) its
        strongest corners lie mostly on ground the frame never saw; dusk light leaves a field too few corners for
        ORB's threshold at all; last, a cascade's second method as hinted: only a frame that every try of the cheap
        first method registers nowhere pays for the learned one (XFeat: one network pass a turn).
        (Without a heading, a method that is not rotation-invariant turns the query by the quarter turn the CNN
        search matched best: every training frame is learnt at every quarter turn, so that search costs the query
        nothing.)"""
        first = self.registrar.methods[0]
        stages = [Stage(self.registrar, False, [1.0], False)]
        if self.upright and heading and first == "orb":  # after ORB's own: where that registers, nothing changes
            stages.append(Stage(self.registrar, False, [1.0], False, upright=True))
        learned = []
        if self.registrar.cascade:
            # without a heading: turned by the CNN's quarter turn, then by the other three (`QUARTERS`), and detected
            # with a training frame's keypoint count (XFeat's cost is its network, not its keypoints). With one, the
            # query's count: a registration as the hints predict needs 12 inliers, chance's level at that count
            # (`features.MIN_INLIERS_PREDICTED`); with 1,000 world:no-common's far leg registered twice by chance
            # (12, 13 inliers)
            guessed = not heading and self.registrar.methods[1] not in ROTATION_INVARIANT
            learned.append(Stage(replace(self.registrar.second_stage(),
                                         n_features=self.dense_features if guessed else self.registrar.n_features),
                                 True, [1.0], False, turns=QUARTERS if guessed else (0.0,)))
        if not self.search:
            return stages + learned
        last, second = (learned or stages)[-1].registrar, (learned or stages)[-1].second
        stages.append(Stage(self.registrar, False, [1.0], True))
        if scales:
            stages.append(Stage(self.registrar if first in ROTATION_INVARIANT else last,
                                False if first in ROTATION_INVARIANT else second, list(PYRAMID), False))
        stages.append(Stage(replace(self.registrar, n_features=self.dense_features), False, [1.0], False, True))
        return stages + learned

    def _register(self, candidates: list[Candidate], query_for, registrar: register.Registrar, second: bool,
                  placed: list[tuple[Candidate, register.Placement, register.Registration]],
                  heading_deg: float = float("nan"), upright: bool = False) -> None:
        """Register the query (`query_for(candidate)`: as prepared for it) to each candidate, appending to `placed`;
        `second`: against the training frames' second (cascade) keypoints, `upright` their upright ones. With
        `enough`, stop at a registration with that many inliers. `heading_deg` (the query's, where known and checked): a registration must turn the query
        onto the candidate as the two headings do (`_turns_as_headed`)."""
        for c in candidates:
            frames = self.frames[c.submap]
            own = frames.keypoints[c.frame]
            reference = own.second if second else own.upright if upright else own
            query = query_for(c) if reference is not None else None
            if query is None:
                continue
            registration = registrar.register(query, reference)
            if registration is None or not self._turns_as_headed(registration, c, heading_deg):
                continue
            placement = register.place(registration, query, reference, frames.factors[c.frame], frames.track[c.frame])
            if placement is not None:
                placed.append((c, placement, registration))
                if self.enough and placement.inliers >= self.enough:
                    return

    def _turns_as_headed(self, registration: register.Registration, c: Candidate, heading_deg: float) -> bool:
        """Whether a registration turns the query onto candidate c by the difference of their headings (the query's
        `heading_deg`, the frame's from its factor), within `register.PREDICTED_TURN_DEG`; true where either is
        unknown. The dense query's chance registrations over ground the map never saw (the demo world's leg 220 m
        aside: 16 and 18 inliers) turned it 34° and 68° off that; its true ones on the world, at most 2.4°."""
        predicted = heading_deg - self.frames[c.submap].heading_deg(c.frame)
        return not np.isfinite(predicted) or register.turns_by(registration, predicted)

    def _shift(self, c: Candidate, query_heading: float) -> np.ndarray:
        """East/north metres that move a placement from candidate c into the query's tag convention: the map's
        measured tag offset (`registration.offset`) at the query's heading less that at the candidate frame's
        (zero without a significant measured offset, or for a frame not flown the opposite way: within
        180° − offset.MIN_GAP_DEG of the query's heading the offsets are taken as equal)."""
        heading = self.frames[c.submap].heading_deg(c.frame)
        gap = abs((heading - query_heading + 180.0) % 360.0 - 180.0)
        if not self.correct or self.offset is None or not self.offset.significant or not gap >= offset.MIN_GAP_DEG:
            return np.zeros(2)
        return self.offset.vector(query_heading) - self.offset.vector(heading)

    def _corrected(self, c: Candidate, p: register.Placement, query_heading: float) -> register.Placement:
        """Placement p (from candidate c) moved by `_shift`."""
        shift = self._shift(c, query_heading)
        return replace(p, en=p.en + shift) if shift.any() else p

    def _pose(self, query_size: tuple[int, int],
              chosen: list[tuple[Candidate, register.Placement, register.Registration]],
              attitude: tuple[float, float] = (float("nan"), float("nan")),
              query_heading: float = float("nan")) -> camera.QueryPose | None:
        """The query camera from the chosen candidates: fusion "joint", one PnP over all their inlier matches
        (`_locate`); "median", a PnP per candidate and the inlier-weighted median of those within POSE_AGREE_M of
        the best-supported one (each training frame's fitted pose errs on its own, and a joint RANSAC keeps the
        matches of one frame: the median averages the frames' errors instead). None where no pose is plausible."""
        if self.fusion != "median":
            return self._locate(query_size, chosen, attitude, query_heading)
        poses = []
        for cpr in chosen:
            pose = self._locate(query_size, [cpr], attitude, query_heading)
            if pose is not None:
                poses.append((pose, cpr[2].inliers))
        if len(poses) < 2:
            return poses[0][0] if poses else None
        best = max(poses, key=lambda pw: pw[1])[0]
        near = [(p, w) for p, w in poses if np.linalg.norm(p.centre[:2] - best.centre[:2]) <= POSE_AGREE_M]
        centres, weights = np.array([p.centre for p, _ in near]), np.array([w for _, w in near], float)
        return replace(best, centre=np.array([register.weighted_median(centres[:, k], weights) for k in range(3)]))

    def _locate(self, query_size: tuple[int, int],
                agree: list[tuple[Candidate, register.Placement, register.Registration]],
                attitude: tuple[float, float] = (float("nan"), float("nan")),
                query_heading: float = float("nan")) -> camera.QueryPose | None:
        """One PnP over the candidates' inlier matches (query pixels ↔ ground points through the candidate frame's
        pose, moved by `_shift`); None where no candidate has a pose or the pose is not plausible."""
        pixels, ground, heights, ground_z, focal, tilts, groups, most = [], [], [], [], [], [], [], 0.0  # most: tilt °
        for c, _, r in agree:
            frames = self.frames[c.submap]
            if frames.poses is None or not frames.poses.known(c.frame):
                continue
            pixels.append(r.query_xy)
            groups.append(np.full(len(r.query_xy), len(groups)))
            ground.append(frames.poses.ground(c.frame, r.train_xy, frames.keypoints[c.frame].size)
                          + [*self._shift(c, query_heading), 0.0])
            heights.append(frames.poses.centres[c.frame, 2] - frames.poses.ground_z)
            ground_z.append(frames.poses.ground_z)
            focal.append(frames.poses.focal[c.frame])
            if np.isfinite(frames.poses.tilt_rms):
                tilts.append(frames.poses.tilt_rms)
                most = max(most, frames.poses.tilt_max_deg)
        if not pixels:
            return None
        pose = camera.locate(np.concatenate(pixels), np.concatenate(ground),
                             camera.matrix(float(np.median(focal)), query_size),
                             float(np.median(tilts)) if tilts else float("nan"), attitude, np.concatenate(groups),
                             self.level_beyond_tilt * most if self.level_beyond_tilt and most > 0 else float("nan"))
        if pose is None or not camera.plausible(pose, np.array(heights), float(np.median(ground_z))):
            return None
        return pose


def _agreement(placed: list, agree: list, en: np.ndarray, best_inliers: int) -> tuple[float, float, float]:
    """How well the candidates agree on `en`: the agreeing ones' inlier-weighted RMS distance from it, and the
    distance and relative support of the best-supported candidate placing the query elsewhere."""
    weights = np.array([p.inliers for _, p, _ in agree], float)
    gaps = np.array([np.linalg.norm(p.en - en) for _, p, _ in agree])
    spread = float(np.sqrt(np.sum(weights * gaps ** 2) / weights.sum()))
    others = [p for _, p, _ in placed if all(p is not q for _, q, _ in agree)]
    if not others:
        return spread, 0.0, 0.0
    rival = max(others, key=lambda p: p.inliers)
    return spread, float(np.linalg.norm(rival.en - en)), rival.inliers / max(best_inliers, 1)
