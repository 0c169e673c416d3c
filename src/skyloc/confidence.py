"""`sigma_m`: a 1-σ horizontal uncertainty (metres) for every estimate, from the registration that placed it.

`sigma_m` is the radial (DRMS) figure: the root of the east and north variances' sum, so for an error that is
Gaussian about the estimate about 63 % of frames fall within 1 σ and 98 % within 2 σ (the targets: 60–80 % and
≥ 90 %). Its terms, each measured on the frame itself:

registered (the verified registration placed it, `skyloc.search.verify`), `method = "georef"` (the default):
σ² = σ_registration² + σ_map², the registration's own terms in quadrature
- a floor of `georef_floor_px` ground pixels of the best registration's frame (one pixel: the same number holds
  at 40 m and at 1,300 m);
- the PnP centre's formal east/north 1-σ (`camera.QueryPose.cov_en`, from the fit's Jacobian and residuals:
  fewer or bunched inliers and a larger reprojection error give more) × k = √(`formal_k`² + (`misfit_k` × d / g)²),
  d / g the map's misfit in ground pixels (below: where the map's own images and tags disagree beyond what its
  fit resolves, the camera model is not exact, and the formal σ, which assumes it is, says too little); for the
  similarity placement (no plausible pose) the stand-in metres-per-pixel / √inliers, and √2 × the map's typical
  height × tan(tilt) (`MapError.tilt_m`) × k: a similarity ignores the query's and the frame's tilt;
- a rival: a candidate that registered elsewhere with r × the best's inliers adds r × its distance (two places
  that look alike: the choice between them is that uncertain), where it lies beyond `rival_sigmas` × the other
  terms (nearer, the registration's own uncertainty explains it: the same ground);
- the map's measured tag offset b (`registration.offset`, where the map holds ground flown both ways), for a query
  turned from its registered frame: 2 |b| sin(turn / 2), which the estimate is off by (`turned_offset`); on a map
  that measured none (flown one way), `offset_prior_m` in place of |b| (`_offset_prior`; 0 by default: see
  docs/confidence.md, "Seventh round");
- the lever: `lever_px` × 2 D / w (`_lever`), D the estimate's distance from the registered frame's tag, w that
  frame's width in pixels: the frame's ground is placed from its fitted pose, known to about `lever_px` pixels at
  its edge, and an error of its yaw or scale grows from its nadir (a query 40 m beside its frame: "Eighth round");
and σ_map, the map's own georeferencing error, what the map can observe of it (`map_error`, once per map),
measured two ways, the larger taken:
- the white noise of its GPS tags (`tag_noise_m`: each frame's distance across the track from the cubic
  through its neighbours; 0 for a simulated exact GPS, ≈ 3 m for 3 m of noise), × √2 (radial);
- `georef_k` × d = √(h² − g²), h the median over its sub-maps of the RMS of the fitted camera heights less the GPS
  heights (`height_residual_m`: how far the images and the tags disagree; 0.06–0.12 m on exact simulated maps,
  0.3–0.9 m on the real DJI and Seneca flights), g `georef_resolution_px` ground pixels of the registered frame:
  within a pixel the fit cannot tell the two apart (exact simulated maps: d = 0).
Neither sees a constant camera–GPS lag or mounting tilt: in a pass flown one way they shift the whole map.
`method = "tilt"` is the σ before that: `floor_px` ground pixels, `tilt_formal_k` × the formal 1-σ, `spread_k` ×
the agreeing candidates' spread, the rival, and `map_k` × the sub-map's height × tan(its frames' fitted RMS tilt).

not registered (the sub-map search and its estimator placed it): the RMS distance of the training frames most
like the query (the verifier's CNN candidates) from the estimate × `unregistered_k`, and at least
`unregistered_footprints` × their footprint width: the search says no more than "somewhere near these frames".
Flagged `outside_map` as well, at least √(the RMS distance of all the map's frames² + (`outside_footprints` ×
a footprint width)²): it is anywhere around the map, and beyond its ground.

The constants (`ConfidenceConfig` in `skyloc.config`) were fitted on the robustness benchmark's flights and
checked leave-one-flight-out (`benchmarks/fit_confidence.py`): `docs/confidence.md` says how and what each flight
gives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from skyloc.config import ConfidenceConfig
from skyloc.registration import camera, offset
from skyloc.search.prepare import FrameSet
from skyloc.search.verify import Verified, Verifier


def typical_scale(verifier: Verifier) -> tuple[float, float]:
    """The map's median ground metres per keypoint pixel and median camera height over its ground (NaN where
    none is known): what stands in for a registered frame's own where its sub-map's fit is implausible."""
    gsd = np.concatenate([np.abs(f.factors) for f in verifier.frames.values()] or [np.zeros(0)])
    gsd = gsd[np.isfinite(gsd) & (gsd > 0)]
    heights = np.concatenate([f.poses.centres[:, 2] - f.poses.ground_z for f in verifier.frames.values()
                              if f.poses is not None] or [np.zeros(0)])
    heights = heights[np.isfinite(heights) & (heights > 0)]
    return (float(np.median(gsd)) if len(gsd) else float("nan"),
            float(np.median(heights)) if len(heights) else float("nan"))


def _tag_residuals(track: np.ndarray) -> np.ndarray:
    """One tag's share of each frame's distance across the track from where its four neighbours put it (metres),
    for all frames at once: the cubic through them in the distance flown (Lagrange, the frame's own distance its
    projection on the chord p₋₁ → p₊₁), exact on a smooth curve at any pace, and across the track (perpendicular to
    that chord) exact on a straight line. A frame between neighbours twice as far apart as the others (a test frame
    left out of the track) is predicted as well as any. The residual is the noise of five tags, √(1 + Σ wᵢ²) times
    one tag's. Frames whose neighbours lie within a millimetre of each other give none."""
    en = np.asarray(track, float)[:, :2]
    if len(en) < 5:
        return np.zeros(0)
    k = np.arange(2, len(en) - 2)
    q = np.stack([en[k - 2], en[k - 1], en[k + 1], en[k + 2]], axis=1)  # (m, 4, 2)
    steps = np.linalg.norm(np.diff(q, axis=1), axis=2)  # (m, 3)
    keep = steps.min(axis=1) > 1e-3
    q, steps, p = q[keep], steps[keep], en[k[keep]]
    u = (q[:, 2] - q[:, 1]) / steps[:, 1:2]
    s = np.column_stack([-steps[:, 0], np.zeros(len(q)), steps[:, 1], steps[:, 1] + steps[:, 2]])
    along = p - q[:, 1]
    # products as `@` takes them frame by frame (numpy's matmul, stacked): the same figures to the last bit
    s0 = np.clip(np.matmul(along[:, None, :], u[:, :, None])[:, 0, 0], 0.0, steps[:, 1])
    w = np.ones((len(q), 4))
    for i in range(4):
        for j in range(4):
            if j != i:
                w[:, i] = w[:, i] * ((s0 - s[:, j]) / (s[:, i] - s[:, j]))
    off = p - np.matmul(w[:, None, :], q)[:, 0]
    norm = np.matmul(w[:, None, :], w[:, :, None])[:, 0, 0]
    return (u[:, 0] * off[:, 1] - u[:, 1] * off[:, 0]) / np.sqrt(1.0 + norm)


