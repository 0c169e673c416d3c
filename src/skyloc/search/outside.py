"""Is a query on the mapped ground at all? Where its registration puts its footprint, else its best CNN match.

`outside_map` means "this frame is not over ground the map holds": less than a quarter of its ground footprint
lies within the footprints of the training frames (`Footprints`: discs of each frame's ground area, from the
fitted camera poses; `skyloc.evaluate` measures the truth the same way at the true position). A registered
query's footprint is drawn at its estimated position and height, so where the registration is right the flag is
the truth. A query that registers nowhere (or a map learnt without camera poses, or a weak registration whose CNN
match disagrees: a false one, as a textured field of another place gives; weak as the map's own distant frames
measure it, `weak_inliers`) is outside when its best CNN match is worse than any of the map's own frames' ever was
(below). Measured on the robustness
benchmark: the CNN rule alone flagged registered frames over mapped ground (72 % of the thermal m2ea flight,
all of a dusk return); at the map's typical own match instead of its worst, it flagged the unregistered frames
of Seneca's and Brighton's mapped lines too (`docs/confidence.md`).

A query's match is its cosine distance to the nearest training sample of the map (any frame, any learnt
rotation). Calibration (per map, from the stored training features, kept up to date as sub-maps join): every
training sample's distance to the nearest sample of *another* frame of the map is a match the map's own ground
gave. A query whose best match is worse than the worst of them (`worst`) matches
worse than any frame of the map ever did: `outside_map`. `confidence` falls linearly from 1 at the map's typical
own match (the median) to 0 at `worst`. Measured on the CNN feature, whichever sub-map search is configured.

Adding a sub-map costs O(its samples × map samples); computing a whole map's calibration from scratch would be
O(map samples²) (seconds for a long flight), so `open_own_matches` keeps each sample's best match in
MAP/outside.npz (written atomically, keyed by the sub-maps' ids and hashes) and computes only what it lacks.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skyloc import mapstore
from skyloc.descriptor import normalise
from skyloc.errors import SkylocError
from skyloc.registration.register import MIN_INLIERS, Keypoints, Registrar

CACHE = "outside.npz"  # in the map folder: each sample's best match, for the sub-maps it names
CACHE_VERSION = 2  # 2: with the sub-map of each sample's best match


@dataclass(frozen=True)
class Calibration:
    typical: float  # median over training samples of the distance to the nearest sample of another frame
    worst: float  # the largest such distance: beyond it a query is outside the map
    n: int  # training samples it was computed from


class OwnMatches:
    """The map's training samples (normalised features) and each one's best match among the other frames."""

    def __init__(self, dim: int) -> None:
        self._features = np.zeros((0, dim), np.float32)  # grown by doubling: adding stays O(new samples × map)
        self.n = 0
        self.frame = np.zeros(0, np.int64)  # which frame each sample is (a frame has one sample per rotation)
        self.owner = np.zeros(0, np.int64)  # which sub-map each sample is in
        self.best = np.zeros(0, np.float32)
        self.best_owner = np.zeros(0, np.int64)  # the sub-map of each sample's best match
        self._frames = 0

    @property
    def features(self) -> np.ndarray:
        return self._features[:self.n]

    def _append(self, parts: list[tuple[np.ndarray, int, int]], best: np.ndarray, best_owner: np.ndarray) -> None:
        """Sub-maps' samples, each part (normalised features rotation-major, its frames, its sub-map), with the
        best matches of all their samples in that order."""
        rows = sum(len(f) for f, _, _ in parts)
        if self.n + rows > len(self._features):
            grown = np.zeros((max(2 * len(self._features), self.n + rows, 64), self._features.shape[1]), np.float32)
            grown[:self.n] = self.features
            self._features = grown
        frames, owners = [self.frame], [self.owner]
        for f, n_frames, submap in parts:
            self._features[self.n:self.n + len(f)] = f
            self.n += len(f)
            frames.append(self._frames + np.arange(len(f)) % max(n_frames, 1))
            owners.append(np.full(len(f), submap, np.int64))
            self._frames += n_frames
        self.frame, self.owner = np.concatenate(frames), np.concatenate(owners)
        self.best = np.concatenate([self.best, best]).astype(np.float32)
        self.best_owner = np.concatenate([self.best_owner, best_owner]).astype(np.int64)

    def add(self, features: np.ndarray, n_frames: int, submap: int = -1) -> None:
        """One sub-map's samples (rotation-major, `n_frames` frames): O(samples × map samples) to update."""
        f = normalise(features)
        frame = np.arange(len(f)) % max(n_frames, 1)
        within = np.clip(1.0 - f @ f.T, 0.0, 2.0)
        within[frame[:, None] == frame[None, :]] = np.inf
        best = within.min(1) if len(f) else np.zeros(0, np.float32)
        best_owner = np.full(len(f), submap, np.int64)
        if self.n and len(f):
            cross = np.clip(1.0 - f @ self.features.T, 0.0, 2.0)
            nearer = cross.min(1) < best
            best_owner[nearer] = self.owner[cross.argmin(1)[nearer]]
            best = np.minimum(best, cross.min(1))
            taken = cross.min(0) < self.best
            self.best_owner[taken] = submap
            self.best = np.minimum(self.best, cross.min(0))
        self._append([(f, n_frames, submap)], best, best_owner)

    def restore(self, parts: list[tuple[np.ndarray, int, int]], best: np.ndarray, best_owner: np.ndarray) -> None:
        """Sub-maps' samples with their best matches known (`open_own_matches`), each part (features, frames,
        sub-map): no comparison made."""
        self._append([(normalise(f), n, submap) for f, n, submap in parts], best, best_owner)

    def remove(self, submap: int) -> None:
        """Drop a sub-map's samples (a cell's sub-map refitted: it is added again); the samples whose best
        match was among them find theirs again: O(those × map samples)."""
        keep = self.owner != submap
        self._features, self.n = self.features[keep], int(keep.sum())
        self.frame, self.owner = self.frame[keep], self.owner[keep]
        self.best, self.best_owner = self.best[keep], self.best_owner[keep]
        lost = np.flatnonzero(self.best_owner == submap)
        if len(lost):
            d = np.clip(1.0 - self.features[lost] @ self.features.T, 0.0, 2.0)
            d[self.frame[lost][:, None] == self.frame[None, :]] = np.inf
            self.best[lost] = d.min(1)
            self.best_owner[lost] = self.owner[d.argmin(1)]

    def rows(self) -> dict[int, np.ndarray]:
        """Each sub-map's normalised features as held here (views: a sub-map's samples are contiguous), to share
        rather than copy; taken again after adding or removing a sub-map (either may reallocate)."""
        owners, starts, counts = np.unique(self.owner, return_index=True, return_counts=True)
        return {int(o): self._features[a:a + n] for o, a, n in zip(owners.tolist(), starts.tolist(), counts.tolist())}

    def nearest(self, feature: np.ndarray) -> float:
        """A query's match: 1 − cosine to the nearest training sample."""
        return float(np.clip(1.0 - (self.features @ normalise(feature)).max(), 0.0, 2.0)) if self.n else 2.0

    def calibration(self) -> Calibration:
        finite = self.best[np.isfinite(self.best)]
        if len(finite) == 0:  # a map of one frame: nothing to compare with
            return Calibration(0.0, float("inf"), 0)
        return Calibration(float(np.median(finite)), float(finite.max()), len(finite))


