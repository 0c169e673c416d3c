"""A single image → its position: describe once, find the sub-map, estimate x, y, z in that sub-map's model."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from skyloc import mapstore, register
from skyloc.config import Config
from skyloc.describe import Describer, make_describer
from skyloc.descriptor import normalise
from skyloc.errors import SkylocError
from skyloc.estimators import Model, NearestModel, make_estimator
from skyloc.search import make_search, needs_histogram, outside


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
    outside_map: bool = False  # the best match is worse than any of the map's own training frames' ever was


class Localiser:
    """Holds a map in memory (models are small) and localises images one at a time."""

    def __init__(self, map_dir: Path, describer: Describer | None = None, search: str | None = None) -> None:
        self.map_dir = Path(map_dir)
        self.manifest = mapstore.read_manifest(self.map_dir)
        if not self.manifest.submaps:
            raise SkylocError(f"{map_dir}: map has no sub-maps yet")
        self.config = Config.from_dict(self.manifest.config, where=str(self.map_dir / mapstore.MANIFEST))
        if search is not None:
            self.config.search.method = search
            self.config.validate()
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
        self.submaps = [mapstore.load_submap(self.map_dir, r) for r in self.manifest.submaps]
        self.recogniser = make_search(self.config.search.method)
        self.models: dict[int, Model] = {}
        for s in self.submaps:
            self.recogniser.add(s.id, s.keyframe_histograms, s.features[s.keyframes])
            if self.scope == "submap":
                self.models[s.id] = estimator.load(s.model)
        self.refine = self.config.estimator.refine
        self.registration = {s.id: (*register.unpack(s.refine), normalise(s.features), s.track)
                             for s in self.submaps if self.refine}
        self.global_model: Model | None = None
        if self.scope == "map":
            self.global_model = estimator.load(mapstore.load_global_model(self.map_dir, self.manifest))
        self._frame_submap = np.concatenate([[s.id] * len(s.positions) for s in self.submaps])
        self.own_matches = outside.OwnMatches(self.submaps[0].features.shape[1])  # for confidence and outside_map
        for s in self.submaps:
            self.own_matches.add(s.features, len(s.track))
        self.calibration = self.own_matches.calibration()

    def add_submap(self, record: mapstore.SubmapRecord) -> None:
        """Take in a sub-map closed since the map was opened (live learning); per-sub-map estimators only."""
        s = mapstore.load_submap(self.map_dir, record)
        self.submaps.append(s)
        self.recogniser.add(s.id, s.keyframe_histograms, s.features[s.keyframes])
        if self.scope == "submap":
            self.models[s.id] = make_estimator(self.config.estimator).load(s.model)
        if self.refine:
            self.registration[s.id] = (*register.unpack(s.refine), normalise(s.features), s.track)
        self._frame_submap = np.concatenate([self._frame_submap, [s.id] * len(s.positions)])
        self.own_matches.add(s.features, len(s.track))
        self.calibration = self.own_matches.calibration()

    def localise(self, image: np.ndarray, weigh=None) -> Estimate:
        """Position of one RGB image (H, W, 3) uint8.

        `weigh(owners, distances)` may re-score the keyframe distances of the sub-map search (the sequence
        filter's prior, `skyloc.search.sequence`); the nearest keyframe after re-scoring picks the sub-map.
        """
        if self.inputs == "keypoints":
            return self._relocalise(image)
        t0 = time.perf_counter()
        searching = self.scope == "submap"
        description = self.describer.describe(image, histogram=searching and needs_histogram(self.config.search.method))
        inputs = description.thumbnail[None] if self.inputs == "thumbnails" else description.feature
        t1 = time.perf_counter()
        submap, score = None, float("nan")
        if searching:
            match = self.recogniser.search(description.histogram, description.feature, weigh)
            submap, score = match.submap, match.distance
            model = self.models[submap]
        else:
            model = self.global_model
        t2 = time.perf_counter()
        if isinstance(model, NearestModel):
            index = int(model.nearest(description.feature)[0])
            enu, submap = model.positions[index], int(self._frame_submap[index])
        else:
            enu = model.predict(inputs)[0]
        t3 = time.perf_counter()
        refined = None
        if self.refine and submap is not None:
            refined = self._register(image, submap, description.feature)
            if refined is not None:
                enu = np.array([refined[0], refined[1], enu[2]])
        t4 = time.perf_counter()
        lat, lon, alt = self.manifest.anchor.to_geodetic(enu)
        ms = {"describe": (t1 - t0) * 1e3, "search": (t2 - t1) * 1e3, "estimate": (t3 - t2) * 1e3,
              "refine": (t4 - t3) * 1e3}
        ms["total"] = sum(ms.values())
        nearest = self.own_matches.nearest(description.feature)
        return Estimate(enu, float(lat), float(lon), float(alt), submap, score, ms, refined is not None,
                        outside.confidence(nearest, self.calibration), nearest > self.calibration.worst)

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

    def _register(self, image: np.ndarray, submap: int, feature: np.ndarray) -> np.ndarray | None:
        """East, north from registering the image to the sub-map's frame most like it, or None."""
        keypoints, factors, features, track = self.registration[submap]
        frame = int(np.argmax(features @ normalise(feature))) % len(track)  # samples are rotation-major
        query = register.detect(image, self.config.estimator.refine_features)
        return register.refine(query, keypoints[frame], factors[frame], track[frame])

    def localise_file(self, path: Path) -> Estimate:
        t0 = time.perf_counter()
        keypoints = self.refine or self.inputs == "keypoints"
        image = self.describer.load(Path(path), self.config.estimator.refine_image_px if keypoints else 0)
        load_ms = (time.perf_counter() - t0) * 1e3
        estimate = self.localise(image)
        estimate.ms["load"] = load_ms
        estimate.ms["total"] += load_ms
        return estimate