def tag_noise_m(tracks: list[np.ndarray]) -> float:
    """The per-axis 1-σ (metres) of the white part of the GPS tags of `tracks` (each in flight order): the median
    absolute `_tag_residuals` / 0.6745 (robust to the turns, a minority of frames). An exact (simulated) track
    gives 0, one learnt with 3 m of GPS noise about 3; a receiver's slow errors (a bias, a lag) are smooth and
    not seen. NaN with fewer than 3 residuals."""
    return _noise([_tag_residuals(t) for t in tracks])


def _noise(residuals: list[np.ndarray]) -> float:
    r = np.concatenate(residuals or [np.zeros(0)])
    return float(np.median(np.abs(r)) / 0.6745) if len(r) >= 3 else float("nan")


def height_residual_m(poses: camera.Poses | None, track: np.ndarray) -> float:
    """RMS (metres) of a sub-map's posed frames' fitted camera height less their GPS height: how far its images
    and its GPS tags disagree (NaN without posed frames)."""
    if poses is None:
        return float("nan")
    known = np.isfinite(poses.angles).all(axis=1)
    if not known.any():
        return float("nan")
    return float(np.sqrt(np.mean((poses.centres[known, 2] - np.asarray(track, float)[known, 2]) ** 2)))


@dataclass(frozen=True)
class MapError:
    """What the map itself says of its georeferencing (metres): the white noise of its GPS tags per axis
    (`tag_noise_m`), the median over its sub-maps of `height_residual_m`, and of their height × tan(fitted RMS
    tilt) (how far a camera's tilt moves its image centre; NaN where unknown)."""

    tag_m: float
    height_m: float
    tilt_m: float


