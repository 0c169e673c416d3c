"""Registering the query image to a training frame (local features + RANSAC): position off the track, and heading.

The SVRs, like the nearest-frame baseline, can only place a frame on or between the positions they were
trained at: a return leg flown 20 m to the side of the outbound track is placed on the track. A nadir camera
at a steady height sees near-planar ground through a similarity transform, so matching the query to one
training frame gives the query's image centre in that frame's pixels, and the training frame's neighbours (whose
GPS is known) give that frame's pixel → east/north map (scale and rotation, one complex factor). Neither the
camera's intrinsics nor its height need to be known. The same transform's rotation turns the training frame's
image "up" (known in east/north from its factor) into the query's: the UAV's heading.

Features (`skyloc.registration.features`, one protocol): ORB (fastest, 32 bytes a keypoint), SIFT (128 bytes; OpenCV, no
downloaded weights), XFeat (learned, 64 float16 values; registers across years, palettes and low texture) or a
cascade "orb+xfeat" (ORB first; XFeat where ORB registers nowhere). Matching: each query keypoint's nearest
training descriptor within a radius (default: less than half the cost of a cross-check, and as accurate once
RANSAC has sorted the matches), mutual nearest neighbours (cross-check) or Lowe's ratio test. Model: similarity (4
degrees of freedom) or homography (8, for tilted views); either way the scale, after the query's preparation
(turned and scaled to the candidate, `skyloc.search.verify`), must stay near 1, which rejects most chance
registrations. A query needs fewer keypoints than a training frame (`refine_query_features`): its strongest
500 find their match among a training frame's 1,000 as often as all 1,000 do, at half the matching cost.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import cv2
import numpy as np

from skyloc.errors import SkylocError
from skyloc.registration import features, lighterglue
from skyloc.registration.features import Keypoints

if TYPE_CHECKING:
    from skyloc.config import EstimatorConfig

__all__ = ["Keypoints", "Registrar", "Registration"]

MIN_INLIERS = features.MIN_INLIERS["orb"]  # ORB's and SIFT's; XFeat needs more (`registration.features.MIN_INLIERS`)
SCALE_RANGE = (0.7, 1.4)  # query vs training frame, after the query's preparation: the same ground resolution
# A registration "as predicted" by a query prepared from the aircraft's heading and height (`Keypoints.turn_deg`):
# turned within this of the turn given (the preparation rounds turns to 15°, the candidate's fitted heading is
# off by a few degrees), scaled within this factor of 1 (scale rounded to 1.1, the fitted heights off by ~10 %)
PREDICTED_TURN_DEG = 15.0
PREDICTED_SCALE = 1.25
# "a+b" is a cascade: a (cheap) first, b (learned) where a registers nowhere (`skyloc.search.verify`) or, between
# training frames, where a pair does not register with a
METHODS = ("orb", "sift", "xfeat", "orb+xfeat", "sift+xfeat")  # AKAZE is not in opencv-python-headless 5.x
MATCHING = ("nearest", "cross", "ratio", "lighterglue")  # lighterglue: XFeat's (`registration.lighterglue`)
NEAREST_MAX = features.NEAREST_MAX
# A query steered to a known turn (`Keypoints.steer_deg`) is matched to upright descriptors by mutual nearest
# neighbours: upright, a repeated texture's many copies look alike, and one-way nearest matches to them line up
# into chance registrations (off the map, Callas' far leg: 11 of 39 frames with 16–34 inliers; NAIP crops of other
# ground: 13 of 150), mutual ones do not (1 of 39, 15 inliers, as ORB's own; 0 of 150), and across years they keep
# the true registrations (naip-years, the two best training frames: 46 of 48, one-way 47;
# `benchmarks/bench_naip_frames.py`)
STEERED_MATCHING = "cross"
MODELS = ("similarity", "homography")
# Contrast-limited histogram equalisation before detection: on the demo's return leg ORB found a median of 51
# corners in a frame of smooth fields (8 of 23 such frames registered); with it 824 (23 of 23).
_LOCAL = threading.local()  # one CLAHE object per thread: OpenCV's is not thread-safe (two threads applying one at
# once corrupted 63 and 69 of 300 images in a test), and `skyloc fly` detects on its learning and main threads
ORB_LEVELS = features.ORB_LEVELS


@dataclass
class Registration:
    """A query registered to a training frame: the 2×3 (or 3×3) map from query to frame pixels, its inlier count
    and the inlier matches' pixels in each frame (for the camera model, `skyloc.registration.camera`)."""

    M: np.ndarray
    inliers: int
    query_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    train_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))


