"""A closing sub-map's training cameras: fitted over its registrations, or given a prior pose where none fits.

Each training frame is a pinhole camera at its GPS position whose attitude (roll, pitch, yaw) and the sub-map's
ground height are fitted when the sub-map closes, so that every inlier pair of the registrations between its frames
casts its two rays onto one ground point (`fit_poses`, started from the similarity fit by `fit_submap`). A training
frame that registered with no neighbour (little overlap, a turn, water) gets a prior pose: level, yawed along the
flight direction as the fitted frames are, at their typical height (`with_priors`, the direction by
`track_azimuth`), so a query that registers to it is placed too. With `estimator.pose_anchor_frames` (off by default)
the frames of earlier sub-maps the tag check registered the closing one to are ground control points for its fit
(`Anchor`). The poses themselves, and a query's pose from them, are `skyloc.registration.camera`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy.optimize import least_squares

from skyloc.registration import camera, register

if TYPE_CHECKING:
    from skyloc.registration.tagcheck import TagCheck

PAIR_POINTS = 60  # inlier pairs per registration used by the pose fit (evenly subsampled)
TILT_PRIOR_RAD = math.radians(5.0)  # roll and pitch are pulled towards level with this standard deviation
HEIGHT_PRIOR_M = 3.0  # each frame's height may differ from its GPS altitude by about this much
LOSS_SCALE_PX = 5.0  # pair residuals beyond this (pixels) are down-weighted (soft L1); a prior's σ weighs as much
TAG_PRIOR_M = 2.5  # with anchors: each centre may leave its GPS tag by about this (the tags' white noise, Seneca)
MIN_PRIOR_FRAMES = 5  # fitted frames (earlier sub-maps) needed before unregistered frames get a prior pose


@dataclass
class Anchor:
    """A frame of an earlier sub-map, as that sub-map fixed it (never refitted): its camera centre (ENU), rotation
    (camera → ENU), intrinsics and ground height, the inlier pixels it shares with frame `frame` of the closing
    sub-map (`pixels` in the anchor, `partner` in that frame), and how many frames' tags it stands for (`frames`).
    Its pixels cast on its ground are fixed ground points for the closing fit (not cast on the closing sub-map's
    ground: two rays from wrong tags would meet at a wrong height, and the fit would move its ground, not its
    place)."""

    frame: int
    centre: np.ndarray
    R: np.ndarray
    K: np.ndarray
    ground_z: float
    pixels: np.ndarray
    partner: np.ndarray
    frames: float


def fit_poses(centres: np.ndarray, pairs: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]],
              sizes: np.ndarray, focal: np.ndarray, yaw0: np.ndarray, height0: float,
              anchors: list[Anchor] = (), anchor_cap: float = 0.0) -> camera.Poses:
    """Attitudes, heights and the ground height of a sub-map's frames from the inlier pixel pairs of its
    registrations (`pairs[(i, j)] = (pixels in i, the same points' pixels in j)`).

    Unknowns: per frame roll, pitch, yaw and a height correction; one ground height. Residuals: for every pair
    point, the east/north distance between where frame i's and frame j's rays meet the ground, in pixels (metres
    × focal length / height: in metres a lower ground would shrink every residual, and so the fit would pull
    it up), soft L1; plus weak priors (level camera, height near the GPS altitude), `LOSS_SCALE_PX` per
    standard deviation. `yaw0` (radians, from the similarity factors)
    and `height0` (a typical height above ground) start the fit. Frames in no pair keep NaN angles.

    `anchors` (frames of earlier sub-maps, never refitted; `anchor_cap` > 0) are ground control points: the rays
    of this sub-map's frame through their pixels must meet the earlier frame's ground points, and this sub-map's
    ground height is tied to theirs. With them each centre may leave its tag (east/north, `TAG_PRIOR_M` per
    standard deviation, soft L1 like the rest), so that the sub-map can move as a whole: each anchor weighs, for
    such a shift, what the tag priors of its `frames` frames weigh (all together at most `anchor_cap`); the
    frames' tilts let it move a little further. `anchor_cap` 0: centres fixed at the tags, no anchors (the fit
    before). docs/registration.md, "Eighth round: why the sub-maps disagree".
    """
    n = len(centres)
    anchors = [a for a in anchors if a.frames > 0 and np.isfinite(yaw0[a.frame])] if anchor_cap > 0 else []
    used = sorted({i for pair in pairs for i in pair} | {a.frame for a in anchors})
    poses = camera.Poses(np.full((n, 3), np.nan), np.array(centres, float), np.asarray(focal, float),
                  float(np.median(centres[:, 2]) - height0))
    if not used or not np.isfinite(yaw0[used]).all():
        return poses
    index = {i: k for k, i in enumerate(used)}
    rng = np.random.default_rng(0)
    data = []
    for (i, j), (pi, pj) in pairs.items():
        keep = np.sort(rng.choice(len(pi), PAIR_POINTS, replace=False)) if len(pi) > PAIR_POINTS else slice(None)
        rays_i = camera.pixel_rays(np.asarray(pi, float)[keep], camera.matrix(focal[i], tuple(sizes[i])))
        rays_j = camera.pixel_rays(np.asarray(pj, float)[keep], camera.matrix(focal[j], tuple(sizes[j])))
        data.append((index[i], index[j], rays_i, rays_j, (focal[i] * sizes[i, 0] + focal[j] * sizes[j, 0]) / 2))
    m = len(used)
    base = np.array(centres, float)[used]
    free = anchor_cap > 0  # each centre may leave its tag (σ TAG_PRIOR_M): what the anchors can move
    tied = []
    scale = min(1.0, anchor_cap / sum(a.frames for a in anchors)) if anchors else 0.0
    for a in anchors:
        keep = np.sort(rng.choice(len(a.pixels), PAIR_POINTS, replace=False)) if len(a.pixels) > PAIR_POINTS \
            else slice(None)
        rays_j = camera.pixel_rays(np.asarray(a.partner, float)[keep], camera.matrix(focal[a.frame],
                                                                                       tuple(sizes[a.frame])))
        fixed = _meet(a.centre, camera.pixel_rays(np.asarray(a.pixels, float)[keep], a.K) @ a.R.T, a.ground_z)
        # a common shift s of the sub-map costs the tag priors of n frames n · (LOSS_SCALE_PX / TAG_PRIOR_M · s)²,
        # these rows points · (weight · s)²: equal at this weight (per metre)
        weight = math.sqrt(scale * a.frames / len(rays_j)) * LOSS_SCALE_PX / TAG_PRIOR_M
        tied.append((index[a.frame], fixed, a.ground_z, rays_j, weight))

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        shift = x[4 * m:6 * m].reshape(m, 2) if free else np.zeros((m, 2))
        return x[:3 * m].reshape(m, 3), x[3 * m:4 * m], shift, float(x[-1])

    def residuals(x: np.ndarray) -> np.ndarray:
        att, dz, shift, g = unpack(x)
        rots = [camera.rotation(*a) for a in att]
        at = base + np.column_stack([shift, dz])
        out = []
        for a, b, ra, rb, f_px in data:
            ga = _meet(at[a], ra @ rots[a].T, g)
            gb = _meet(at[b], rb @ rots[b].T, g)
            height = max((at[a, 2] + at[b, 2]) / 2 - g, 1e-3)
            out.append((ga - gb).ravel() * (f_px / height))  # metres on the ground → pixels
        for b, points, z, rb, weight in tied:  # fixed ground points: this frame's rays meet their height there,
            out.append((points - _meet(at[b], rb @ rots[b].T, z)).ravel() * weight)  # and the ground is theirs
            out.append([(g - z) * weight * math.sqrt(len(rb)) * TAG_PRIOR_M / HEIGHT_PRIOR_M])
        out.append(att[:, :2].ravel() * (LOSS_SCALE_PX / TILT_PRIOR_RAD))
        out.append(dz * (LOSS_SCALE_PX / HEIGHT_PRIOR_M))
        if free:
            out.append(shift.ravel() * (LOSS_SCALE_PX / TAG_PRIOR_M))
        return np.concatenate(out)

    x0 = np.concatenate([np.column_stack([np.zeros(m), np.zeros(m), yaw0[used]]).ravel(), np.zeros(m),
                         np.zeros(2 * m if free else 0), [poses.ground_z]])
    fit = least_squares(residuals, x0, loss="soft_l1", f_scale=LOSS_SCALE_PX, x_scale="jac", max_nfev=100,
                        jac_sparsity=_sparsity(data, m, free, [(b, len(rb)) for b, _, _, rb, _ in tied]))
    att, dz, shift, g = unpack(fit.x)
    poses.angles[used] = att
    poses.centres[used, :2] += shift
    poses.centres[used, 2] += dz
    poses.ground_z = g
    poses.tilt_rms = float(np.sqrt(np.mean(att[:, :2] ** 2)))
    return poses


def _sparsity(data: list[tuple[int, int, np.ndarray, np.ndarray, float]], m: int, free: bool = False,
              tied: list[tuple[int, int]] = ()) -> np.ndarray:
    """Which unknowns each residual of `fit_poses` depends on: a pair's rows on its two frames and the ground
    height, a prior's row on its one unknown (finite differences then take a few evaluations, not 4m + 1);
    `free`: with each frame's east/north shift from its tag (2m more unknowns, before the ground height), and
    `tied` (frame, points) the anchors' rows (2 per point and the ground's) on their frame and the ground."""
    width = (6 if free else 4) * m + 1
    rows = []
    for a, b, count in [(a, b, 2 * len(ra)) for a, b, ra, _, _ in data] + [(b, b, 2 * k + 1) for b, k in tied]:
        block = np.zeros((count, width), bool)
        for k in (a, b):
            block[:, 3 * k:3 * k + 3] = True
            block[:, 3 * m + k] = True
            if free:
                block[:, 4 * m + 2 * k:4 * m + 2 * k + 2] = True
        block[:, -1] = True
        rows.append(block)
    priors = np.zeros(((5 if free else 3) * m, width), bool)
    for k in range(m):
        priors[2 * k, 3 * k] = priors[2 * k + 1, 3 * k + 1] = True
        priors[2 * m + k, 3 * m + k] = True
        if free:
            priors[3 * m + 2 * k, 4 * m + 2 * k] = priors[3 * m + 2 * k + 1, 4 * m + 2 * k + 1] = True
    return np.concatenate(rows + [priors])


def _meet(centre: np.ndarray, rays: np.ndarray, ground_z: float) -> np.ndarray:
    """East/north (k, 2) where rays (k, 3, ENU) from `centre` meet the plane up = ground_z (rays pointing up are
    clamped to just below the horizon, so the fit stays smooth)."""
    down = np.minimum(rays[:, 2], -1e-3)
    t = (ground_z - centre[2]) / down
    return centre[:2] + t[:, None] * rays[:, :2]


def fit_submap(centres: np.ndarray, pairs: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]],
               sizes: np.ndarray, focal: np.ndarray, factors: np.ndarray, anchors: list[Anchor] = (),
               anchor_cap: float = 0.0) -> camera.Poses:
    """`fit_poses` started from the similarity fit: each frame's yaw from its pixel → ground factor (the compass
    azimuth of its image "up"), the height from the factors' scale (metres per pixel × focal length in pixels)."""
    up = factors * 1j  # image "up" (0, −1 px) is +1j in east/north-positive pixels
    yaw0 = np.arctan2(up.real, up.imag)
    known = np.isfinite(factors)
    height0 = float(np.median(np.abs(factors[known]) * focal[known] * sizes[known, 0])) if known.any() else 0.0
    usable = {(i, j): p for (i, j), p in pairs.items() if known[i] and known[j]}
    if height0 <= 0:
        usable, anchors = {}, ()
    return fit_poses(centres, usable, sizes, focal, yaw0, height0, anchors, anchor_cap)