def map_error(verifier: Verifier, parts: dict[int, tuple] | None = None) -> MapError:
    """The map's `MapError`, from the sub-maps' stored tracks and fitted poses (maps learnt before it was
    measured hold both, so they open as they are). `parts`, kept by the caller between calls: each sub-map's share
    (its tags' residuals, height residual and tilt), computed only for a sub-map whose frames it lacks; a map
    growing in flight then pays for the new sub-map, not the whole map (its tag residuals: 17 ms at 270 frames)."""
    parts = {} if parts is None else parts
    for gone in set(parts) - set(verifier.frames):
        del parts[gone]
    for submap, f in verifier.frames.items():
        if submap not in parts or parts[submap][0] is not f:
            tilt = float(np.nanmedian(f.poses.centres[:, 2] - f.poses.ground_z) * math.tan(f.poses.tilt_rms)) \
                if f.poses is not None and np.isfinite(f.poses.tilt_rms) else float("nan")
            parts[submap] = (f, _tag_residuals(f.track), height_residual_m(f.poses, f.track), tilt)
    shares = [parts[submap][1:] for submap in verifier.frames]

    def median(values: list[float]) -> float:
        values = [v for v in values if np.isfinite(v) and v >= 0]
        return float(np.median(values)) if values else float("nan")

    return MapError(_noise([r for r, _, _ in shares]), median([h for _, h, _ in shares]),
                    median([t for _, _, t in shares]))


def _sane(value: float, typical: float) -> float:
    """`value` where it is within a factor of 3 of `typical` (or nothing is typical), else `typical`."""
    if not np.isfinite(typical):
        return value
    return value if np.isfinite(value) and typical / 3 <= value <= 3 * typical else typical


def turned_offset(verified: Verified, verifier: Verifier) -> tuple[float, float]:
    """How far (degrees, 0–180) the query is turned from the frame it registered on, and what the map's measured
    tag offset (`registration.offset`: the tags off the images by b in the aircraft's frame, a camera–GPS lag)
    moves the estimate by there: |R(ψ_q) b − R(ψ_t) b| = 2 |b| sin(turn / 2), 0 flown the same way, 2 |b| the
    other way (metres; NaN where the map measured no significant offset). Where the verifier corrects its
    candidates flown the other way by it (`estimator.tag_offset`), what is left is the correction's own σ, in the
    same proportion."""
    frames = verifier.frames.get(verified.submap)
    if frames is None:
        return float("nan"), float("nan")
    trained = frames.heading_deg(verified.frame)
    turn = abs((float(verified.heading_deg) - trained + 180.0) % 360.0 - 180.0)
    measured = verifier.offset
    if measured is None or not measured.significant or not np.isfinite(turn):
        return turn, float("nan")
    if verifier.correct and turn >= offset.MIN_GAP_DEG:
        return turn, 2.0 * measured.sigma_m * math.sin(math.radians(turn) / 2.0)
    return turn, float(np.linalg.norm(measured.vector(verified.heading_deg) - measured.vector(trained)))


def _lever(verified: Verified, frames: FrameSet | None) -> tuple[float, float]:
    """How far a one-pixel error of the registered frame's fitted pose at its frame's edge moves the estimate
    (metres): 2 D / w, D the estimate's distance from the frame's own tag, w the frame's width in pixels. The frame's
    ground is placed from its pose; an error of its yaw, tilt or height turns, skews or scales that ground about the
    frame's nadir, so the shift grows with the distance from it: nothing for a query under the frame, a ground pixel
    at its edge, and more where the query is placed beside it from the part they share. Also the query's camera
    height over the frame's (the PnP's; NaN where either is unknown). NaN without the frame."""
    if frames is None:
        return float("nan"), float("nan")
    distance = float(np.linalg.norm(np.asarray(verified.en, float)[:2] - frames.track[verified.frame, :2]))
    keypoints = frames.keypoints[verified.frame]
    width = float(max(keypoints.size)) if keypoints is not None else float("nan")
    pose, height = verified.pose, frames.height(verified.frame)
    ratio = float((pose.centre[2] - frames.poses.ground_z) / height) if pose is not None and height > 0 \
        else float("nan")
    return (2.0 * distance / width if width > 0 else float("nan")), ratio


