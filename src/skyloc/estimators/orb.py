"""ORB relocalisation baseline, in the spirit of ORB-SLAM2's: a bag of binary words over the training frames'
ORB keypoints, the best candidates verified geometrically, or "not relocalised".

ORB-SLAM2 relocalises a lost camera by querying its DBoW2 keyframe database with the frame's ORB words, matching
the candidates' features and solving PnP with RANSAC. Here, with no 3-D map points, the geometric check is a
RANSAC homography between the query's and a candidate's keypoints (the ground seen from above is close to a
plane); the query is placed at the GPS position of the candidate with most inliers. A query with no candidate
holding `MIN_INLIERS` inliers is not relocalised: its row is NaN, and `evaluate` counts it as a "break" (the
papers' word for ORB-SLAM2 losing track).

The vocabulary is learnt on the map's own descriptors by binary k-medians (Hamming assignment, bit-wise
majority), as DBoW2 builds its tree, but flat: a map here holds hundreds of frames, not millions. Words are
weighted by tf-idf.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from skyloc.registration import packing
from skyloc.registration.register import Keypoints

WORDS = 500  # vocabulary size
VOCABULARY_SAMPLE = 20_000  # descriptors the vocabulary is learnt on
VOCABULARY_ROUNDS = 5  # k-medians iterations
CANDIDATES = 5  # frames most similar by bag of words that are verified geometrically
RATIO = 0.8  # Lowe's ratio test on the two nearest descriptors
MIN_INLIERS = 20  # homography inliers for a relocalisation
RANSAC_PX = 5.0


def _bits(descriptors: np.ndarray) -> np.ndarray:
    return np.unpackbits(np.asarray(descriptors, np.uint8), axis=1)


def _words(descriptors: np.ndarray, vocabulary: np.ndarray) -> np.ndarray:
    """The nearest word (Hamming) of each descriptor."""
    if len(descriptors) == 0:
        return np.zeros(0, int)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING).match(np.ascontiguousarray(descriptors), vocabulary)
    words = np.zeros(len(descriptors), int)
    words[[m.queryIdx for m in matches]] = [m.trainIdx for m in matches]
    return words


def learn_vocabulary(descriptors: np.ndarray, words: int = WORDS, seed: int = 0) -> np.ndarray:
    """Binary k-medians: `words` centres drawn from the descriptors, then each the bit-wise majority of the
    descriptors nearest to it (Hamming), VOCABULARY_ROUNDS times."""
    rng = np.random.default_rng(seed)
    sample = descriptors[rng.permutation(len(descriptors))[:VOCABULARY_SAMPLE]]
    distinct = np.unique(sample, axis=0)
    vocabulary = distinct[rng.choice(len(distinct), min(words, len(distinct)), replace=False)]
    bits = _bits(sample).astype(np.int32)
    for _ in range(VOCABULARY_ROUNDS):
        nearest = _words(sample, vocabulary)
        counts = np.bincount(nearest, minlength=len(vocabulary))
        ones = np.zeros((len(vocabulary), bits.shape[1]), np.int32)
        np.add.at(ones, nearest, bits)
        used = counts > 0  # a centre nothing is nearest to keeps its bits
        vocabulary[used] = np.packbits(2 * ones[used] > counts[used, None], axis=1)
    return vocabulary


def _histograms(keypoints: list[Keypoints], vocabulary: np.ndarray) -> np.ndarray:
    """Term frequencies (N, WORDS) of each frame's words."""
    tf = np.zeros((len(keypoints), len(vocabulary)), np.float32)
    for i, k in enumerate(keypoints):
        words = _words(k.descriptors, vocabulary)
        if len(words):
            tf[i] = np.bincount(words, minlength=len(vocabulary)) / len(words)
    return tf


def _unit(rows: np.ndarray) -> np.ndarray:
    return rows / np.maximum(np.linalg.norm(rows, axis=1, keepdims=True), 1e-12)


