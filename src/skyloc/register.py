"""Refining a position by registering the query image to a training frame (ORB features, RANSAC similarity).

The SVRs, like the nearest-frame baseline, can only place a frame on or between the positions they were
trained at: a return leg flown 20 m to the side of the outbound track is placed on the track. A nadir camera
at a steady height sees the ground through a similarity transform, so matching the query to one training frame
gives the query's image centre in that frame's pixels, and the training frame's neighbours (whose GPS is known)
give that frame's pixel → east/north map (scale and rotation). Neither the camera's intrinsics nor its height
need to be known. Frames that cannot be registered keep the estimator's position.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

MIN_INLIERS = 15
SCALE_RANGE = (0.7, 1.4)  # query vs training frame: the same camera at about the same height


@dataclass
class Keypoints:
    """ORB keypoints of one frame: positions (k, 2) in pixels of an image of `size` (w, h), binary descriptors (k, 32)."""

    xy: np.ndarray
    descriptors: np.ndarray
    size: tuple[int, int]


def detect(image: np.ndarray, n_features: int = 500) -> Keypoints:
    """ORB keypoints of an RGB uint8 frame."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    points, descriptors = cv2.ORB_create(n_features).detectAndCompute(grey, None)
    if descriptors is None:
        descriptors = np.zeros((0, 32), np.uint8)
    xy = np.array([p.pt for p in points], np.float32).reshape(-1, 2)
    return Keypoints(xy, descriptors, (grey.shape[1], grey.shape[0]))


def similarity(a: Keypoints, b: Keypoints) -> np.ndarray | None:
    """The 2×3 similarity taking pixels of frame a to pixels of frame b, or None if they do not register."""
    if len(a.xy) < MIN_INLIERS or len(b.xy) < MIN_INLIERS:
        return None
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(a.descriptors, b.descriptors)
    if len(matches) < MIN_INLIERS:
        return None
    pa = a.xy[[m.queryIdx for m in matches]]
    pb = b.xy[[m.trainIdx for m in matches]]
    M, inliers = cv2.estimateAffinePartial2D(pa, pb, method=cv2.RANSAC, ransacReprojThreshold=3.0)
    if M is None or int(inliers.sum()) < MIN_INLIERS:
        return None
    scale = float(np.hypot(M[0, 0], M[1, 0]))
    return M if SCALE_RANGE[0] <= scale <= SCALE_RANGE[1] else None


def _centre_in(M: np.ndarray, a: Keypoints, b: Keypoints) -> complex:
    """Where a's image centre lands in b under M (a → b), relative to b's centre, as east-positive,
    north-positive pixels (image y points down, so it is negated)."""
    d = M @ [(a.size[0] - 1) / 2.0, (a.size[1] - 1) / 2.0, 1.0] - [(b.size[0] - 1) / 2.0, (b.size[1] - 1) / 2.0]
    return complex(d[0], -d[1])


def centre_offset(a: Keypoints, b: Keypoints) -> complex | None:
    """Where frame a's image centre lies in frame b (see `_centre_in`), or None if they do not register."""
    M = similarity(a, b)
    return None if M is None else _centre_in(M, a, b)


def pair_offsets(a: Keypoints, b: Keypoints) -> tuple[complex, complex] | None:
    """From one registration: (a's centre in b, b's centre in a), or None."""
    M = similarity(a, b)
    if M is None:
        return None
    return _centre_in(M, a, b), _centre_in(cv2.invertAffineTransform(M), b, a)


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


def refine(query: Keypoints, reference: Keypoints, factor: complex, reference_enu: np.ndarray) -> np.ndarray | None:
    """East, north of the query from its registration to a training frame, or None where that fails."""
    if not np.isfinite(factor):
        return None
    offset = centre_offset(query, reference)
    if offset is None:
        return None
    shift = factor * offset
    return np.asarray(reference_enu[:2], float) + [shift.real, shift.imag]


def pack(keypoints: list[Keypoints], factors: np.ndarray) -> dict[str, np.ndarray]:
    """A sub-map's keypoints and factors as plain arrays for the map file."""
    return {"xy": np.concatenate([k.xy for k in keypoints]).astype(np.float32),
            "descriptors": np.concatenate([k.descriptors for k in keypoints]).astype(np.uint8),
            "offsets": np.cumsum([0] + [len(k.xy) for k in keypoints]),
            "size": np.array([k.size for k in keypoints], np.int32),
            "factors": np.stack([factors.real, factors.imag], axis=1)}


def unpack(arrays: dict[str, np.ndarray]) -> tuple[list[Keypoints], np.ndarray]:
    o = arrays["offsets"]
    keypoints = [Keypoints(arrays["xy"][a:b], arrays["descriptors"][a:b], (int(w), int(h)))
                 for a, b, (w, h) in zip(o[:-1], o[1:], arrays["size"])]
    return keypoints, arrays["factors"][:, 0] + 1j * arrays["factors"][:, 1]