@dataclass(frozen=True)
class Registrar:
    """One choice of features (or a cascade of two), matching and model (see the module docstring)."""

    method: str = "orb"
    n_features: int = 1000
    matching: str = "nearest"
    model: str = "similarity"
    clahe: bool = True  # equalise contrast first (the ORB relocalisation baseline keeps its plain keypoints)
    upright: bool = False  # training frames: ORB keypoints also described in the frame's own axes (`Keypoints.upright`)
    orb_centres: bool = False  # ORB keypoints at their pixel's centre, not OpenCV's p·1.2^L (`features.orb_centres`)

    def __post_init__(self) -> None:
        if self.method not in METHODS or self.matching not in MATCHING or self.model not in MODELS:
            raise SkylocError(f"registration: method must be one of {METHODS}, matching one of {MATCHING}, model "
                              f"one of {MODELS} (got {self.method!r}, {self.matching!r}, {self.model!r})")
        if self.matching == "lighterglue" and "xfeat" not in self.methods:
            raise SkylocError(f"registration: matching lighterglue is for xfeat keypoints (method {self.method!r})")

    @property
    def methods(self) -> tuple[str, ...]:
        """The feature methods in the order they are tried (one, or a cascade of two)."""
        return tuple(self.method.split("+"))

    @property
    def cascade(self) -> bool:
        return len(self.methods) > 1

    def grey(self, image: np.ndarray) -> np.ndarray:
        """The grey (equalised) image every method detects on."""
        grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        return equalise(grey) if self.clahe else grey  # local contrast: corners in flat fields too

    def detect(self, image: np.ndarray, first_only: bool = False, warp: np.ndarray | None = None,
               scale: float = 1.0, steer: float | None = None) -> Keypoints:
        """Keypoints of an RGB uint8 frame (or a grey one), by every method of the cascade unless `first_only`.
        `warp` (2×3, frame → detection image of the same size, enlarging by `scale`): detect on the warped image
        (the query turned and scaled to a candidate, `skyloc.search.verify`); positions stay the frame's pixels.
        `steer` (ORB): every keypoint described turned by this many degrees clockwise, to match a training frame's
        `upright` descriptors (as if the image were turned, with nothing of it cut off)."""
        grey = self.grey(image)
        size = (grey.shape[1], grey.shape[0])
        if warp is not None:
            grey = cv2.warpAffine(grey, warp, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        sets = []
        for name in self.methods[:1] if first_only else self.methods:
            upright = None
            if steer is not None and name == "orb":
                xy, descriptors = features.get(name, self.orb_centres).detect(grey, self.n_features, angle=-steer)
            elif self.upright and name == "orb" and warp is None:
                xy, descriptors, upright = features.get(name, self.orb_centres).detect_upright(grey, self.n_features)
            else:
                xy, descriptors = features.get(name, self.orb_centres).detect(grey, self.n_features)
            if warp is not None and len(xy):
                xy, descriptors = _unwarp(xy, descriptors, warp, size)
            sets.append(Keypoints(xy, descriptors, size, scale, warp=warp,
                                  upright=None if upright is None else Keypoints(xy, upright, size, scale),
                                  steer_deg=float("nan") if steer is None or name != "orb" else steer))
        for later, earlier in zip(sets[:0:-1], sets[-2::-1]):
            earlier.second = later
        return sets[0]

    def _glued(self, method: str) -> bool:
        """Whether keypoints of this method are matched by LighterGlue."""
        return self.matching == "lighterglue" and method == "xfeat"

    def _matches(self, a: Keypoints, b: Keypoints, method: str) -> tuple[np.ndarray, np.ndarray]:
        """Matched pixels of a and b. LighterGlue matches XFeat keypoints (a cascade's ORB stage matches "nearest"),
        at the positions they were detected at: the query's turned and scaled like the candidate's."""
        if self._glued(method):
            pairs = lighterglue.match(_detected_xy(a), a.descriptors, a.size, _detected_xy(b), b.descriptors, b.size)
        else:
            matching = "nearest" if self.matching == "lighterglue" else self.matching
            if np.isfinite(a.steer_deg):  # upright descriptors: mutual only (STEERED_MATCHING)
                matching = STEERED_MATCHING
            pairs = features.get(method).match(a.descriptors, b.descriptors, matching)
        if not len(pairs):
            return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
        return a.xy[pairs[:, 0]], b.xy[pairs[:, 1]]

    def register(self, a: Keypoints, b: Keypoints) -> Registration | None:
        """The map taking pixels of frame a to pixels of frame b, or None if they do not register. A cascade tries
        its first method, then, where both frames have them, the second method's keypoints."""
        r = self._register(a, b, self.methods[0])
        if r is None and self.cascade and a.second is not None and b.second is not None:
            r = self._register(a.second, b.second, self.methods[1])
        return r

    def second_stage(self) -> Registrar:
        """The cascade's second method alone (it registers the `second` keypoints of frames)."""
        return Registrar(self.methods[-1], self.n_features, self.matching, self.model, self.clahe, self.upright,
                         self.orb_centres)

    def _register(self, a: Keypoints, b: Keypoints, method: str) -> Registration | None:
        """a to b by one method. Where a's preparation predicted the registration (`Keypoints.turn_deg`), fewer
        inliers do if its rotation and scale are the predicted ones (`features.MIN_INLIERS_PREDICTED`; LighterGlue's
        own, `lighterglue.MIN_INLIERS_PREDICTED`)."""
        f = features.get(method)
        predicted = lighterglue.MIN_INLIERS_PREDICTED if self._glued(method) else f.min_predicted
        need = predicted if np.isfinite(a.turn_deg) else f.min_inliers
        if len(a.xy) < need or len(b.xy) < need:
            return None
        if a.descriptors.shape[1] != f.width or b.descriptors.shape[1] != a.descriptors.shape[1]:
            return None  # keypoints of another method (a map learnt with other features)
        pa, pb = self._matches(a, b, method)
        if len(pa) < need:
            return None
        if self.model == "similarity":
            M, inliers = cv2.estimateAffinePartial2D(pa, pb, method=cv2.RANSAC, ransacReprojThreshold=3.0)
        else:
            M, inliers = cv2.findHomography(pa, pb, cv2.RANSAC, 3.0)
        if M is None or int(inliers.sum()) < need:
            return None
        linear = _linear(M)
        scale = float(np.sqrt(abs(np.linalg.det(linear)))) * b.scale / a.scale  # at the prepared resolution
        if not SCALE_RANGE[0] <= scale <= SCALE_RANGE[1] or np.linalg.det(linear) <= 0:
            return None
        if int(inliers.sum()) < f.min_inliers and not _as_predicted(linear, scale, a.turn_deg):
            return None
        # descriptors steered by a known turn match only at that turn (and, the height known, at scale 1): any other
        # registration is chance (naip-years: 17 inliers, turned 22° off the steer, scale 0.72, 860 m off)
        if np.isfinite(a.steer_deg) and not _as_predicted(linear, scale if np.isfinite(a.turn_deg) else 1.0,
                                                          a.steer_deg):
            return None
        keep = inliers.ravel().astype(bool)
        return Registration(M, int(keep.sum()), pa[keep], pb[keep])


def _linear(M: np.ndarray) -> np.ndarray:
    """The 2×2 linear part of a registration's map (a similarity's, or a homography's normalised)."""
    return M[:2, :2] / (M[2, 2] if M.shape[0] == 3 else 1.0)


def _turned_by(linear: np.ndarray, turn_deg: float) -> bool:
    """Whether a registration's linear part turns by `turn_deg` (clockwise in image pixels, y down), within
    PREDICTED_TURN_DEG."""
    turn = np.degrees(np.arctan2(linear[1, 0], linear[0, 0]))
    return abs((turn - turn_deg + 180.0) % 360.0 - 180.0) <= PREDICTED_TURN_DEG


def turns_by(registration: Registration, turn_deg: float) -> bool:
    """Whether a registration turns its query by `turn_deg` degrees clockwise, within PREDICTED_TURN_DEG."""
    return _turned_by(_linear(registration.M), turn_deg)


def _as_predicted(linear: np.ndarray, scale: float, turn_deg: float) -> bool:
    """Whether a registration's scale (at the prepared resolution) and rotation are those its query's preparation
    predicted: scale 1 and the turn the query was given, within PREDICTED_SCALE and PREDICTED_TURN_DEG."""
    return _turned_by(linear, turn_deg) and 1 / PREDICTED_SCALE <= scale <= PREDICTED_SCALE


def _detected_xy(k: Keypoints) -> np.ndarray:
    """k's keypoint positions in the image they were detected on (its frame's pixels where it was not warped)."""
    return k.xy if k.warp is None else (k.xy @ k.warp[:, :2].T + k.warp[:, 2]).astype(np.float32)


def _unwarp(xy: np.ndarray, descriptors: np.ndarray, warp: np.ndarray,
            size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints detected on a warped image back in the frame's pixels, those outside the frame dropped."""
    back = cv2.invertAffineTransform(warp)
    xy = (xy @ back[:, :2].T + back[:, 2]).astype(np.float32)
    inside = (xy[:, 0] >= 0) & (xy[:, 1] >= 0) & (xy[:, 0] <= size[0] - 1) & (xy[:, 1] <= size[1] - 1)
    return xy[inside], descriptors[inside]


def equalise(grey: np.ndarray) -> np.ndarray:
    """Contrast-limited histogram equalisation (clip 2, 8 × 8 tiles) of a grey uint8 image, safe on any thread."""
    if not hasattr(_LOCAL, "clahe"):
        _LOCAL.clahe = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8))
    return _LOCAL.clahe.apply(grey)