def inliers(query: Keypoints, reference: Keypoints) -> int:
    """RANSAC homography inliers between two frames' ratio-tested ORB matches (0 when too few to try)."""
    if len(query.xy) < MIN_INLIERS or len(reference.xy) < MIN_INLIERS:
        return 0
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(query.descriptors, reference.descriptors, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < RATIO * p[1].distance]
    if len(good) < MIN_INLIERS:
        return 0
    a = query.xy[[m.queryIdx for m in good]]
    b = reference.xy[[m.trainIdx for m in good]]
    H, mask = cv2.findHomography(a, b, cv2.RANSAC, RANSAC_PX)
    return 0 if H is None else int(mask.sum())


@dataclass
class OrbModel:
    """The training frames' keypoints and positions, the vocabulary and its tf-idf database."""

    keypoints: list[Keypoints]
    positions: np.ndarray  # (N, 3)
    vocabulary: np.ndarray  # (WORDS, 32) uint8
    idf: np.ndarray  # (WORDS,)
    database: np.ndarray  # (N, WORDS) unit tf-idf rows

    def relocalise(self, query: Keypoints) -> tuple[int, int] | None:
        """(training frame, inliers) of the best verified candidate, or None: not relocalised."""
        bow = _unit(_histograms([query], self.vocabulary) * self.idf)[0]
        candidates = np.argsort(-(self.database @ bow), kind="stable")[:CANDIDATES]
        scored = [(inliers(query, self.keypoints[i]), int(i)) for i in candidates]
        best_inliers, best = max(scored, key=lambda s: (s[0], -s[1]))
        return (best, best_inliers) if best_inliers >= MIN_INLIERS else None

    def predict(self, keypoints: list[Keypoints]) -> np.ndarray:
        """Positions (N, 3) of the frames relocalised to; NaN rows for those not relocalised."""
        out = np.full((len(keypoints), 3), np.nan)
        for row, query in enumerate(keypoints):
            found = self.relocalise(query)
            if found is not None:
                out[row] = self.positions[found[0]]
        return out

    def to_arrays(self) -> dict[str, np.ndarray]:
        packed = packing.pack(self.keypoints, np.full(len(self.keypoints), np.nan, complex))
        packed.pop("factors")
        return {**packed, "positions": self.positions, "vocabulary": self.vocabulary, "idf": self.idf,
                "database": self.database}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> OrbModel:
        o = a["offsets"]
        keypoints = [Keypoints(a["xy"][s:e], a["descriptors"][s:e], (int(w), int(h)))
                     for s, e, (w, h) in zip(o[:-1], o[1:], a["size"])]
        return cls(keypoints, np.asarray(a["positions"], float), np.asarray(a["vocabulary"], np.uint8),
                   np.asarray(a["idf"], np.float32), np.asarray(a["database"], np.float32))


def fit_orb(keypoints: list[Keypoints], positions: np.ndarray, seed: int = 0) -> OrbModel:
    """The vocabulary of the frames' descriptors, then each frame's tf-idf vector."""
    descriptors = np.concatenate([k.descriptors for k in keypoints])
    if len(descriptors) < 2:
        raise ValueError("ORB relocalisation needs keypoints in the training frames")
    vocabulary = learn_vocabulary(descriptors, WORDS, seed)
    tf = _histograms(keypoints, vocabulary)
    idf = np.log(len(keypoints) / np.maximum((tf > 0).sum(0), 1)).astype(np.float32)
    return OrbModel(list(keypoints), np.asarray(positions, float), vocabulary, idf, _unit(tf * idf))


@dataclass
class OrbEstimator:
    """One relocalisation database for the whole map, rebuilt at the end of each `learn`."""

    kind: str = "orb"
    scope: str = "map"
    inputs: str = "keypoints"

    def fit(self, keypoints: list[Keypoints], positions: np.ndarray) -> OrbModel:
        return fit_orb(keypoints, positions)

    def load(self, arrays: dict[str, np.ndarray]) -> OrbModel:
        return OrbModel.from_arrays(arrays)