def posed_neighbours(verified: Verified, frames: FrameSet | None) -> float:
    """How many of the registered frame's two neighbours on each side in its sub-map's track have a fitted pose
    (0–4; NaN without the frame's poses): the frames whose pairs pinned its attitude in the pose fit. A frame at its
    sub-map's end is pinned from one side only, and its fitted attitude is the less certain: evidence, for diagnosis
    (no term of σ uses it: docs/confidence.md, "Eighth round, second part")."""
    if frames is None or frames.poses is None:
        return float("nan")
    i, n = verified.frame, len(frames.track)
    return float(sum(frames.poses.known(j) for j in (i - 2, i - 1, i + 1, i + 2) if 0 <= j < n))


def registered_terms(verified: Verified, verifier: Verifier,
                     typical: tuple[float, float] = (float("nan"), float("nan")),
                     georef: MapError | None = None) -> dict[str, float]:
    """The measured terms of a registered estimate (metres, except `inliers`, `registered`, `pose` and `rms_px`);
    `typical` (the map's metres per pixel and height, `typical_scale`) stands in where the registered frame's own
    are implausible (a sub-map whose fitted ground came out at its cameras' height); `georef`: the map's
    `map_error` (computed here when not given)."""
    georef = georef if georef is not None else map_error(verifier)
    pose = verified.pose
    gsd = _sane(float(verified.m_per_px), typical[0])
    formal = pose.sigma_en_m if pose is not None else gsd / math.sqrt(max(verified.inliers, 1))
    frames = verifier.frames.get(verified.submap)
    poses = frames.poses if frames is not None else None
    map_m = float("nan")
    if poses is not None and np.isfinite(poses.tilt_rms):
        height = _sane(float(poses.centres[verified.frame, 2] - poses.ground_z), typical[1])
        map_m = float(height * math.tan(poses.tilt_rms))
    turn, shift = turned_offset(verified, verifier)
    lever, ratio = _lever(verified, frames)
    return {"turn_deg": turn, "offset_m": shift, "offset_measured": float(verifier.offset is not None),
            "lever_m": lever, "height_ratio": ratio, "posed_neighbours": posed_neighbours(verified, frames),
            "gsd_m": gsd, "formal_m": float(formal),
            "spread_m": float(verified.spread_m),
            "rival_m": float(verified.rival_m * verified.rival_share), "rival_distance_m": float(verified.rival_m),
            "map_m": map_m, "pose": float(pose is not None),
            "inliers": float(verified.inliers), "registered": float(verified.registered),
            "rms_px": float(pose.rms_px) if pose is not None else float("nan"),
            "tag_m": georef.tag_m, "georef_m": georef.height_m,
            "untilted_m": math.sqrt(2.0) * georef.tilt_m if pose is None else 0.0}


def candidate_places(verifier: Verifier, candidates: list) -> tuple[np.ndarray, float]:
    """The candidate frames' tags (k, 2) and their median footprint width (metres; NaN where none is known)."""
    frames = verifier.frames
    points = np.array([frames[c.submap].track[c.frame, :2] for c in candidates]).reshape(-1, 2)
    widths = [abs(frames[c.submap].factors[c.frame]) * frames[c.submap].keypoints[c.frame].size[0] for c in candidates]
    widths = [w for w in widths if np.isfinite(w) and w > 0]
    return points, float(np.median(widths)) if widths else float("nan")


def unregistered_terms(verifier: Verifier | None, feature: np.ndarray, en: np.ndarray,
                       track: np.ndarray, everywhere: np.ndarray, candidates: list | None = None) -> dict[str, float]:
    """The terms of an estimate the search placed: its distance from the CNN's candidate frames (`candidates`, where
    the caller searched them already) and their footprint (without a verifier, for maps learnt without keypoints,
    the chosen sub-map's track stands in for the candidates), and from all the map's frames (`everywhere`,
    (m, 2+)), the σ of a frame outside the map."""
    en = np.asarray(en)[:2]
    if verifier is not None and verifier.frames:
        chosen = verifier.candidates(feature) if candidates is None else candidates
        points, footprint = candidate_places(verifier, chosen)
    else:
        points, footprint = np.asarray(track)[:, :2], float("nan")

    def rms(p: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.sum((p - en) ** 2, axis=1)))) if len(p) else float("nan")

    return {"candidates_m": rms(points), "footprint_m": footprint, "map_spread_m": rms(np.asarray(everywhere)[:, :2])}


def _resolved(disagreement: float, resolution: float) -> float:
    """The part of a height disagreement (metres) beyond the fit's resolution, in quadrature: a camera height off by
    one ground pixel moves the footprint's edge by under a pixel, which the keypoints cannot tell from their own
    noise (an exact simulated map's heights sit at 0.3–0.5 of a ground pixel)."""
    if not np.isfinite(resolution):
        return disagreement
    return math.sqrt(max(disagreement * disagreement - resolution * resolution, 0.0))


