"""`sigma_m`: a 1-σ horizontal uncertainty (metres) for every estimate, from the registration that placed it.

`sigma_m` is the radial (DRMS) figure: the root of the east and north variances' sum, so for an error that is
Gaussian about the estimate about 63 % of frames fall within 1 σ and 98 % within 2 σ (the targets: 60–80 % and
≥ 90 %). Its terms, each measured on the frame itself:

registered (the verified registration placed it, `skyloc.search.verify`):
- a floor in ground pixels of the best registration's frame (`registered_px` for a camera-pose placement,
  `similarity_px` for the similarity placement, which assumes the GPS under the image centre): what a
  registration's few pixels of error and the ground's relief cost, scaled to the ground resolution, so the
  same number holds at 40 m and at 1,300 m;
- the PnP centre's formal east/north 1-σ (`camera.QueryPose.cov_en`, from the fit's Jacobian and residuals:
  fewer or bunched inliers and a larger reprojection error give more) × `formal_k`; for the similarity
  placement the stand-in m_per_px / √inliers;
- the spread of the agreeing candidates' placements about the estimate;
- a rival: a candidate that registered elsewhere with r × the best's inliers adds r × its distance (two places
  that look alike: the choice between them is that uncertain).

not registered (the sub-map search and its estimator placed it): the RMS distance of the training frames most
like the query (the verifier's CNN candidates) from the estimate × `unregistered_k`, and at least
`unregistered_footprints` × their footprint width: the search says no more than "somewhere near these frames".

The constants (`ConfidenceConfig` in `skyloc.config`) were fitted on one benchmark flight and confirmed on the
others: `docs/confidence.md` says how and what each flight gives.
"""

from __future__ import annotations

import math

import numpy as np

from skyloc.config import ConfidenceConfig
from skyloc.search.verify import Verified, Verifier


def registered_terms(verified: Verified) -> dict[str, float]:
    """The measured terms of a registered estimate (metres, except `inliers`)."""
    pose = verified.pose
    gsd = float(verified.m_per_px) if np.isfinite(verified.m_per_px) else float("nan")
    formal = pose.sigma_en_m if pose is not None else gsd / math.sqrt(max(verified.inliers, 1))
    return {"gsd_m": gsd, "formal_m": float(formal), "spread_m": float(verified.spread_m),
            "rival_m": float(verified.rival_m * verified.rival_share), "pose": float(pose is not None),
            "inliers": float(verified.inliers)}


def unregistered_terms(verifier: Verifier | None, feature: np.ndarray, en: np.ndarray,
                       track: np.ndarray) -> dict[str, float]:
    """The terms of an estimate the search placed: its distance from the CNN's candidate frames and their
    footprint; without a verifier (maps learnt without keypoints) the chosen sub-map's track stands in."""
    if verifier is not None and verifier.frames:
        candidates = verifier.candidates(feature)
        points = np.array([verifier.frames[c.submap].track[c.frame, :2] for c in candidates])
        widths = [abs(verifier.frames[c.submap].factors[c.frame]) * verifier.frames[c.submap].keypoints[c.frame].size[0]
                  for c in candidates]
        widths = [w for w in widths if np.isfinite(w)]
        footprint = float(np.median(widths)) if widths else float("nan")
    else:
        points, footprint = np.asarray(track)[:, :2], float("nan")
    if len(points) == 0:
        return {"candidates_m": float("nan"), "footprint_m": footprint}
    rms = float(np.sqrt(np.mean(np.sum((points - np.asarray(en)[:2]) ** 2, axis=1))))
    return {"candidates_m": rms, "footprint_m": footprint}


def sigma_m(terms: dict[str, float], config: ConfidenceConfig, registered: bool) -> float:
    """1-σ horizontal (metres) of an estimate from its terms (see the module docstring)."""
    if registered:
        floor = (config.registered_px if terms["pose"] else config.similarity_px) * terms["gsd_m"]
        parts = [floor, config.formal_k * terms["formal_m"], terms["spread_m"], terms["rival_m"]]
        parts = [p for p in parts if np.isfinite(p)]
        return float(math.sqrt(sum(p * p for p in parts))) if parts else float("nan")
    spread = config.unregistered_k * terms["candidates_m"]
    floor = config.unregistered_footprints * terms["footprint_m"]
    values = [v for v in (spread, floor) if np.isfinite(v)]
    return float(max(values)) if values else float("nan")