def open_own_matches(map_dir: Path, records: list[mapstore.SubmapRecord],
                     submaps: list[mapstore.Submap]) -> OwnMatches:
    """The map's own matches: the best matches stored in MAP/outside.npz for the leading sub-maps it covers
    (same ids and hashes, in order), computed for the others, and the file rewritten when any was computed
    (best effort: a read-only map is calibrated again at the next opening)."""
    own = OwnMatches(submaps[0].features.shape[1])
    stored = _read_cache(Path(map_dir) / CACHE)
    covered, start = 0, 0
    if stored is not None:
        for record, s, count in zip(records, submaps, stored["counts"]):
            if (record.id, record.sha256, len(s.features)) != (stored["ids"][covered], stored["sha256"][covered],
                                                              count):
                break
            covered, start = covered + 1, start + count
        own.restore([(s.features, len(s.track), s.id) for s in submaps[:covered]], stored["best"][:start],
                    stored["best_owner"][:start])
    for s in submaps[covered:]:
        own.add(s.features, len(s.track), s.id)
    if covered < len(submaps):
        arrays = {"version": np.array(CACHE_VERSION), "ids": np.array([r.id for r in records], np.int64),
                  "sha256": np.array([r.sha256 for r in records]), "best": own.best, "best_owner": own.best_owner,
                  "counts": np.array([len(s.features) for s in submaps], np.int64)}
        with contextlib.suppress(OSError):
            mapstore.atomic_write(Path(map_dir) / CACHE, mapstore.npz_bytes(arrays))
    return own


