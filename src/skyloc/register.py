"""Registering the query image to a training frame (local features + RANSAC): position off the track, and heading.

The SVRs, like the nearest-frame baseline, can only place a frame on or between the positions they were
trained at: a return leg flown 20 m to the side of the outbound track is placed on the track. A nadir camera
at a steady height sees near-planar ground through a similarity transform, so matching the query to one
training frame gives the query's image centre in that frame's pixels, and the training frame's neighbours (whose
GPS is known) give that frame's pixel → east/north map (scale and rotation, one complex factor). Neither the
camera's intrinsics nor its height need to be known. The same transform's rotation turns the training frame's
image "up" (known in east/north from its factor) into the query's: the UAV's heading.

Features: ORB (default: fastest, 32 bytes a keypoint) or SIFT (128 bytes; OpenCV, no downloaded weights).
Matching: mutual nearest neighbours (cross-check) or Lowe's ratio test. Model: similarity (4 degrees of
freedom) or homography (8, for tilted views); either way the scale must stay near 1 (same camera, about the
same height), which rejects most chance registrations.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from skyloc.errors import SkylocError

if TYPE_CHECKING:
    from skyloc.config import EstimatorConfig

MIN_INLIERS = 15
SCALE_RANGE = (0.7, 1.4)  # query vs training frame: the same camera at about the same height
RATIO = 0.8  # Lowe's ratio test, when matching = "ratio"
METHODS = ("orb", "sift")  # AKAZE is not in opencv-python-headless 5.x
MATCHING = ("cross", "ratio")
MODELS = ("similarity", "homography")


@dataclass
class Keypoints:
    """Keypoints of one frame: positions (k, 2) in pixels of an image of `size` (w, h), descriptors (k, d) uint8
    (binary for ORB, SIFT's 128 values, which OpenCV saturates to 0–255 integers, stored losslessly)."""

    xy: np.ndarray
    descriptors: np.ndarray
    size: tuple[int, int]


@dataclass
class Registration:
    """A query registered to a training frame: the 2×3 (or 3×3) map from query to frame pixels and its inliers."""

    M: np.ndarray
    inliers: int


@dataclass(frozen=True)
class Registrar:
    """One choice of features, matching and model (see the module docstring)."""

    method: str = "orb"
    n_features: int = 1000
    matching: str = "cross"
    model: str = "similarity"

    def __post_init__(self) -> None:
        if self.method not in METHODS or self.matching not in MATCHING or self.model not in MODELS:
            raise SkylocError(f"registration: method must be one of {METHODS}, matching one of {MATCHING}, model "
                              f"one of {MODELS} (got {self.method!r}, {self.matching!r}, {self.model!r})")

    def detect(self, image: np.ndarray) -> Keypoints:
        """Keypoints of an RGB uint8 frame."""
        grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        detector = cv2.ORB_create(self.n_features) if self.method == "orb" else cv2.SIFT_create(self.n_features)
        points, descriptors = detector.detectAndCompute(grey, None)
        width = {"orb": 32, "sift": 128}[self.method]
        if descriptors is None:
            descriptors = np.zeros((0, width), np.uint8)
        xy = np.array([p.pt for p in points], np.float32).reshape(-1, 2)
        return Keypoints(xy, np.ascontiguousarray(descriptors).astype(np.uint8), (grey.shape[1], grey.shape[0]))

    def _matches(self, a: Keypoints, b: Keypoints) -> tuple[np.ndarray, np.ndarray]:
        binary = self.method != "sift"
        da, db = (a.descriptors, b.descriptors) if binary else (a.descriptors.astype(np.float32),
                                                                 b.descriptors.astype(np.float32))
        norm = cv2.NORM_HAMMING if binary else cv2.NORM_L2
        if self.matching == "cross":
            pairs = [(m.queryIdx, m.trainIdx) for m in cv2.BFMatcher(norm, crossCheck=True).match(da, db)]
        else:
            pairs = [(m[0].queryIdx, m[0].trainIdx) for m in cv2.BFMatcher(norm).knnMatch(da, db, k=2)
                     if len(m) == 2 and m[0].distance < RATIO * m[1].distance]
        if not pairs:
            return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
        i, j = np.array(pairs).T
        return a.xy[i], b.xy[j]

    def register(self, a: Keypoints, b: Keypoints) -> Registration | None:
        """The map taking pixels of frame a to pixels of frame b, or None if they do not register."""
        if len(a.xy) < MIN_INLIERS or len(b.xy) < MIN_INLIERS:
            return None
        pa, pb = self._matches(a, b)
        if len(pa) < MIN_INLIERS:
            return None
        if self.model == "similarity":
            M, inliers = cv2.estimateAffinePartial2D(pa, pb, method=cv2.RANSAC, ransacReprojThreshold=3.0)
        else:
            M, inliers = cv2.findHomography(pa, pb, cv2.RANSAC, 3.0)
        if M is None or int(inliers.sum()) < MIN_INLIERS:
            return None
        linear = M[:2, :2] / (M[2, 2] if M.shape[0] == 3 else 1.0)
        scale = float(np.sqrt(abs(np.linalg.det(linear))))
        if not SCALE_RANGE[0] <= scale <= SCALE_RANGE[1] or np.linalg.det(linear) <= 0:
            return None
        return Registration(M, int(inliers.sum()))


def make_registrar(estimator: EstimatorConfig) -> Registrar:
    """The registrar a map's `[estimator]` settings name."""
    return Registrar(estimator.refine_method, estimator.refine_features, estimator.refine_matching,
                     estimator.refine_model)


def detect(image: np.ndarray, n_features: int = 500) -> Keypoints:
    """ORB keypoints of an RGB uint8 frame."""
    return Registrar(n_features=n_features).detect(image)


def _apply(M: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Pixels (n, 2) through a 2×3 affine or 3×3 homography."""
    xy = np.atleast_2d(xy).astype(np.float64)
    if M.shape[0] == 2:
        return xy @ M[:, :2].T + M[:, 2]
    return cv2.perspectiveTransform(xy[None], M)[0]


def _centre(size: tuple[int, int]) -> np.ndarray:
    return np.array([(size[0] - 1) / 2.0, (size[1] - 1) / 2.0])


def _en(d: np.ndarray) -> complex:
    """A pixel offset as east-positive, north-positive complex pixels (image y points down, so it is negated)."""
    return complex(d[0], -d[1])


def centre_in(M: np.ndarray, a: Keypoints, b: Keypoints) -> complex:
    """Where a's image centre lands in b under M (a → b), relative to b's centre, as east/north-positive pixels."""
    return _en(_apply(M, _centre(a.size))[0] - _centre(b.size))


def up_in(M: np.ndarray, a: Keypoints) -> complex:
    """The direction (unit complex, east/north-positive pixels of b) that a's image "up" takes in b under M."""
    c = _centre(a.size)
    p = _apply(M, np.stack([c, c - [0.0, 1.0]]))
    d = _en(p[1] - p[0])
    return d / abs(d) if abs(d) > 0 else complex("nan")


def similarity(a: Keypoints, b: Keypoints) -> np.ndarray | None:
    """The 2×3 similarity taking pixels of frame a to pixels of frame b (ORB, cross-check), or None."""
    r = Registrar().register(a, b)
    return None if r is None else r.M


def centre_offset(a: Keypoints, b: Keypoints, registrar: Registrar = Registrar()) -> complex | None:
    """Where frame a's image centre lies in frame b (see `centre_in`), or None if they do not register."""
    r = registrar.register(a, b)
    return None if r is None else centre_in(r.M, a, b)


def pair_offsets(a: Keypoints, b: Keypoints, registrar: Registrar = Registrar()) -> tuple[complex, complex] | None:
    """From one registration: (a's centre in b, b's centre in a), or None."""
    r = registrar.register(a, b)
    if r is None:
        return None
    inverse = np.linalg.inv(r.M) if r.M.shape[0] == 3 else cv2.invertAffineTransform(r.M)
    return centre_in(r.M, a, b), centre_in(inverse, b, a)


def factors_from_pairs(positions: np.ndarray, offsets: dict[tuple[int, int], complex]) -> np.ndarray:
    """Per frame i, the complex factor turning a pixel offset in it into an east/north offset in metres (scale
    and rotation), fitted by least squares on `offsets[(i, j)]` (frame j's centre in frame i); NaN without any."""
    factors = np.full(len(positions), np.nan, complex)
    ground = positions[:, 0] + 1j * positions[:, 1]
    for i in range(len(positions)):
        pairs = [(offset, ground[j] - ground[i]) for (k, j), offset in offsets.items() if k == i and abs(offset) > 1]
        if pairs:  # metres ≈ factor · pixels
            p, m = np.array(pairs).T
            factors[i] = np.vdot(p, m) / np.vdot(p, p)
    return factors


@dataclass
class Placement:
    """Where a registration puts the query: east/north (m), heading (degrees clockwise from north of the
    image's "up"), and the registration's inlier count."""

    en: np.ndarray
    heading_deg: float
    inliers: int


def place(registration: Registration, query: Keypoints, reference: Keypoints, factor: complex,
          reference_enu: np.ndarray) -> Placement | None:
    """The query's east/north and heading from its registration to a training frame (None without its factor)."""
    if not np.isfinite(factor):
        return None
    shift = factor * centre_in(registration.M, query, reference)
    up = factor * up_in(registration.M, query)
    heading = float(np.mod(np.degrees(np.arctan2(up.real, up.imag)), 360.0))
    return Placement(np.asarray(reference_enu[:2], float) + [shift.real, shift.imag], heading, registration.inliers)


def fuse(placements: list[Placement]) -> Placement:
    """Several registrations into one: inlier-weighted median east and north (robust to one wrong registration),
    heading and inliers of the best-supported one."""
    weights = np.array([p.inliers for p in placements], float)
    en = np.array([p.en for p in placements])
    best = placements[int(np.argmax(weights))]
    return Placement(np.array([weighted_median(en[:, 0], weights), weighted_median(en[:, 1], weights)]),
                     best.heading_deg, best.inliers)


def weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    """The value at which the cumulative weight first reaches half the total."""
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cumulative, cumulative[-1] / 2.0)])