def track_azimuth(centres: np.ndarray, straight_deg: float = 0.0) -> np.ndarray:
    """Compass azimuth (radians) of the flight direction at each frame, from its neighbours (NaN for one frame).
    With `straight_deg` > 0 (and three frames or more), only where the frame lies on a straight run of three
    frames (the path turning by at most that between the run's two segments): centred on it (the direction from
    the frame before to the one after), else ending or starting at it (the direction of its segment in the run);
    NaN elsewhere, and where two such runs disagree (a line's last frame before a U-turn to a straight return).
    A sub-map's frames are consecutive in what was learnt, not in the flight: where frames between them were left
    out (a split, `submap.min_spacing_m`) or the flight turns onto its next line, a frame's neighbours can lie on
    another line, and their direction is not its heading (Seneca: 12 of 125 prior poses yawed 45–180° off the
    aircraft's course)."""
    n = len(centres)
    if n < 2:
        return np.full(n, np.nan)
    ahead = centres[np.minimum(np.arange(n) + 1, n - 1), :2] - centres[np.maximum(np.arange(n) - 1, 0), :2]
    azimuth = np.arctan2(ahead[:, 0], ahead[:, 1])
    if straight_deg <= 0 or n < 3:
        return azimuth
    step = np.diff(centres[:, :2], axis=0)
    segment = np.arctan2(step[:, 0], step[:, 1])  # segment k: frame k → k + 1
    limit = math.radians(straight_deg)
    straight = np.abs(np.angle(np.exp(1j * np.diff(segment)))) <= limit  # the run of frames k, k + 1, k + 2
    out = np.full(n, np.nan)
    for k in range(n):  # the runs centred on k, ending at it, starting at it: the first, unless two disagree
        runs = ((k - 1, azimuth[k]), (k - 2, segment[k - 1] if k >= 1 else np.nan),
                (k, segment[k] if k < n - 1 else np.nan))
        found = [value for run, value in runs if 0 <= run < n - 2 and straight[run]]
        if found and all(abs(np.angle(np.exp(1j * (v - found[0])))) <= limit for v in found):
            out[k] = found[0]
    return out


