"""A single image → its position: describe once, find the sub-map, estimate x, y, z in that sub-map's model."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from skyloc import confidence, configure, fallback, mapstore
from skyloc.describe import Describer, make_describer
from skyloc.errors import MapError, SkylocError
from skyloc.estimators import Model, NearestModel, make_estimator
from skyloc.held import Held, LazyKeypoints, Models
from skyloc.hint import Hint
from skyloc.registration import camera, offset, register
from skyloc.search import add_submap, make_search, needs_histogram, outside
from skyloc.search.keyframe import Recogniser
from skyloc.search.verify import WIDEN, Verified, Verifier
from skyloc.tiles import Tiles

HEIGHT_SIGMAS = 2.0  # estimator.height "auto": a pose this many σ outside the learnt heights flies another (95 %)
HEIGHT_FORMAL_K = 4.0  # … its σ: the PnP's formal vertical σ × this (real flights' errors are 3–10 × the formal σ)
HELD = 64  # sub-maps whose models and keypoints a lazy Localiser keeps (~1 MB each for a prior at 80 m); a frame
# is verified against 4 sub-maps (`estimator.verify_submaps`), so this is the ground of a few minutes of flight


@dataclass
class Estimate:
    enu: np.ndarray  # (3,) metres in the map's ENU frame
    lat: float
    lon: float
    alt: float
    submap: int | None  # the sub-map used (None for the single whole-flight model)
    score: float  # distance to the nearest keyframe (search) or nan
    ms: dict[str, float] = field(default_factory=dict)  # load, describe, search, estimate, refine, total
    refined: bool = False  # east/north come from registering the image to a training frame
    confidence: float = 1.0  # 0–1: the match against the map's own training matches (skyloc.search.outside)
    outside_map: bool = False  # not over ground the map holds (skyloc.search.outside: footprint or CNN match)
    heading_deg: float = float("nan")  # compass azimuth of the image's "up" from registration; nan when unknown
    inliers: int = 0  # of the registration that verified the sub-map (0: nothing verified)
    klass: int | None = None  # the class a classifier chose (topological estimators: AR1* replay), else None
    # 1-σ horizontal uncertainty, metres (radial: √(σ_east² + σ_north²)), from the registration or the search
    # (`skyloc.confidence`); NaN when unknown. evidence: what it and outside_map were computed from (calibration)
    sigma_m: float = float("nan")
    evidence: dict[str, float] = field(default_factory=dict)


class Localiser:
    """Holds what the search needs of a map in memory and localises images one at a time.

    `lazy` (the default): opening reads the map's index (`mapstore.open_index`); a sub-map's model and keypoints
    are read from its file when it is first a candidate, and kept for the `held` sub-maps used last. `lazy=False`
    reads every sub-map's file on opening and keeps all (nothing is read while localising). Both give the same
    positions.

    `radius_m` (default the map's `search.radius_m`; 0: the whole map): open the map by area (`skyloc.tiles`),
    holding only the sub-maps within that radius of `around` (east/north; default the map's anchor) and moving
    that window with the sequence filter's predicted position (`localise(near=...)`). Per-sub-map estimators
    opened lazily only; others open the whole map."""

    def __init__(self, map_dir: Path, describer: Describer | None = None, search: str | None = None, *,
                 lazy: bool = True, held: int = HELD, radius_m: float | None = None,
                 around: np.ndarray | None = None) -> None:
        self.map_dir = Path(map_dir)
        self.manifest = mapstore.read_manifest(self.map_dir)
        if any(not (self.map_dir / r.file).is_file() for r in self.manifest.submaps):
            self.manifest = mapstore.read_manifest(self.map_dir)  # a learner may have replaced a file since: once more
            lost = [r.file for r in self.manifest.submaps if not (self.map_dir / r.file).is_file()]
            if lost:
                raise MapError(f"{self.map_dir / lost[0]}: sub-map file named in {mapstore.MANIFEST} is missing"
                               + (f" (and {len(lost) - 1} more)" if len(lost) > 1 else "") + "; the map is damaged")
        if not self.manifest.submaps:
            raise SkylocError(f"{map_dir}: map has no sub-maps yet")
        self.config = configure.from_dict(self.manifest.config, where=str(self.map_dir / mapstore.MANIFEST))
        if search is not None:
            self.config.search.method = search
            configure.validate(self.config)
        self.kind = self.config.estimator.kind
        estimator = make_estimator(self.config.estimator)
        self.scope = estimator.scope
        self.inputs = estimator.inputs
        if self.scope == "continual":  # multi-model: the searched sub-map's snapshot; single: the latest state
            self.scope = "submap" if estimator.snapshots else "map"
        self.describer = describer or make_describer(self.config.descriptor)
        if self.describer.backbone.name != self.manifest.backbone["name"]:
            raise SkylocError(f"{map_dir}: map was learnt with backbone {self.manifest.backbone['name']}, "
                              f"not {self.describer.backbone.name}")
        # what the search needs of every sub-map, in memory (`mapstore.open_index`); models and keypoints are read
        # from a sub-map's file when it is first a candidate and kept for the `held` sub-maps used last
        self._held = Held(self.map_dir, estimator, self.scope == "submap", None if not lazy else held)
        self.radius_m = self.config.search.radius_m if radius_m is None else float(radius_m)
        self.tiles = None  # opened by area: every sub-map's bounds, the window's arrays read on demand
        if self.radius_m > 0 and lazy and self.scope == "submap" and self.inputs != "keypoints":
            self.tiles = Tiles(self.map_dir, self.manifest.submaps)
            self.centre = np.zeros(2) if around is None else np.asarray(around, float)[:2]
            self._records = self.tiles.within(self.centre, self.radius_m)  # the window's, as `submaps`
            self.submaps = [self.tiles.submap(r) for r in self._records]
        elif lazy:
            self._records = list(self.manifest.submaps)
            self.submaps = mapstore.open_index(self.map_dir, self.manifest.submaps)
        else:  # every file read now, as a map opened before the index: nothing is read while localising
            full = [mapstore.load_submap(self.map_dir, r) for r in self.manifest.submaps]
            for r, s in zip(self.manifest.submaps, full):
                self._held.keep(r, s)
            self._records = list(self.manifest.submaps)
            self.submaps = [mapstore.light(s) for s in full]
        self.recogniser = make_search(self.config.search.method)
        if isinstance(self.recogniser, Recogniser):
            self.recogniser.histogram_rotations = self.config.search.histogram_rotations
        # sub-map id → its estimator's model, read from its file on demand
        self.models = Models(lambda submap: self._held.model(self._record(submap)))
        for s in self.submaps:
            add_submap(self.recogniser, self.config.search.method, s)
        e = self.config.estimator
        self.refine = e.refine
        self.verifier = Verifier.from_config(e, clahe=self.inputs != "keypoints")
        self.registrar = self.verifier.registrar
        measured = [f["tag_offset"] for f in self.manifest.flights if f.get("tag_offset")]  # as learn measured it
        self.verifier.offset = offset.TagOffset.from_json(measured[-1]) if measured else None
        self._fixed: dict[int, np.ndarray] = {}  # sub-maps holding rendered views: which frames (`skyloc.sim.prior`)
        self._weak: int | None = None  # `_weak_inliers`, measured when first needed
        self._grown = False  # a sub-map was taken in since opening (a map learnt in flight)
        self._map_error_parts: dict[int, tuple] = {}  # `confidence.map_error`'s share of each sub-map
        # for confidence and outside_map; stored in the map, so opening a long flight's map is not O(samples²); a
        # window's are computed (O(its samples²): what it holds, not the map)
        self.own_matches = outside.open_own_matches(self.map_dir, self.manifest.submaps, self.submaps) \
            if self.tiles is None else self._window_matches()
        rows = self.own_matches.rows()
        for r, s in zip(self._records, self.submaps):
            self._verify_with(r, s, rows)
        self.global_model: Model | None = None
        if self.scope == "map":
            self.global_model = estimator.load(mapstore.load_global_model(self.map_dir, self.manifest))
        self._derive()
        self.revision = 0  # counts changes to `submaps` since opening (taken in, window moved): what caches compare

    def every_submap(self) -> list[mapstore.Submap]:
        """Every sub-map as `mapstore.light` gives it: those held, or, opened by area, all read from the index (what
        `evaluate` judges against; O(the map))."""
        return self.submaps if self.tiles is None else [self.tiles.submap(r) for r in self.tiles.records]

    def _window_matches(self) -> outside.OwnMatches:
        own = outside.OwnMatches(self.submaps[0].features.shape[1])
        for s in self.submaps:
            own.add(s.features, len(s.track), s.id)
        return own

    def _follow(self, near: tuple[np.ndarray, float] | None, feature: np.ndarray) -> None:
        """Move the window (opened by area) where the frame is. With the filter's predicted position `near`
        (east/north, its 1-σ metres), where the window's half radius holds its 3-σ disc: the sub-maps within the
        radius of it, once it is more than half the radius from the window's centre. Else (no position, the filter
        lost): the sub-maps the whole map's verification would take its candidates from (the best by keyframe,
        `verify.WIDEN` × `verify_submaps` of them), so that the frame is placed as on the whole map."""
        if near is not None and np.isfinite(near[0]).all() and 3 * near[1] <= self.radius_m / 2:
            target = np.asarray(near[0], float)[:2]
            if self.centre is not None and np.linalg.norm(target - self.centre) <= self.radius_m / 2:
                return
            self.centre = target
            self._hold(self.tiles.within(target, self.radius_m))
            return
        best = self.tiles.best(feature, WIDEN * self.config.estimator.verify_submaps)
        if not {r.id for r in best} <= {r.id for r in self._records}:
            self.centre = None  # not a disc: the next prediction moves the window
            self._hold(best)

    def _hold(self, records: list[mapstore.SubmapRecord]) -> None:
        """The window becomes these sub-maps: those leaving are dropped from the search and the verifier, those
        joining read from the index; the own matches computed again over them."""
        keep = {r.id for r in records}
        held = {r.id: s for r, s in zip(self._records, self.submaps) if r.id in keep}
        for r in self._records:
            if r.id not in keep:
                self.recogniser.remove(r.id)
                self.verifier.remove(r.id)
                self._fixed.pop(r.id, None)
        self._records = list(records)
        self.submaps = [held.get(r.id) or self.tiles.submap(r) for r in records]
        for s in self.submaps:
            if s.id not in held:
                add_submap(self.recogniser, self.config.search.method, s)
        self.own_matches = self._window_matches()
        rows = self.own_matches.rows()
        for r, s in zip(self._records, self.submaps):
            if s.id not in held:
                self._verify_with(r, s, rows)
            elif s.id in self.verifier.frames:
                self.verifier.frames[s.id].features = rows[s.id]
        self._derive()
        self.revision += 1

    def add_submap(self, record: mapstore.SubmapRecord) -> None:
        """Take in a sub-map closed since the map was opened (live learning); per-sub-map estimators only.
        A record of a sub-map already held (a cell's, refitted on a revisit) replaces it everywhere: in the search,
        its model, its frames for verification and among the map's own matches."""
        full = mapstore.load_submap(self.map_dir, record)
        self._held.keep(record, full)
        s = mapstore.light(full)
        if self.tiles is not None:  # it joins the window (it is under the aircraft) and the map's tiles
            self.tiles.add(record, s)
        known = next((i for i, r in enumerate(self.manifest.submaps) if r.id == s.id), None)
        if known is None:
            self.manifest.submaps.append(record)
        else:
            self.manifest.submaps[known] = record
        held = next((i for i, old in enumerate(self.submaps) if old.id == s.id), None)
        if held is None:
            self.submaps.append(s)
            self._records.append(record)
        else:
            self.submaps[held], self._records[held] = s, record
            self.recogniser.remove(s.id)
            self.verifier.remove(s.id)
            self.own_matches.remove(s.id)
            self.models.pop(s.id, None)
        add_submap(self.recogniser, self.config.search.method, s)
        self.own_matches.add(s.features, len(s.track), s.id)
        rows = self.own_matches.rows()  # their buffer may have moved: every sub-map's frames share the new one
        for submap, frames in self.verifier.frames.items():
            frames.features = rows[submap]
        self._verify_with(record, s, rows)
        self._derive()
        self._grown = True
        self.revision += 1

    def _derive(self) -> None:
        """What is computed from the sub-maps held, on opening and after each one taken in."""
        self._frame_submap = np.concatenate([[s.id] * len(s.positions) for s in self.submaps])
        self.calibration = self.own_matches.calibration()
        self.footprints = outside.Footprints.of(self.submaps)  # None for maps without camera poses
        self.typical = confidence.typical_scale(self.verifier)  # metres per keypoint pixel and height, for sigma_m
        # the map's own georeferencing error, for sigma_m (each sub-map's share kept: a sub-map taken in adds its own)
        self.map_error = confidence.map_error(self.verifier, self._map_error_parts)
        self._everywhere = np.concatenate([s.track for s in self.submaps])  # every training frame, for sigma_m

    def _weak_inliers(self) -> int:
        """`outside.weak_inliers` of the sub-maps held, from their own false registrations, measured once when first
        needed (0.1–0.8 s here). A map growing in flight keeps the rule before (`WEAK_INLIERS`): measured in the
        live loop it stalled a frame for 0.8 s (`bench_live.py`, 270 frames)."""
        if self._grown:
            return outside.WEAK_INLIERS - 1
        if self._weak is None:
            level = float("nan")
            if self.footprints is not None:
                frames = [self.verifier.frames.get(s.id) for s in self.submaps]
                keypoints = [f.keypoints[i] if f is not None else None
                             for s, f in zip(self.submaps, frames) for i in range(len(s.track))]
                level = outside.false_inliers(self.footprints, keypoints, self.registrar)
            self._weak = outside.weak_inliers(level)
        return self._weak

    def _verify_with(self, record: mapstore.SubmapRecord, s: mapstore.Submap, rows: dict[int, np.ndarray]) -> None:
        """A sub-map's frames join the verifier (maps learnt with keypoints, when refining), its keypoints read
        when first registered to; their normalised features are the map's own matches' (one copy in memory)."""
        if "pose_fixed" in s.refine:
            self._fixed[s.id] = s.refine["pose_fixed"]
        if self.refine and "factors" in s.refine:
            factors = s.refine["factors"][:, 0] + 1j * s.refine["factors"][:, 1]
            self.verifier.add(s.id, s.features[s.keyframes], rows[s.id],
                              LazyKeypoints(self._held, record, s.refine["size"]), factors, s.track,
                              camera.unpack(s.refine), s.rotations, normalised=True)

    def _record(self, submap: int) -> mapstore.SubmapRecord:
        return next(r for r in self.manifest.submaps if r.id == submap)

    def holds(self, record: mapstore.SubmapRecord) -> bool:
        """Whether the map in memory already has this sub-map at this revision or a later one."""
        return any(r.id == record.id and r.revision >= record.revision for r in self.manifest.submaps)

    def _rendered(self, verified) -> bool:
        """Whether the verified candidate is a view rendered from a raster (exact pose, no flight's height)."""
        fixed = self._fixed.get(verified.submap)
        return fixed is not None and bool(fixed[verified.frame])

    def _height(self, verified: Verified, learnt: float) -> float:
        """A registered frame's height (ENU up): the estimator's (`learnt`, from the flight's GPS heights) or the
        PnP pose's, as `estimator.height` says. "auto": the pose's where it is outside the heights the sub-map
        learnt (`registration.camera.learnt_heights`) by more than its own 2-σ (`HEIGHT_SIGMAS` × its formal vertical
        σ × `HEIGHT_FORMAL_K`): the query flies a height the estimator never learnt and cannot place; else the learnt
        one (Brighton's PnP heights are ~1 m off where the SVRs' are 0.1 m). A prior map's rendered view (`skyloc.sim.prior`) learnt no flight's
        height: there the pose's is taken whatever the setting."""
        pose, rule = verified.pose, self.config.estimator.height
        if pose is None or (rule == "learnt" and not self._rendered(verified)):
            return learnt
        frames = self.verifier.frames[verified.submap]
        if rule == "auto" and not self._rendered(verified) and frames.poses is not None:
            low, high = camera.learnt_heights(frames.poses, frames.track)
            margin = HEIGHT_SIGMAS * HEIGHT_FORMAL_K * pose.sigma_up_m
            if not np.isfinite(margin) or low - margin <= pose.centre[2] <= high + margin:
                return learnt
        return float(pose.centre[2])

    def localise(self, image: np.ndarray, weigh=None, *, hint: Hint | None = None,
                 near: tuple[np.ndarray, float] | None = None) -> Estimate:
        """Position of one RGB image (H, W, 3) uint8.

        `weigh(owners, distances)` may re-score the keyframe distances of the sub-map search (the sequence
        filter's prior, `skyloc.search.sequence`); the nearest keyframe after re-scoring picks the sub-map.
        `hint`: the aircraft's altitude (the map's GPS datum) and heading, when known: the query is scaled and
        turned to each candidate frame before registration (`skyloc.search.verify`).
        `near`: the filter's predicted east/north and its 1-σ metres, where it has a track: a map opened by area
        searches the sub-maps around it (`_follow`); None: the whole map's keyframes pick where.
        """
        if self.inputs == "keypoints":
            return self._relocalise(image)
        t0 = time.perf_counter()
        searching = self.scope == "submap"
        description = self.describer.describe(image, histogram=searching and needs_histogram(self.config.search.method))
        inputs = description.thumbnail[None] if self.inputs == "thumbnails" else description.feature
        t1 = time.perf_counter()
        if self.tiles is not None:
            self._follow(near, description.feature)
        t_window = time.perf_counter()
        submap, score = None, float("nan")
        if searching:
            match = self.recogniser.search(description.histogram, description.feature, weigh)
            submap, score = match.submap, match.distance
        t2 = time.perf_counter()
        verified, candidates = None, None
        if self.refine and self.verifier.frames:  # the sub-map the image geometrically agrees with
            hint = hint or Hint()
            up = hint.alt - self.manifest.anchor.alt if hint.has_alt else float("nan")  # ENU up, near the anchor
            candidates = self.verifier.candidates(description.feature)  # (searched once: the fallback reads them too)
            verified = self.verifier.verify(None, description.feature, image,  # the query detected as needed
                                            up, hint.heading_deg, hint.alt_assumed, hint.attitude_rad, candidates)
            if verified is not None and self.scope == "submap":
                submap = verified.submap
        t3 = time.perf_counter()
        model = self.models[submap] if searching else self.global_model  # (read from its file on first use: estimate)
        klass = None
        if isinstance(model, NearestModel):
            index = int(model.nearest(description.feature)[0])
            enu, submap = model.positions[index], int(self._frame_submap[index])
        else:
            enu = model.predict(inputs)[0]
            if hasattr(model, "classify"):  # what topological accuracy is judged on, whatever placed x and y
                klass = int(model.classify(inputs)[0])
        if verified is not None:  # east/north from registration, the height as `estimator.height` says
            enu = np.array([verified.en[0], verified.en[1], self._height(verified, float(enu[2]))])
        t4 = time.perf_counter()
        lat, lon, alt = self.manifest.anchor.to_geodetic(enu)
        ms = {"describe": (t1 - t0) * 1e3, "search": (t2 - t_window) * 1e3, "estimate": (t4 - t3) * 1e3,
              "refine": (t3 - t2) * 1e3}
        if self.tiles is not None:  # moving the window: reading its sub-maps, its own matches
            ms["window"] = (t_window - t1) * 1e3
        ms["total"] = sum(ms.values())
        nearest = self.own_matches.nearest(description.feature)
        match = outside.confidence(nearest, self.calibration)
        overlap = None
        if self.footprints is not None:
            up = verified.pose.centre[2] if verified is not None and verified.pose is not None else enu[2]
            overlap = self.footprints.overlap(enu[:2], float(up))
        inliers = 0 if verified is None else verified.inliers
        weak = self._weak_inliers() if inliers and nearest > self.calibration.worst else outside.WEAK_INLIERS - 1
        outside_map = outside.is_outside(overlap, inliers, nearest, self.calibration, weak)
        if verified is None:
            if self.config.estimator.fallback == "candidates" and self.refine and self.verifier.frames:
                enu = fallback.candidates_median(self.verifier, description.feature, enu, candidates)
                lat, lon, alt = self.manifest.anchor.to_geodetic(enu)
            terms = self._search_terms(description.feature, enu, submap, candidates)
            terms.update(nearest=nearest, overlap=float("nan") if overlap is None else overlap)
            sigma = confidence.sigma_m(terms, self.config.confidence, False, outside_map)
            return Estimate(enu, float(lat), float(lon), float(alt), submap, score, ms, False, match, outside_map,
                            klass=klass, sigma_m=sigma, evidence=terms)
        terms = confidence.registered_terms(verified, self.verifier, self.typical, self.map_error)
        terms.update(nearest=nearest, overlap=float("nan") if overlap is None else overlap)
        if outside_map:  # a chance registration: its σ at least an unregistered frame's outside the map
            terms.update(self._search_terms(description.feature, enu, submap, candidates))
        return Estimate(enu, float(lat), float(lon), float(alt), submap, score, ms, True, match, outside_map,
                        verified.heading_deg, verified.inliers, klass,
                        confidence.sigma_m(terms, self.config.confidence, True, outside_map), terms)

    def _search_terms(self, feature: np.ndarray, enu: np.ndarray, submap: int, candidates: list | None) -> dict:
        """`confidence.unregistered_terms` of an estimate at `enu` (the searched sub-map's track where the map holds
        no keypoints)."""
        track = next((s.track for s in self.submaps if s.id == submap), self.submaps[0].track)
        return confidence.unregistered_terms(self.verifier, feature, enu, track, self._everywhere, candidates)

    def _relocalise(self, image: np.ndarray) -> Estimate:
        """Keypoint estimators (ORB relocalisation): no CNN; a NaN position where the image is not relocalised."""
        t0 = time.perf_counter()
        query = register.detect(image, self.config.estimator.refine_features)
        t1 = time.perf_counter()
        enu = self.global_model.predict([query])[0]
        t2 = time.perf_counter()
        lat, lon, alt = self.manifest.anchor.to_geodetic(enu) if np.isfinite(enu).all() else (np.nan,) * 3
        ms = {"describe": (t1 - t0) * 1e3, "search": 0.0, "estimate": (t2 - t1) * 1e3, "refine": 0.0}
        ms["total"] = sum(ms.values())
        return Estimate(enu, float(lat), float(lon), float(alt), None, float("nan"), ms)

    def localise_file(self, path: Path, hint: Hint | None = None) -> Estimate:
        t0 = time.perf_counter()
        keypoints = self.refine or self.inputs == "keypoints"
        image = self.describer.load(Path(path), self.config.estimator.refine_image_px if keypoints else 0)
        load_ms = (time.perf_counter() - t0) * 1e3
        estimate = self.localise(image, hint=hint)
        estimate.ms["load"] = load_ms
        estimate.ms["total"] += load_ms
        return estimate