def _read_cache(path: Path) -> dict[str, np.ndarray] | None:
    """MAP/outside.npz, or None when it is missing, unreadable, of another version or inconsistent."""
    if not path.exists():
        return None
    try:
        a = mapstore.read_npz(path)
        if int(a["version"]) != CACHE_VERSION or not len(a["ids"]) == len(a["sha256"]) == len(a["counts"]) \
                or not int(a["counts"].sum()) == len(a["best"]) == len(a["best_owner"]):
            return None
        return a
    except (SkylocError, KeyError, ValueError, TypeError):
        return None


OVERLAP = 0.25  # a footprint less than a quarter of which training frames saw is outside the map (registration
# needs about that much ground in common)
WEAK_INLIERS = 2 * MIN_INLIERS  # a registration this close to RANSAC's minimum is the likeliest to be false, where
# the map cannot say what a false one reaches on its ground (`weak_inliers`)
FALSE_PAIRS = 200  # pairs of the map's own frames that see different ground, registered to measure that
DRAW_BATCH = 65536  # … drawn at random this many at a time (`apart_pairs`)
DRAW_ROUNDS = 20  # … at most this many × n² draws (each pair of n frames drawn ~40 times: none missed) …
MAX_DRAWS = 1 << 24  # … and at most this many (~1 s; all pairs seen up to ~900 frames, larger maps have more apart)


@dataclass
class Footprints:
    """The training frames' ground footprints as discs of equal area: centres (m, 2) ENU, radii (m,) metres,
    the ground height under each (m,) and each disc's radius per metre of height (its camera's field of view)."""

    centres: np.ndarray
    radii: np.ndarray
    ground: np.ndarray
    per_height: np.ndarray

    @classmethod
    def of(cls, submaps: list[mapstore.Submap]) -> Footprints | None:
        """From the sub-maps' camera poses and keypoint image sizes (`refine.size`); None when one has no poses."""
        from skyloc.registration import camera

        parts = []
        for s in submaps:
            poses = camera.unpack(s.refine) if s.refine else None
            if poses is None or not np.isfinite(poses.ground_z):
                return None
            size = s.refine["size"]  # (w, h) of each frame's keypoint image
            aspect = size[:, 1] / size[:, 0]
            per_height = np.sqrt(aspect / np.pi) / poses.focal  # disc of the footprint's area, per metre of height
            height = np.maximum(s.track[:, 2] - poses.ground_z, 1e-3)
            parts.append((s.track[:, :2], height * per_height, np.full(len(s.track), poses.ground_z), per_height))
        if not parts:
            return None
        return cls(*(np.concatenate([p[k] for p in parts]) for k in range(4)))

    def overlap(self, en: np.ndarray, up: float, samples: int = 7) -> float:
        """Share of the footprint of a camera at east/north `en`, height `up` (ENU) within some training
        footprint; the camera is taken to be the nearest training frame's, over that frame's ground."""
        en = np.asarray(en, float)[:2]
        if not np.isfinite(en).all() or not np.isfinite(up):
            return float("nan")
        nearest = int(np.argmin(np.linalg.norm(self.centres - en, axis=1)))
        radius = max(up - self.ground[nearest], 1e-3) * self.per_height[nearest]
        points = en + radius * _unit_disc(samples)
        inside = (np.linalg.norm(points[:, None] - self.centres[None], axis=2) <= self.radii[None]).any(axis=1)
        return float(inside.mean())


def _unit_disc(samples: int) -> np.ndarray:
    """Evenly spread points in the unit disc (a `samples` × `samples` grid's points inside it)."""
    u = (np.arange(samples) + 0.5) / samples * 2 - 1
    return np.array([(a, b) for a in u for b in u if a * a + b * b <= 1.0])


