"""Geometric verification of the sub-map search: the sub-map the image geometrically agrees with.

The CNN (or histogram) search picks the sub-map of the most similar keyframe; a wrong one puts a frame hundreds
of metres off, and nothing says so. Here the candidates are the training frames most like the query by CNN
feature, across every sub-map (the frames of the `submaps` best sub-maps by keyframe, then the `k` best of
those frames): the query is registered to each (local features + RANSAC, `skyloc.register`), and the verified
inliers re-rank them. The chosen sub-map is the best-supported candidate's; the position is the inlier-weighted
median of the candidates that agree with it, the heading their inlier-weighted circular mean. With placement
"camera" the agreeing candidates' inlier matches, cast onto the ground through their frames' fitted poses, go into
one PnP instead (`skyloc.camera.locate`): position, height and heading of the query's camera; the median stays
where the pose is poor or the sub-maps have no poses. When nothing verifies the caller falls back to the plain
search and its estimator, and says so. With `enough`, registering stops at the first candidate with that many
inliers (cheaper; the fusion of several registrations is what it gives up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from skyloc import camera, register
from skyloc.descriptor import normalise
from skyloc.search.keyframe import Recogniser

AGREE_M = 10.0  # candidates placing the query within this of the best one's placement are fused with it


@dataclass
class Candidate:
    submap: int
    frame: int  # index in the sub-map's track (flight order)
    similarity: float  # cosine of CNN features (at the frame's best learnt rotation)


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


@dataclass
class FrameSet:
    """One sub-map's registration data: the frames' normalised features (rotation-major samples), keypoints,
    pixel → ground factors and track."""

    features: np.ndarray
    keypoints: list[register.Keypoints]
    factors: np.ndarray
    track: np.ndarray
    poses: camera.Poses | None = None  # the frames' fitted cameras (maps learnt with placement "camera")


class Verifier:
    """Candidate frames by CNN across sub-maps, registered to the query, re-ranked by inliers."""

    def __init__(self, registrar: register.Registrar, k: int = 4, submaps: int = 4, enough: int = 0,
                 placement: str = "camera") -> None:
        self.recogniser = Recogniser("cnn")  # over the sub-maps' keyframes, whatever the plain search
        self.registrar = registrar
        self.k, self.n_submaps = k, submaps
        self.enough = enough  # stop registering candidates once one has this many inliers (0: register all k)
        self.placement = placement
        self.frames: dict[int, FrameSet] = {}

    def add(self, submap: int, keyframe_features: np.ndarray, features: np.ndarray,
            keypoints: list[register.Keypoints], factors: np.ndarray, track: np.ndarray,
            poses: camera.Poses | None = None) -> None:
        self.recogniser.add(submap, keyframe_features, keyframe_features)
        self.frames[submap] = FrameSet(normalise(features), keypoints, factors, track, poses)

    def remove(self, submap: int) -> None:
        """Drop a sub-map's frames (a cell's sub-map refitted: it is added again)."""
        self.recogniser.remove(submap)
        self.frames.pop(submap, None)

    def candidates(self, feature: np.ndarray) -> list[Candidate]:
        """The k training frames most like the query, from the best sub-maps by keyframe, best first."""
        q = normalise(feature)
        found: list[Candidate] = []
        for match in self.recogniser.top_submaps(None, feature, self.n_submaps):
            frames = self.frames.get(match.submap)
            if frames is None:
                continue
            n = len(frames.track)
            similarity = (frames.features @ q).reshape(-1, n).max(0)  # samples are rotation-major
            found.extend(Candidate(match.submap, int(i), float(similarity[i])) for i in range(n))
        found.sort(key=lambda c: -c.similarity)
        return found[:self.k]

    def verify(self, query: register.Keypoints, feature: np.ndarray) -> Verified | None:
        """Register the query to each candidate frame; None when none registers with a known pixel → ground map."""
        placed: list[tuple[Candidate, register.Placement, register.Registration]] = []
        for c in self.candidates(feature):
            frames = self.frames[c.submap]
            registration = self.registrar.register(query, frames.keypoints[c.frame])
            if registration is None:
                continue
            placement = register.place(registration, query, frames.keypoints[c.frame], frames.factors[c.frame],
                                       frames.track[c.frame])
            if placement is not None:
                placed.append((c, placement, registration))
                if self.enough and placement.inliers >= self.enough:
                    break
        if not placed:
            return None
        best_c, best, _ = max(placed, key=lambda cpr: cpr[1].inliers)
        agree = [cpr for cpr in placed if np.linalg.norm(cpr[1].en - best.en) <= AGREE_M]
        fused = register.fuse([p for _, p, _ in agree])
        pose = self._pose(query, agree) if self.placement == "camera" else None
        en = fused.en if pose is None else pose.centre[:2].copy()
        heading = fused.heading_deg if pose is None else pose.heading_deg
        return Verified(best_c.submap, best_c.frame, en, heading, best.inliers, len(agree), pose,
                        *_agreement(placed, agree, en, best.inliers),
                        abs(self.frames[best_c.submap].factors[best_c.frame]))

    def _pose(self, query: register.Keypoints,
              agree: list[tuple[Candidate, register.Placement, register.Registration]]) -> camera.QueryPose | None:
        """One PnP over every agreeing candidate's inlier matches (query pixels ↔ ground points through the
        candidate frame's pose); None where no candidate has a pose or the pose is not plausible."""
        pixels, ground, heights, ground_z, focal, tilts = [], [], [], [], [], []
        for c, _, r in agree:
            frames = self.frames[c.submap]
            if frames.poses is None or not frames.poses.known(c.frame):
                continue
            pixels.append(r.query_xy)
            ground.append(frames.poses.ground(c.frame, r.train_xy, frames.keypoints[c.frame].size))
            heights.append(frames.poses.centres[c.frame, 2] - frames.poses.ground_z)
            ground_z.append(frames.poses.ground_z)
            focal.append(frames.poses.focal[c.frame])
            if np.isfinite(frames.poses.tilt_rms):
                tilts.append(frames.poses.tilt_rms)
        if not pixels:
            return None
        pose = camera.locate(np.concatenate(pixels), np.concatenate(ground),
                             camera.matrix(float(np.median(focal)), query.size),
                             float(np.median(tilts)) if tilts else float("nan"))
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