def make_registrar(estimator: EstimatorConfig, clahe: bool = True, query: bool = False) -> Registrar:
    """The registrar a map's `[estimator]` settings name (`query`: with the query's keypoint count; training
    frames' ORB keypoints also upright where `refine_upright`)."""
    n = estimator.refine_query_features if query and estimator.refine_query_features else estimator.refine_features
    return Registrar(estimator.refine_method, n, estimator.refine_matching, estimator.refine_model, clahe,
                     estimator.refine_upright and not query, estimator.refine_orb_centres)


def detect(image: np.ndarray, n_features: int = 500) -> Keypoints:
    """ORB keypoints of an RGB uint8 frame, without contrast equalisation (the ORB relocalisation baseline's)."""
    return Registrar(n_features=n_features, clahe=False).detect(image)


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
    pair = pair_relation(a, b, registrar)
    return None if pair is None else pair[:2]


def pair_relation(a: Keypoints, b: Keypoints,
                  registrar: Registrar = Registrar()) -> tuple[complex, complex, complex] | None:
    """From one registration: (a's centre in b, b's centre in a, m), where m (complex, east/north-positive
    pixels) turns a pixel offset in a into the same ground offset in b's pixels: factor_a = factor_b · m."""
    r = registrar.register(a, b)
    return None if r is None else relation(r, a, b)


def relation(r: Registration, a: Keypoints, b: Keypoints) -> tuple[complex, complex, complex]:
    """`pair_relation` of a registration of a to b already made."""
    inverse = np.linalg.inv(r.M) if r.M.shape[0] == 3 else cv2.invertAffineTransform(r.M)
    c = _centre(a.size)
    p = _apply(r.M, np.stack([c, c + [1.0, 0.0]]))
    m = _en(p[1] - p[0])  # where a's unit east-positive pixel step lands in b (rotation and scale)
    return centre_in(r.M, a, b), centre_in(inverse, b, a), m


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
    inlier-weighted circular mean heading, and the best-supported one's inliers."""
    weights = np.array([p.inliers for p in placements], float)
    en = np.array([p.en for p in placements])
    turn = np.sum(weights * np.exp(1j * np.radians([p.heading_deg for p in placements])))
    return Placement(np.array([weighted_median(en[:, 0], weights), weighted_median(en[:, 1], weights)]),
                     float(np.mod(np.degrees(np.angle(turn)), 360.0)), int(weights.max()))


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