def yaw_offsets(poses: camera.Poses, frames: np.ndarray, straight_deg: float = 0.0) -> np.ndarray:
    """Yaw less the flight direction, wrapped to (−π, π], of the frames a boolean mask selects (NaN where the
    direction is not known: `track_azimuth`)."""
    return np.angle(np.exp(1j * (poses.angles[frames, 2] - track_azimuth(poses.centres, straight_deg)[frames])))


def with_priors(poses: camera.Poses, height: float, yaw_offset: float,
                straight_deg: float = 0.0) -> tuple[camera.Poses, np.ndarray]:
    """Frames the fit left without a pose (no registration with a neighbour: little overlap, a turn, water) get
    a level camera whose yaw is the flight direction plus `yaw_offset` (the camera's mounting and the crab
    angle, as fitted on earlier frames), where that direction is known (`track_azimuth` with `straight_deg`:
    not at a turn); the others stay unposed. The ground height is the sub-map's fitted one, or else the GPS
    altitude less `height` (the typical height above ground fitted earlier). Returns the poses and which
    frames got a prior."""
    prior = ~np.isfinite(poses.angles).all(axis=1)
    if prior.all():
        poses.ground_z = float(np.median(poses.centres[:, 2]) - height)
    azimuth = track_azimuth(poses.centres, straight_deg)
    prior &= np.isfinite(azimuth)
    poses.angles[prior] = np.column_stack([np.zeros(prior.sum()), np.zeros(prior.sum()), azimuth[prior] + yaw_offset])
    return poses, prior


