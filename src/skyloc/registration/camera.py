"""The camera model: each training frame's pose over a ground plane, and the query's pose (PnP) from them.

The similarity placement (`skyloc.registration.register.place`) assumes each frame's GPS lies under its image centre. A
camera without a gimbal tilts with the aircraft: at height h a tilt θ moves the image centre h·tan θ away from
the GPS point (a fixed-wing banking 10° at 50 m: 9 m). Here each training frame is a pinhole camera at its GPS
position whose attitude (roll, pitch, yaw) and the sub-map's ground height are fitted when the sub-map closes
(`Poses`, fitted by `skyloc.registration.posefit`, which also gives a frame that registered with no neighbour a
prior pose). A query's inlier matches to those frames then become ground points, and its camera's position (east,
north and height) and attitude come from one PnP over all agreeing candidates (`locate`). Intrinsics (the focal
length, in image widths) come from `skyloc.registration.intrinsics`; `matrix` makes K of them.

Attitude convention (the simulator's, `skyloc.sim.render.camera_rotation`): the camera looks down the body's z
axis, image "up" is the nose; aerospace roll, pitch, yaw (ZYX, north-east-down), yaw the compass azimuth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy.optimize import least_squares

MIN_PNP_INLIERS = 12
QUERY_TILT_RANGE_RAD = (math.radians(1.0), math.radians(10.0))  # the query's tilt prior: see `locate`
# ... and where the aircraft says its attitude (`skyloc.hint.Hint`): roll and pitch pulled to it with this standard
# deviation (an autopilot's attitude estimate and a camera mount's alignment: a few tenths of a degree)
ATTITUDE_HINT_RAD = math.radians(0.25)
RANSAC_PX = 3.0  # the ground → image homography's inlier threshold, at the registration's image size
GROUP_SHARE = 0.5  # a training frame's matches enter a joint pose only if the consensus keeps this share of them
MAX_RMS_PX = 2.0  # a pose whose inliers reproject worse than this is not trusted (Seneca: 0.8–1.9 px)
LEVEL_SIGMA_RAD = math.radians(0.01)  # a pose "held level": roll and pitch pinned to 0 (`locate`'s `tilt_limit_deg`)
LEVEL_RMS_RATIO = 1.5  # ... taken where it reprojects the inliers within this factor of the tilted pose's RMS
ONE_HEADING_DEG = 20.0  # a sub-map whose fitted yaws lie (median) closer to their mean: flown one way (`one_heading`)
MAX_TILT_DEG = 20.0  # a query pose tilted more is not trusted (Seneca's fitted training frames: |tilt| p90 ~10°)
HEIGHT_RANGE = (0.6, 1.6)  # the query's height over the training frames' (the same flight, about the same height)
FD_STEP = np.finfo(np.float64).eps ** 0.5  # scipy's relative step for 2-point differences (`_level_prior`)
_BODY_TO_CAMERA = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
_NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation camera → ENU (columns: camera x right, y down, z optical axis) from body angles in radians."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return _NED_TO_ENU @ rz @ ry @ rx @ _BODY_TO_CAMERA


def angles(R: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) in radians of a camera → ENU rotation (the inverse of `rotation`)."""
    body = _NED_TO_ENU.T @ R @ _BODY_TO_CAMERA.T  # body → NED = Rz(yaw) Ry(pitch) Rx(roll)
    pitch = math.asin(float(np.clip(-body[2, 0], -1.0, 1.0)))
    return np.array([math.atan2(body[2, 1], body[2, 2]), pitch, math.atan2(body[1, 0], body[0, 0])])


def matrix(focal: float, size: tuple[int, int]) -> np.ndarray:
    """K for a focal length of `focal` image widths, principal point at the centre of an image of `size` (w, h)."""
    f = focal * size[0]
    return np.array([[f, 0.0, (size[0] - 1) / 2.0], [0.0, f, (size[1] - 1) / 2.0], [0.0, 0.0, 1.0]])