def refine(query: Keypoints, reference: Keypoints, factor: complex, reference_enu: np.ndarray,
           registrar: Registrar = Registrar()) -> np.ndarray | None:
    """East, north of the query from its registration to a training frame, or None where that fails."""
    r = registrar.register(query, reference)
    placement = None if r is None else place(r, query, reference, factor, reference_enu)
    return None if placement is None else placement.en


def pack(keypoints: list[Keypoints], factors: np.ndarray) -> dict[str, np.ndarray]:
    """A sub-map's keypoints and factors as plain arrays for the map file."""
    width = max((k.descriptors.shape[1] for k in keypoints), default=32)
    return {"xy": np.concatenate([k.xy for k in keypoints]).astype(np.float32),
            "descriptors": np.concatenate([k.descriptors.reshape(-1, width) for k in keypoints]).astype(np.uint8),
            "offsets": np.cumsum([0] + [len(k.xy) for k in keypoints]),
            "size": np.array([k.size for k in keypoints], np.int32),
            "factors": np.stack([factors.real, factors.imag], axis=1)}


def unpack(arrays: dict[str, np.ndarray]) -> tuple[list[Keypoints], np.ndarray]:
    o = arrays["offsets"]
    keypoints = [Keypoints(arrays["xy"][a:b], arrays["descriptors"][a:b], (int(w), int(h)))
                 for a, b, (w, h) in zip(o[:-1], o[1:], arrays["size"])]
    return keypoints, arrays["factors"][:, 0] + 1j * arrays["factors"][:, 1]