def _rival(terms: dict[str, float], config: ConfidenceConfig, own: float) -> float:
    """The rival's term, where it lies more than `rival_sigmas` × the registration's `own` σ (every other term) from
    the estimate: nearer, the registration's own uncertainty explains it, and it is the same ground placed by a weaker
    registration. The verifier's agreement (`verify.AGREE_M`, 10 m) is 45–100 ground pixels on the flights it was
    chosen on and 2 on 5 m NAIP flown at 1,350 m, where every weak registration of a neighbour frame "rivals" the
    best 10–90 m away (σ 33 m for 9.6 m errors)."""
    near = terms.get("rival_distance_m", float("inf")) <= config.rival_sigmas * own
    return 0.0 if near else terms["rival_m"]


def _offset_prior(terms: dict[str, float], config: ConfidenceConfig, disagreement: float) -> float:
    """What an offset of the tags the map could not measure moves a turned query by: 2 sin(turn / 2) ×
    `offset_prior_m` (metres; 0 flown the same way as the registered frame, twice the prior the other way). Only on a
    map that measured no offset (flown one way: `registration.offset` needs ground flown both ways; a map that measured
    one carries its own, `turned_offset`) and whose images and tags disagree beyond the fit's resolution (an exact
    simulated GPS, `disagreement` 0, has no offset either). Evidence written before it was measured has no
    `offset_measured`: the map measured one where `offset_m` is a number."""
    measured = terms.get("offset_measured", float(np.isfinite(terms.get("offset_m", float("nan")))))
    turn = terms.get("turn_deg", float("nan"))
    if not config.offset_prior_m > 0 or measured or not np.isfinite(turn) or not disagreement > 0:
        return float("nan")
    return 2.0 * config.offset_prior_m * math.sin(math.radians(turn) / 2.0)


def sigma_m(terms: dict[str, float], config: ConfidenceConfig, registered: bool, outside_map: bool = False) -> float:
    """1-σ horizontal (metres) of an estimate from its terms (see the module docstring). A registered frame flagged
    `outside_map` (its registration placed it off the map's ground, or is weak where its CNN match is too: a chance
    one) takes at least the σ of an unregistered frame outside the map, where its terms hold `map_spread_m` (two
    chance registrations on callas:no-common's far leg, 15 inliers, read 1.4 and 2.0 m, 162 and 167 m off)."""
    if registered and outside_map and np.isfinite(terms.get("map_spread_m", float("nan"))):
        return max(sigma_m(terms, config, True), sigma_m(terms, config, False, True))
    if registered:
        if config.method == "tilt":
            parts = [config.floor_px * terms["gsd_m"], config.tilt_formal_k * terms["formal_m"],
                     config.spread_k * terms["spread_m"], terms["rival_m"], config.map_k * terms["map_m"]]
        else:  # the map's error, measured two ways (the tags' white noise, radial; the height disagreement): the larger
            disagreement = _resolved(terms["georef_m"], config.georef_resolution_px * terms["gsd_m"])
            georef = [g for g in (math.sqrt(2.0) * terms["tag_m"], config.georef_k * disagreement) if np.isfinite(g)]
            misfit = disagreement / terms["gsd_m"]  # in ground pixels: the camera model's misfit where the map lies
            k = math.hypot(config.formal_k, config.misfit_k * misfit) if np.isfinite(misfit) else config.formal_k
            parts = [config.georef_floor_px * terms["gsd_m"], k * terms["formal_m"], k * terms["untilted_m"],
                     max(georef) if georef else float("nan"), terms.get("offset_m", float("nan")),
                     _offset_prior(terms, config, disagreement), config.lever_px * terms.get("lever_m", float("nan"))]
            own = math.sqrt(sum(p * p for p in parts if np.isfinite(p)))
            parts.append(_rival(terms, config, own))
        parts = [p for p in parts if np.isfinite(p)]
        return float(math.sqrt(sum(p * p for p in parts))) if parts else float("nan")
    values = [config.unregistered_k * terms["candidates_m"], config.unregistered_footprints * terms["footprint_m"]]
    if outside_map:  # off the map, the search says nothing: anywhere around it
        footprint = terms["footprint_m"] if np.isfinite(terms["footprint_m"]) else 0.0
        values.append(math.hypot(terms["map_spread_m"], config.outside_footprints * footprint))
    values = [v for v in values if np.isfinite(v)]
    return float(max(values)) if values else float("nan")