@dataclass
class Poses:
    """A sub-map's cameras: per frame (roll, pitch, yaw) radians (NaN where not fitted), camera centre (ENU, its
    GPS with the fitted height), focal length in image widths; the ground plane's height (ENU up, metres) and
    the fitted frames' RMS roll and pitch (radians: how much this aircraft's camera tilts; NaN when none)."""

    angles: np.ndarray  # (n, 3)
    centres: np.ndarray  # (n, 3)
    focal: np.ndarray  # (n,)
    ground_z: float
    tilt_rms: float = float("nan")
    fixed: np.ndarray | None = None  # (n,) frames whose pose is exact, not fitted (a prior map's views)

    @property
    def tilts_deg(self) -> np.ndarray:
        """Each frame's tilt off nadir (degrees, from its roll and pitch; NaN where its pose is unknown)."""
        return np.degrees(np.arccos(np.clip(np.cos(self.angles[:, 0]) * np.cos(self.angles[:, 1]), -1.0, 1.0)))

    @property
    def tilt_max_deg(self) -> float:
        """The largest tilt off nadir (degrees) of the frames whose poses were fitted (NaN where none was)."""
        if not np.isfinite(self.tilt_rms):
            return float("nan")
        return float(self.tilts_deg[np.isfinite(self.angles).all(axis=1)].max())

    def known(self, i: int) -> bool:
        return bool(np.isfinite(self.angles[i]).all())

    def ground(self, i: int, xy: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """Where frame i's pixels (k, 2) of an image of `size` lie on the ground: (k, 3) ENU."""
        return _cast(self.centres[i], rotation(*self.angles[i]), matrix(self.focal[i], size), xy, self.ground_z)


def _cast(centre: np.ndarray, R: np.ndarray, K: np.ndarray, xy: np.ndarray, ground_z: float) -> np.ndarray:
    """Rays through pixels (k, 2) from a camera at `centre` onto the plane up = ground_z: (k, 3) ENU (NaN for rays
    that do not point down)."""
    rays = pixel_rays(np.asarray(xy, float), K) @ R.T
    down = rays[:, 2] < -1e-6
    t = np.where(down, (ground_z - centre[2]) / np.where(down, rays[:, 2], -1.0), np.nan)
    return centre + t[:, None] * rays


def pixel_rays(xy: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Rays (k, 3, camera axes, unit depth) through pixels (k, 2) of a camera with intrinsics K."""
    return np.column_stack([xy, np.ones(len(xy))]) @ np.linalg.inv(K).T


@dataclass
class QueryPose:
    """The query camera from PnP: centre (ENU metres), attitude (roll, pitch, yaw radians), heading (degrees,
    compass azimuth of the image's "up"), tilt off nadir (degrees), PnP inliers and their RMS reprojection (px),
    and the centre's formal east/north covariance (m², from the fit's Jacobian and residuals: what the matches'
    pixel noise alone would move it by; `skyloc.confidence` scales it into `sigma_m`)."""

    centre: np.ndarray
    angles: np.ndarray
    heading_deg: float
    tilt_deg: float
    inliers: int
    rms_px: float
    cov_en: np.ndarray = field(default_factory=lambda: np.full((2, 2), np.nan))
    sigma_up_m: float = float("nan")  # the centre's formal vertical 1-σ (m), from the same fit

    @property
    def sigma_en_m(self) -> float:
        """Horizontal formal 1-σ (metres): the root of the east and north variances' sum."""
        return float(np.sqrt(max(np.trace(self.cov_en), 0.0)))


def locate(image_xy: np.ndarray, ground: np.ndarray, K: np.ndarray, tilt_rms: float = float("nan"),
           attitude: tuple[float, float] = (float("nan"), float("nan")),
           groups: np.ndarray | None = None, tilt_limit_deg: float = float("nan")) -> QueryPose | None:
    """The camera that sees ground points (m, 3, ENU, near one plane) at pixels (m, 2): a RANSAC homography
    ground → image decomposed with K, refined by iterative PnP on its inliers, then with roll and pitch pulled
    towards level with the standard deviation `tilt_rms` (the training frames' fitted tilts, clipped to
    `QUERY_TILT_RANGE_RAD`): matches from a part of the image hardly tell a tilt from a shift, and the map says
    how much this camera tilts (a gimbal: about 1°; a fixed-wing without one: about 5°). Where the aircraft says
    its `attitude` (roll, pitch radians), they are pulled to it instead, within `ATTITUDE_HINT_RAD`. `groups` (m,):
    which training frame each match's ground point came from: a frame of which the consensus keeps under
    GROUP_SHARE of its matches is left out, and the pose refitted on the others' (`_consistent_groups`). A pose tilted
    more than `tilt_limit_deg` is refitted held level (`LEVEL_SIGMA_RAD`), and the level pose returned where its
    inliers reproject within LEVEL_RMS_RATIO of the tilted pose's RMS: the matches do not demand the tilt, which
    traded for a shift (`docs/registration.md`, "Eighth round: tilt for shift"). None with too few inliers."""
    ok = np.isfinite(ground).all(axis=1)
    image_xy, ground = np.asarray(image_xy, np.float64)[ok], ground[ok]
    if len(ground) < MIN_PNP_INLIERS:
        return None
    origin = np.array([*np.median(ground[:, :2], axis=0), np.median(ground[:, 2])])
    local = ground - origin
    H, mask = cv2.findHomography(local[:, :2], image_xy, cv2.RANSAC, RANSAC_PX)
    if H is None or int(mask.sum()) < MIN_PNP_INLIERS:
        return None
    inliers = mask.ravel().astype(bool)
    if groups is not None and len(np.unique(groups := np.asarray(groups)[ok])) > 1:
        whole = _consistent_groups(inliers, groups)
        if not whole.all():  # a frame the consensus mostly left out: the pose of the others, all their matches
            return locate(image_xy[whole], ground[whole], K, tilt_rms, attitude, groups[whole],
                          tilt_limit_deg) if whole.any() else None
    A = np.linalg.inv(K) @ H
    scale = 2.0 / (np.linalg.norm(A[:, 0]) + np.linalg.norm(A[:, 1]))
    if A[2, 2] * scale < 0:  # the plane must lie in front of the camera
        scale = -scale
    r1, r2, t = A[:, 0] * scale, A[:, 1] * scale, A[:, 2] * scale
    u, _, vt = np.linalg.svd(np.column_stack([r1, r2, np.cross(r1, r2)]))
    world_to_camera = u @ vt
    if np.linalg.det(world_to_camera) < 0:
        return None
    rvec, _ = cv2.Rodrigues(world_to_camera)
    obj, img = local[inliers], image_xy[inliers]
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, rvec, t.reshape(3, 1), useExtrinsicGuess=True,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None
    world_to_camera = cv2.Rodrigues(rvec)[0]
    sigma = float(np.clip(tilt_rms, *QUERY_TILT_RANGE_RAD)) if np.isfinite(tilt_rms) else QUERY_TILT_RANGE_RAD[1]
    level = np.zeros(2)
    if np.isfinite(attitude).all():
        level, sigma = np.asarray(attitude, float), ATTITUDE_HINT_RAD
    start = world_to_camera.T, (-world_to_camera.T @ tvec).ravel()
    R, centre, cov = _level_prior(obj, img, K, *start, sigma, level)
    rms, tilt = _rms(obj, img, K, R, centre), _tilt_deg(R)
    if tilt > tilt_limit_deg and not np.isfinite(attitude).all():  # (never with the limit NaN)
        held = _level_prior(obj, img, K, *start, LEVEL_SIGMA_RAD)
        if _rms(obj, img, K, *held[:2]) <= LEVEL_RMS_RATIO * rms:
            (R, centre, cov), rms, tilt = held, _rms(obj, img, K, *held[:2]), _tilt_deg(held[0])
    centre = origin + centre
    up = R @ [0.0, -1.0, 0.0]
    return QueryPose(centre, angles(R), float(np.mod(math.degrees(math.atan2(up[0], up[1])), 360.0)), tilt,
                     int(inliers.sum()), rms, cov[:2, :2], float(np.sqrt(max(cov[2, 2], 0.0))))


def _consistent_groups(inliers: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Which matches belong to a group (a training frame's) of which the homography keeps at least GROUP_SHARE.

    Each frame's ground points carry that frame's own pose error, so where two frames' fitted poses disagree by
    more than the RANSAC threshold the consensus is one frame's matches plus a few of the other's that fit it by
    chance. Those few sit elsewhere in the image and decide the tilt against a shift: on Brighton's DJI_0032 the
    consensus kept 22 of one frame's 29 matches (a 181 × 77 px patch) and 9 of another's 20, and placed the camera
    12.7° tilted, 8.9 m off, where each frame alone gives 3.7 and 0.3 m (`docs/confidence.md`, "Seventh round")."""
    kept = np.zeros(len(groups), bool)
    for g in np.unique(groups):
        own = groups == g
        kept |= own & (inliers[own].sum() >= GROUP_SHARE * own.sum())
    return kept


def _rms(points: np.ndarray, pixels: np.ndarray, K: np.ndarray, R: np.ndarray, centre: np.ndarray) -> float:
    """RMS reprojection error (px) of ENU points at their pixels for a camera (rotation camera → ENU, centre)."""
    return float(np.sqrt(np.mean(np.sum((_project(points, K, R, centre) - pixels) ** 2, axis=1))))


def _tilt_deg(R: np.ndarray) -> float:
    """The optical axis's angle off nadir (degrees) of a camera → ENU rotation."""
    return math.degrees(math.acos(float(np.clip(-R[2, 2], -1.0, 1.0))))


def _project(points: np.ndarray, K: np.ndarray, R: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Pixels (m, 2) of ENU points seen by a camera (camera → ENU rotation R, centre)."""
    p = (points - centre) @ R @ K.T
    return p[:, :2] / p[:, 2:3]


def _level_prior(points: np.ndarray, pixels: np.ndarray, K: np.ndarray, R: np.ndarray, centre: np.ndarray,
                 sigma: float, level: np.ndarray = np.zeros(2)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pose (camera → ENU rotation, centre) minimising the inliers' reprojection errors (pixels) plus roll
    and pitch off `level` over `sigma` (radians): a prior of a level (or the known) attitude, one pixel per
    standard deviation (soft L1).
    Also the centre's (east, north, up) covariance: (JᵀJ)⁻¹ of the fit scaled by its residual variance per pixel."""
    def seen(R: np.ndarray, offsets: np.ndarray, x: np.ndarray) -> np.ndarray:  # `offsets`: points − x[3:]
        p = offsets @ R @ K.T  # as `_project`
        return np.concatenate([(p[:, :2] / p[:, 2:3] - pixels).ravel(), (x[:2] - level) / sigma])

    last: list[np.ndarray] = []  # the point scipy evaluated last and its residuals: the Jacobian's f0

    def residuals(x: np.ndarray) -> np.ndarray:
        last[:] = [x.copy(), seen(rotation(*x[:3]), points - x[3:], x)]
        return last[1]

    def jacobian(x: np.ndarray) -> np.ndarray:
        """scipy's own 2-point finite differences (`approx_derivative`, to the bit), without its overhead and with
        what a column leaves unchanged computed once: the rotation for the centre's columns, the offsets for the
        angles'."""
        f0 = last[1] if last and np.array_equal(last[0], x) else residuals(x)
        h = FD_STEP * ((x >= 0).astype(float) * 2 - 1) * np.maximum(1.0, np.abs(x))
        R, offsets = rotation(*x[:3]), points - x[3:]
        J = np.empty((len(x), len(f0)))
        for i in range(len(x)):
            x1 = np.copy(x)
            x1[i] = x[i] + h[i]
            f = seen(rotation(*x1[:3]), offsets, x1) if i < 3 else seen(R, points - x1[3:], x1)
            J[i] = (f - f0) / ((x[i] + h[i]) - x[i])
        return J.T

    start = angles(R)
    if level.any():  # start from the known attitude: the homography's tilt is what is poorly determined
        start[:2] = level
    fit = least_squares(residuals, np.concatenate([start, centre]), jacobian, loss="soft_l1", f_scale=1.0,
                        max_nfev=100)
    m = 2 * len(points)
    variance = float(np.sum(fit.fun[:m] ** 2)) / max(m - 6, 1)
    try:
        cov = np.linalg.inv(fit.jac.T @ fit.jac)[3:, 3:] * max(variance, 1e-6)
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), np.nan)
    return rotation(*fit.x[:3]), fit.x[3:], cov


def plausible(pose: QueryPose, heights: np.ndarray, ground_z: float) -> bool:
    """A PnP pose to trust: enough inliers, small reprojection error, near nadir, about the training height."""
    height = pose.centre[2] - ground_z
    typical = float(np.median(heights))
    return (pose.inliers >= MIN_PNP_INLIERS and pose.rms_px <= MAX_RMS_PX and pose.tilt_deg <= MAX_TILT_DEG
            and HEIGHT_RANGE[0] * typical <= height <= HEIGHT_RANGE[1] * typical)


def sane(poses: Poses, typical_height: float) -> np.ndarray:
    """Which frames' fitted poses are physically plausible: tilted at most MAX_TILT_DEG, at a height above the
    ground within HEIGHT_RANGE of `typical_height` (the earlier sub-maps'). A sub-map whose registrations contradict
    its GPS (chance or banked-turn registrations) can fit a frame 20° tilted at four times the flight's height."""
    height = poses.centres[:, 2] - poses.ground_z
    tilt = poses.tilts_deg
    with np.errstate(invalid="ignore"):
        return ((tilt <= MAX_TILT_DEG) & (height >= HEIGHT_RANGE[0] * typical_height)
                & (height <= HEIGHT_RANGE[1] * typical_height))


def learnt_heights(poses: Poses, track: np.ndarray) -> tuple[float, float]:
    """The heights (ENU up, lowest and highest) a sub-map's frames were learnt at: their GPS heights, widened by
    the camera model's height error on those frames (the RMS of each posed frame's fitted height less its GPS
    one). A query whose pose lies outside flies a height the sub-map never learnt; inside, the pose cannot tell
    it from one that does."""
    known = np.isfinite(poses.angles).all(axis=1)
    z = np.asarray(track, float)[:, 2]
    error = float(np.sqrt(np.mean((poses.centres[known, 2] - z[known]) ** 2))) if known.any() else 0.0
    return float(z.min()) - error, float(z.max()) + error


def pack(poses: Poses) -> dict[str, np.ndarray]:
    """A sub-map's poses as plain arrays for its refine arrays (`skyloc.registration.packing.pack`)."""
    return {"pose_angles": poses.angles.astype(np.float64), "pose_centres": poses.centres.astype(np.float64),
            "pose_focal": poses.focal.astype(np.float64), "pose_ground_z": np.array([poses.ground_z]),
            "pose_tilt_rms": np.array([poses.tilt_rms])}


def unpack(arrays: dict[str, np.ndarray]) -> Poses | None:
    """The poses stored with a sub-map, or None for maps learnt without them."""
    if "pose_angles" not in arrays:
        return None
    return Poses(np.asarray(arrays["pose_angles"], float), np.asarray(arrays["pose_centres"], float),
                 np.asarray(arrays["pose_focal"], float), float(arrays["pose_ground_z"][0]),
                 float(arrays["pose_tilt_rms"][0]),
                 np.asarray(arrays["pose_fixed"], bool) if "pose_fixed" in arrays else None)


def yaw_spread_deg(poses: Poses) -> float:
    """The fitted frames' median angle (degrees) off their mean yaw: small for a sub-map flown one way (the median:
    a frame fitted at the turn does not make a line observe its roll)."""
    yaw = poses.angles[np.isfinite(poses.angles).all(axis=1), 2]
    if not len(yaw):
        return float("nan")
    turn = np.exp(1j * yaw)
    return math.degrees(float(np.median(np.abs(np.angle(turn * np.conj(turn.mean()))))))


def one_heading(poses: Poses) -> bool:
    """Whether a sub-map's fitted frames (at least two, none exact) were all flown one way (`ONE_HEADING_DEG`): a roll
    common to them moves all their ground the same way, by h·tan(roll), which their GPS baselines cannot see. A turn,
    or lines flown both ways, turns that shift with the heading, and the tags do see it; frames with exact poses (a
    prior map's views, `Poses.fixed`) pin it."""
    return bool(np.isfinite(poses.tilt_rms) and (poses.fixed is None or not poses.fixed.any())
                and np.isfinite(poses.angles).all(axis=1).sum() >= 2 and yaw_spread_deg(poses) < ONE_HEADING_DEG)


def roll_spread_deg(submaps: list[Poses]) -> float:
    """How much the camera really rolls (degrees): the fitted frames' roll about their own sub-map's mean, pooled over
    the sub-maps with two fitted frames or more and none exact (a gimbal held level: under 1°; an aircraft without
    one: a few degrees). NaN where no sub-map has two."""
    squares, dof = 0.0, 0
    for poses in submaps:
        if not np.isfinite(poses.tilt_rms) or (poses.fixed is not None and poses.fixed.any()):
            continue
        roll = poses.angles[np.isfinite(poses.angles).all(axis=1), 0]
        if len(roll) >= 2:
            squares, dof = squares + float(np.sum((roll - roll.mean()) ** 2)), dof + len(roll) - 1
    return math.degrees(math.sqrt(squares / dof)) if dof else float("nan")


def unrolled(poses: Poses, beyond_deg: float) -> Poses:
    """The poses with their fitted frames' common (mean) roll taken off where they were all flown one way
    (`one_heading`) and it is larger than `beyond_deg`, else as they are. For a camera held level within
    `beyond_deg` (`roll_spread_deg`), a whole line's common roll beyond it is not the camera's, and the tags cannot
    have seen it (docs/registration.md, "Eighth round: the roll a one-way line cannot see")."""
    known = np.isfinite(poses.angles).all(axis=1)
    if not one_heading(poses) or not abs(math.degrees(float(poses.angles[known, 0].mean()))) > beyond_deg:
        return poses
    out = poses.angles.copy()
    out[known, 0] -= out[known, 0].mean()
    return replace(poses, angles=out)


def unroll_map(fitted: dict[int, Poses], limit_deg: float) -> dict[int, Poses]:
    """A map's sub-maps' poses (by id) for the query: where their rolls spread (pooled, `roll_spread_deg`) less than
    `limit_deg`, the camera is held level, and each sub-map flown one way whose common roll exceeds that spread has it
    taken off (`unrolled`); else the poses as fitted (`estimator.unroll_spread_deg`)."""
    spread = roll_spread_deg(list(fitted.values()))
    return {k: unrolled(p, spread) if spread < limit_deg else p for k, p in fitted.items()}


def factors(poses: Poses, sizes: np.ndarray) -> np.ndarray:
    """The similarity placement's pixel → ground factor (complex metres per east/north-positive pixel) that a
    frame's pose implies at its image centre, for a nadir camera: scale h / f, turned by the yaw."""
    height = poses.centres[:, 2] - poses.ground_z
    return height / (poses.focal * sizes[:, 0]) * np.exp(-1j * poses.angles[:, 2])