def apart_pairs(footprints: Footprints, known: np.ndarray, pairs: int = FALSE_PAIRS, seed: int = 0) -> np.ndarray:
    """Up to `pairs` distinct pairs (i, j), i < j, of the frames `known` (bool, one per footprint) whose footprints
    lie apart, a uniform random choice (seeded): pairs of known frames drawn at random, those apart kept in the
    order drawn. O(`DRAW_BATCH`) memory whatever the map's size (an n × n matrix was over 1 GB on a 13,000-view
    prior); on a map with fewer than `pairs` such pairs the draws (`DRAW_ROUNDS`, `MAX_DRAWS`) find all of them
    up to ~900 frames. (k, 2) ints."""
    index = np.flatnonzero(known)
    n = len(index)
    rng = np.random.default_rng(seed)
    chosen: dict[tuple[int, int], None] = {}  # insertion-ordered: the order drawn
    draws = min(DRAW_ROUNDS * n * n, MAX_DRAWS)
    while n >= 2 and len(chosen) < pairs and draws > 0:
        a, b = rng.integers(n, size=(2, min(DRAW_BATCH, draws)))
        draws -= DRAW_BATCH
        i, j = index[np.minimum(a, b)], index[np.maximum(a, b)]
        gap = np.linalg.norm(footprints.centres[i] - footprints.centres[j], axis=1)
        keep = (i != j) & (gap > footprints.radii[i] + footprints.radii[j])
        for pair in zip(i[keep].tolist(), j[keep].tolist()):
            chosen.setdefault(pair)
            if len(chosen) == pairs:
                break
    return np.array(list(chosen), np.int64).reshape(-1, 2)


def false_inliers(footprints: Footprints, keypoints: list[Keypoints | None], registrar: Registrar,
                  pairs: int = FALSE_PAIRS) -> float:
    """The most inliers of a registration between two of the map's training frames whose footprints lie apart
    (`keypoints[i]`: frame i of `footprints`, None where it has none): what a false registration reaches on this
    map's ground, from up to `pairs` such pairs drawn at random (`apart_pairs`); 0 when none registers, NaN without
    pairs. The synthetic texture of `tests/test_sequence.py` gives 21 inliers; the benchmark's maps none (m2ea,
    m3t, Brighton, Seneca, Callas, the world, NAIP), but 15 on the map Callas learnt with 3 m of GPS noise
    (`benchmarks/false_level.py`)."""
    chosen = apart_pairs(footprints, np.array([k is not None for k in keypoints]), pairs)
    if not len(chosen):
        return float("nan")
    found = [registrar.register(keypoints[a], keypoints[b]) for a, b in chosen.tolist()]
    return float(max((r.inliers for r in found if r is not None), default=0))


def weak_inliers(false_level: float) -> int:
    """A registration with at most this many inliers is weak (`is_outside`): twice the most a false one reached
    between the map's own frames (the pairs drawn are not all there are), and no less than RANSAC's minimum;
    `WEAK_INLIERS` − 1 where the map could not measure it."""
    return WEAK_INLIERS - 1 if not np.isfinite(false_level) else max(MIN_INLIERS, int(2 * false_level))


def is_outside(overlap: float | None, inliers: int, nearest: float, calibration: Calibration,
               weak: int = WEAK_INLIERS - 1) -> bool:
    """The flag (module docstring): the footprint's overlap where a registration (`inliers` > 0) placed it, else
    the CNN match; a registration of at most `weak` inliers (`weak_inliers`) whose CNN match is worse than the
    map's worst is taken for a false one (the CNN rule decides)."""
    cnn = nearest > calibration.worst
    if inliers > 0 and overlap is not None and np.isfinite(overlap) and not (inliers <= weak and cnn):
        return overlap < OVERLAP
    return cnn


def confidence(distance: float, calibration: Calibration) -> float:
    """1 for a match as good as the map's typical own match, falling to 0 at its worst; 0.5 when the map has no
    frame to calibrate on (a single frame)."""
    if not np.isfinite(distance):
        return 0.0
    if not np.isfinite(calibration.worst):
        return 0.5
    span = max(calibration.worst - calibration.typical, 1e-6)
    return float(np.clip((calibration.worst - distance) / span, 0.0, 1.0))
