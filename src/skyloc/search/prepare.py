"""A candidate training frame, its sub-map's registration data, and the query prepared for it (`skyloc.search.verify`).

The query is registered to each candidate frame as the aircraft's hints make it look like that frame: turned to its
heading, scaled to its ground resolution (`Prepared`); a query that registers nowhere is tried once more with its
contrast stretched (`stretched`, the verifier's dense retry).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from skyloc.registration import camera, register

ROTATION_INVARIANT = ("orb", "sift")  # methods that need no turn to the candidate's heading (XFeat does)
SCALE_STEP = 1.1  # preparations within this factor of scale share one detection
# ... and a query needing less than this change of scale is not rescaled (ORB's and SIFT's pyramids cover it:
# one detection serves every candidate; XFeat has no pyramid)
SCALE_TOLERANCE = {"orb": 1.25, "sift": 1.25, "xfeat": 1.1}
TURN_STEP_DEG = 15.0  # ... and within this of turn (XFeat matches within about ±20°)
STEER_STEP_DEG = 5.0  # ... and ORB queries steered to a candidate's heading (upright descriptors match within ±8°)
STRETCH_PERCENTILES = (1.0, 99.0)  # the dense retry's query: these grey percentiles stretched to 0 and 255


@dataclass
class Candidate:
    submap: int
    frame: int  # index in the sub-map's track (flight order)
    similarity: float  # cosine of CNN features (at the frame's best learnt rotation)
    turn_deg: float = 0.0  # that rotation as the clockwise turn that brings the query to the frame's orientation


@dataclass
class FrameSet:
    """One sub-map's registration data: the frames' normalised features (rotation-major samples), keypoints,
    pixel → ground factors and track."""

    features: np.ndarray
    keypoints: list[register.Keypoints]
    factors: np.ndarray
    track: np.ndarray
    poses: camera.Poses | None = None  # the frames' fitted cameras (maps learnt with placement "camera")
    rotations: np.ndarray | None = None  # (r,) degrees of the learnt rotations, in the features' sample order

    def heading_deg(self, i: int) -> float:
        """Compass azimuth of frame i's image "up" (from its pixel → ground factor; NaN where unknown)."""
        up = self.factors[i] * 1j  # image up is +north in east/north-positive pixels
        return float(np.degrees(np.arctan2(up.real, up.imag))) if np.isfinite(up) else float("nan")

    def height(self, i: int) -> float:
        """Frame i's camera height above the sub-map's fitted ground (NaN without a fitted pose)."""
        if self.poses is None or not self.poses.known(i):
            return float("nan")
        return float(self.poses.centres[i, 2] - self.poses.ground_z)

    def candidates(self, submap: int, q: np.ndarray, frame: int | None = None) -> list[Candidate]:
        """Every frame (or the one `frame`) as a candidate of sub-map `submap` for the normalised query feature q:
        its cosine at its best learnt rotation, and that rotation as the query's turn."""
        n = len(self.track)
        by_turn = (self.features @ q).reshape(-1, n) if frame is None else (self.features[frame::n] @ q)[:, None]
        best, similarity = by_turn.argmax(0), by_turn.max(0)
        turns = self.rotations if self.rotations is not None else np.zeros(len(by_turn))
        indices = range(n) if frame is None else [frame]
        # the query looks like the frame turned clockwise by r: turning the query by −r brings it to the frame
        return [Candidate(submap, int(i), float(similarity[k]), float(-turns[best[k]] % 360))
                for k, i in enumerate(indices)]


class Prepared:
    """One stage's query keypoints per preparation: the image turned to a candidate's heading and scaled to its
    ground resolution, each preparation detected once (rounded to SCALE_STEP and TURN_STEP_DEG), the unprepared
    one too (`query`, where already detected). `upright` (ORB): not turned but steered to the candidate's heading
    (`Registrar.detect`'s `steer`, rounded to STEER_STEP_DEG), only where both headings are known."""

    def __init__(self, frames: dict[int, FrameSet], registrar: register.Registrar, image: np.ndarray,
                 query: register.Keypoints | None, second: bool, up: float, heading_deg: float,
                 upright: bool = False) -> None:
        self.frames, self.registrar, self.image = frames, registrar, image
        self.up, self.heading_deg = up, heading_deg
        self.upright = upright
        self.turns = upright or registrar.methods[0] not in ROTATION_INVARIANT
        self.step = STEER_STEP_DEG if upright else TURN_STEP_DEG
        self.tolerance = SCALE_TOLERANCE.get(registrar.methods[0], SCALE_STEP)
        self.cache: dict[tuple[int, int], register.Keypoints] = {}
        if not second and query is not None:  # the first method's unprepared keypoints: already detected
            self.cache[0, 0] = query

    def keypoints(self, c: Candidate, scale: float = 1.0) -> register.Keypoints | None:
        """The query prepared for candidate c (`scale`: a further enlargement, the pyramid's); None where it is to
        be steered and a heading is unknown."""
        frames = self.frames[c.submap]
        turn, scaled, turned = 0.0, False, False
        size = frames.keypoints[c.frame].size
        if np.isfinite(self.up) and frames.poses is not None:
            height, above = frames.height(c.frame), self.up - frames.poses.ground_z
            if height > 0 and above > 0:  # ground per pixel ∝ height / image width (one camera, one focal length)
                scale *= above / height * size[0] / self.image.shape[1]
                scaled = True
        if self.turns and np.isfinite(self.heading_deg) and np.isfinite(frames.heading_deg(c.frame)):
            turn += self.heading_deg - frames.heading_deg(c.frame)  # clockwise, to bring the candidate's up up
            turned = True
        elif self.upright:
            return None
        elif self.turns:
            turn += c.turn_deg  # the quarter turn the CNN matched best
        steps = 0 if abs(np.log(scale)) < np.log(self.tolerance) else int(round(np.log(scale) / np.log(SCALE_STEP)))
        key = (steps, int(round(turn / self.step)) % int(round(360 / self.step)))
        if key not in self.cache:
            s, angle = SCALE_STEP ** key[0], key[1] * self.step
            h, w = self.image.shape[:2]
            centre = ((w - 1) / 2, (h - 1) / 2)
            if self.upright:  # scaled only; the turn is the descriptors'
                warp = None if key[0] == 0 else cv2.getRotationMatrix2D(centre, 0.0, s)
                self.cache[key] = self.registrar.detect(self.image, first_only=True, warp=warp, scale=s, steer=angle)
            else:
                warp = None if key == (0, 0) else cv2.getRotationMatrix2D(centre, -angle, s)
                self.cache[key] = self.registrar.detect(self.image, first_only=True, warp=warp, scale=s)
        if scaled and turned:  # the hints predict the registration's turn and scale (`register._as_predicted`)
            return replace(self.cache[key], turn_deg=key[1] * self.step)
        return self.cache[key]


def stretched(image: np.ndarray) -> np.ndarray:
    """The image in grey with its STRETCH_PERCENTILES stretched to 0 and 255 (the dense retry's query): dusk light
    (gain 0.5, gamma 1.4) leaves a field's grey in 8–57 of 255, where even after contrast equalisation ORB's
    corner threshold finds 6–28 corners; stretched first, 800–1,000."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    low, high = np.percentile(grey, STRETCH_PERCENTILES)
    if high <= low:
        return grey
    return np.clip((grey.astype(np.float32) - low) * (255.0 / (high - low)), 0, 255).astype(np.uint8)