@dataclass
class SessionPoses:
    """A learning session's sub-map cameras, each sub-map's fitted as it closes: what the frames fitted so far say
    (their heights above the ground and yaws less the flight direction) checks the next fits (`camera.sane`, with
    `check_fit`) and gives their unregistered frames prior poses, once `MIN_PRIOR_FRAMES` are fitted."""

    check_fit: bool
    straight_deg: float  # `estimator.prior_straight_deg` (`track_azimuth`)
    heights: list[float] = field(default_factory=list)  # fitted heights above ground of this session's posed frames
    yaw_offsets: list[float] = field(default_factory=list)  # their yaw less the flight direction (radians)
    anchor_cap: float = 0.0  # `estimator.pose_anchor_frames`: the most frames an earlier sub-map's anchors weigh
    weight: float = 0.0  # what the sub-map fitted last weighs as anchors (its fitted frames and its anchors', capped)
    fitted: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # the last sub-map's fitted frames
    # with anchors, per frame written: its fitted camera (centre, rotation, intrinsics, ground height) or None; per
    # sub-map written: what it weighs as anchors (`remember`, `anchors`)
    earlier: list[tuple[np.ndarray, np.ndarray, np.ndarray, float] | None] = field(default_factory=list)
    earlier_weights: list[float] = field(default_factory=list)

    def fit(self, track: np.ndarray, pairs: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], sizes: np.ndarray,
            focal: np.ndarray, factors: np.ndarray, exact: list[np.ndarray | None],
            ground_z: float | None, anchors: list[Anchor] = ()) -> camera.Poses:
        """A closing sub-map's cameras (`fit_submap` from its similarity `factors`); frames with an `exact` attitude
        (a prior map's rendered views, over the ground at `ground_z`) keep it; frames without a registration get a
        prior pose from what earlier sub-maps fitted (`with_priors`), and then a factor from it (in `factors`).
        `anchors` (earlier sub-maps' frames where they overlap) weigh their `frames`, up to `anchor_cap` in all."""
        fixed = np.array([a is not None for a in exact])
        anchors = list(anchors) if self.anchor_cap > 0 else []
        poses = fit_submap(track, pairs, sizes, focal, factors, anchors, self.anchor_cap)
        if fixed.any():  # rendered views: their exact poses, over the ground they were rendered on
            poses.angles[fixed] = np.array([a for a in exact if a is not None])
            poses.centres[fixed] = track[fixed]
            poses.ground_z = ground_z
            factors[fixed] = camera.factors(poses, sizes)[fixed]
            if not np.isfinite(poses.tilt_rms):
                poses.tilt_rms = float(np.sqrt(np.mean(poses.angles[fixed, :2] ** 2)))
        fitted = np.isfinite(poses.angles).all(axis=1) & ~fixed
        if self.check_fit and len(self.heights) >= MIN_PRIOR_FRAMES:
            bad = fitted & ~camera.sane(poses, float(np.median(self.heights)))  # they get prior poses (below)
            poses.angles[bad] = np.nan
            poses.centres[bad, 2] = track[bad, 2]
            fitted &= ~bad  # (tilt_rms keeps their tilts: it says how far this sub-map's GPS and images disagree)
        if len(self.heights) >= MIN_PRIOR_FRAMES:  # enough fitted before to trust their height and yaw
            offsets = np.array(self.yaw_offsets)
            offsets = offsets[np.isfinite(offsets)]
            offset = float(np.angle(np.mean(np.exp(1j * offsets)))) if len(offsets) else 0.0
            poses, prior = with_priors(poses, float(np.median(self.heights)), offset, self.straight_deg)
            factors[prior] = camera.factors(poses, sizes)[prior]
        tied = sum(a.frames for a in anchors if fitted[a.frame])
        self.weight = min(self.anchor_cap, float(fitted.sum()) + tied)
        self.fitted = fitted
        self.heights.extend(poses.centres[fitted, 2] - poses.ground_z)
        self.yaw_offsets.extend(yaw_offsets(poses, fitted, self.straight_deg))
        return poses

    def remember(self, poses: camera.Poses | None, wrong: np.ndarray, keypoints: list[register.Keypoints]) -> None:
        """The sub-map just written (its poses as stored; `wrong` tags none): its fitted frames' cameras and its
        weight, for the anchors of the sub-maps that close after it."""
        fitted = self.fitted & ~wrong if poses is not None else np.zeros(len(wrong), bool)
        self.earlier += [(poses.centres[k].copy(), camera.rotation(*poses.angles[k]),
                          camera.matrix(poses.focal[k], tuple(keypoints[k].size)), poses.ground_z)
                         if fitted[k] else None for k in range(len(wrong))]
        self.earlier_weights.append(self.weight if poses is not None else 0.0)

    def anchors(self, tags: TagCheck, wrong: np.ndarray, factors: np.ndarray,
                keypoints: list[register.Keypoints]) -> list[Anchor]:
        """The tag check's registrations of the closing sub-map's frames (not `wrong`) to earlier frames flown the
        same way (`TagCheck.found`), where those have a fitted pose, as anchors: each earlier sub-map weighs what it
        weighed when written, shared among its anchors. A frame that registered with none of its own sub-map gets its
        factor (in `factors`) from the earlier frame's, and so its pose is fitted on the anchors, not a level prior."""
        kept = [(k, i, r) for k, i, r in tags.found if not wrong[k] and self.earlier[i] is not None]
        per_submap: dict[int, int] = {}
        for _, i, _ in kept:
            per_submap[int(tags.where[i, 0])] = per_submap.get(int(tags.where[i, 0]), 0) + 1
        anchors = []
        for k, i, r in kept:
            centre, R, K, ground_z = self.earlier[i]
            s = int(tags.where[i, 0])
            anchors.append(Anchor(k, centre, R, K, ground_z, r.train_xy, r.query_xy,
                                  self.earlier_weights[s] / per_submap[s]))
            if not np.isfinite(factors[k]) and np.isfinite(tags.factors[i]):
                factors[k] = tags.factors[i] * register.relation(r, keypoints[k], tags.keypoints(i))[2]
        return anchors
