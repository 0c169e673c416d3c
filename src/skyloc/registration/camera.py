"""The camera model: intrinsics, each training frame's pose over a ground plane, and the query's pose (PnP).

The similarity placement (`skyloc.registration.register.place`) assumes each frame's GPS lies under its image centre. A
camera without a gimbal tilts with the aircraft: at height h a tilt θ moves the image centre h·tan θ away from
the GPS point (a fixed-wing banking 10° at 50 m: 9 m). Here each training frame is a pinhole camera at its GPS
position whose attitude (roll, pitch, yaw) and the sub-map's ground height are fitted when the sub-map closes,
so that every inlier pair of the registrations between its frames casts its two rays onto one ground point.
A query's inlier matches to those frames then become ground points, and its camera's position (east, north and
height) and attitude come from one PnP over all agreeing candidates (`locate`). A training frame that registered
with no neighbour (little overlap, a turn, water) gets a prior pose: level, yawed along the flight direction as
the fitted frames are, at their typical height (`with_priors`), so a query that registers to it is placed too.

Intrinsics (horizontal focal length over image width, so one number fits any decoded size): the config's
`camera_fov_deg`, else a manifest's `fov_deg` column (the simulator writes it), else EXIF (focal length over a
known sensor width, the focal plane resolution, or the 35 mm equivalent), else `DEFAULT_FOV_DEG`. A wrong focal
length moves the placement little: the fitted ground height takes up the scale (h / f is what the GPS baselines
fix) and a tilt is fitted in pixels, so h·tan θ stays about what the images show (measured with 60° instead of
EXIF's: Seneca, 71°, median 8.9 → 9.3 m; Brighton, 81°, 1.6 → 1.8 m). With EXIF's focal length Brighton's fitted
height above ground is 39.4 m, DJI's RelativeAltitude 40 m.

Attitude convention (the simulator's, `skyloc.sim.render.camera_rotation`): the camera looks down the body's z
axis, image "up" is the nose; aerospace roll, pitch, yaw (ZYX, north-east-down), yaw the compass azimuth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import exifread
import numpy as np
from scipy.optimize import least_squares

DEFAULT_FOV_DEG = 60.0  # horizontal, when nothing says (see the module docstring: placement depends on it little)
# Sensor widths (mm) of the cameras in ../shared/data (1/2.3" sensors), by EXIF model
SENSOR_WIDTH_MM = {"canon powershot elph 300 hs": 6.17, "fc300s": 6.17}
PAIR_POINTS = 60  # inlier pairs per registration used by the pose fit (evenly subsampled)
TILT_PRIOR_RAD = math.radians(5.0)  # roll and pitch are pulled towards level with this standard deviation
HEIGHT_PRIOR_M = 3.0  # each frame's height may differ from its GPS altitude by about this much
LOSS_SCALE_PX = 5.0  # pair residuals beyond this (pixels) are down-weighted (soft L1); a prior's σ weighs as much
MIN_PNP_INLIERS = 12
QUERY_TILT_RANGE_RAD = (math.radians(1.0), math.radians(10.0))  # the query's tilt prior: see `locate`
# ... and where the aircraft says its attitude (`skyloc.hint.Hint`): roll and pitch pulled to it with this standard
# deviation (an autopilot's attitude estimate and a camera mount's alignment: a few tenths of a degree)
ATTITUDE_HINT_RAD = math.radians(0.25)
RANSAC_PX = 3.0  # the ground → image homography's inlier threshold, at the registration's image size
MAX_RMS_PX = 2.0  # a pose whose inliers reproject worse than this is not trusted (Seneca: 0.8–1.9 px)
MAX_TILT_DEG = 20.0  # a query pose tilted more is not trusted (Seneca's fitted training frames: |tilt| p90 ~10°)
MIN_PRIOR_FRAMES = 5  # fitted frames (earlier sub-maps) needed before unregistered frames get a prior pose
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


def focal_from_fov(fov_deg: float) -> float:
    """Focal length in image widths of a horizontal field of view."""
    return 0.5 / math.tan(math.radians(fov_deg) / 2.0)


def focal_from_exif(path: Path) -> float | None:
    """Focal length in image widths from a frame's EXIF, or None: focal length over the sensor width (the table
    above, else the focal plane resolution), else the 35 mm equivalent over 36 mm. Assumes the stored image
    spans the sensor's width (a resized, not a cropped, frame)."""
    try:
        with open(path, "rb") as fh:
            tags = exifread.process_file(fh, details=False, extract_thumbnail=False)
    except Exception:  # exifread raises assorted errors on odd files; the frame simply has no intrinsics
        return None
    focal_mm = _ratio(tags.get("EXIF FocalLength"))
    model = str(tags.get("Image Model", "")).strip().lower()
    if focal_mm and model in SENSOR_WIDTH_MM:
        return focal_mm / SENSOR_WIDTH_MM[model]
    resolution, width = _ratio(tags.get("EXIF FocalPlaneXResolution")), _ratio(tags.get("EXIF ExifImageWidth"))
    unit = {2: 25.4, 3: 10.0, 4: 1.0}.get(int(_ratio(tags.get("EXIF FocalPlaneResolutionUnit")) or 2))
    if focal_mm and resolution and width and unit:
        return focal_mm * resolution / unit / width
    equivalent = _ratio(tags.get("EXIF FocalLengthIn35mmFilm"))
    return equivalent / 36.0 if equivalent else None


def _ratio(tag) -> float | None:
    """An exifread value (Ratio or int) as a positive float, or None."""
    if tag is None or not getattr(tag, "values", None):
        return None
    value = tag.values[0]
    try:
        number = float(value.num) / float(value.den) if hasattr(value, "den") else float(value)
    except (ZeroDivisionError, TypeError, ValueError):
        return None
    return number if math.isfinite(number) and number > 0 else None


def focal_for(path: Path | None, fov_deg: float | None, config_fov_deg: float) -> float:
    """A frame's focal length in image widths, from the first that is known: config, manifest, EXIF, default."""
    if config_fov_deg > 0:
        return focal_from_fov(config_fov_deg)
    if fov_deg:
        return focal_from_fov(fov_deg)
    from_exif = focal_from_exif(path) if path is not None else None
    return from_exif if from_exif is not None else focal_from_fov(DEFAULT_FOV_DEG)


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

    def known(self, i: int) -> bool:
        return bool(np.isfinite(self.angles[i]).all())

    def ground(self, i: int, xy: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """Where frame i's pixels (k, 2) of an image of `size` lie on the ground: (k, 3) ENU."""
        return _cast(self.centres[i], rotation(*self.angles[i]), matrix(self.focal[i], size), xy, self.ground_z)


def _cast(centre: np.ndarray, R: np.ndarray, K: np.ndarray, xy: np.ndarray, ground_z: float) -> np.ndarray:
    """Rays through pixels (k, 2) from a camera at `centre` onto the plane up = ground_z: (k, 3) ENU (NaN for rays
    that do not point down)."""
    rays = _rays(np.asarray(xy, float), K) @ R.T
    down = rays[:, 2] < -1e-6
    t = np.where(down, (ground_z - centre[2]) / np.where(down, rays[:, 2], -1.0), np.nan)
    return centre + t[:, None] * rays


def fit_poses(centres: np.ndarray, pairs: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]],
              sizes: np.ndarray, focal: np.ndarray, yaw0: np.ndarray, height0: float) -> Poses:
    """Attitudes, heights and the ground height of a sub-map's frames from the inlier pixel pairs of its
    registrations (`pairs[(i, j)] = (pixels in i, the same points' pixels in j)`).

    Unknowns: per frame roll, pitch, yaw and a height correction; one ground height. Residuals: for every pair
    point, the east/north distance between where frame i's and frame j's rays meet the ground, in pixels (metres
    × focal length / height: in metres a lower ground would shrink every residual, and so the fit would pull
    it up), soft L1; plus weak priors (level camera, height near the GPS altitude), `LOSS_SCALE_PX` per
    standard deviation. `yaw0` (radians, from the similarity factors)
    and `height0` (a typical height above ground) start the fit. Frames in no pair keep NaN angles.
    """
    n = len(centres)
    used = sorted({i for pair in pairs for i in pair})
    poses = Poses(np.full((n, 3), np.nan), np.array(centres, float), np.asarray(focal, float),
                  float(np.median(centres[:, 2]) - height0))
    if not used or not np.isfinite(yaw0[used]).all():
        return poses
    index = {i: k for k, i in enumerate(used)}
    rng = np.random.default_rng(0)
    data = []
    for (i, j), (pi, pj) in pairs.items():
        keep = np.sort(rng.choice(len(pi), PAIR_POINTS, replace=False)) if len(pi) > PAIR_POINTS else slice(None)
        rays_i = _rays(np.asarray(pi, float)[keep], matrix(focal[i], tuple(sizes[i])))
        rays_j = _rays(np.asarray(pj, float)[keep], matrix(focal[j], tuple(sizes[j])))
        data.append((index[i], index[j], rays_i, rays_j, (focal[i] * sizes[i, 0] + focal[j] * sizes[j, 0]) / 2))
    m = len(used)
    base = np.array(centres, float)[used]

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        return x[:3 * m].reshape(m, 3), x[3 * m:4 * m], float(x[-1])

    def residuals(x: np.ndarray) -> np.ndarray:
        att, dz, g = unpack(x)
        rots = [rotation(*a) for a in att]
        out = []
        for a, b, ra, rb, f_px in data:
            ga = _meet(base[a] + [0.0, 0.0, dz[a]], ra @ rots[a].T, g)
            gb = _meet(base[b] + [0.0, 0.0, dz[b]], rb @ rots[b].T, g)
            height = max((base[a, 2] + dz[a] + base[b, 2] + dz[b]) / 2 - g, 1e-3)
            out.append((ga - gb).ravel() * (f_px / height))  # metres on the ground → pixels
        out.append(att[:, :2].ravel() * (LOSS_SCALE_PX / TILT_PRIOR_RAD))
        out.append(dz * (LOSS_SCALE_PX / HEIGHT_PRIOR_M))
        return np.concatenate(out)

    x0 = np.concatenate([np.column_stack([np.zeros(m), np.zeros(m), yaw0[used]]).ravel(), np.zeros(m),
                         [poses.ground_z]])
    fit = least_squares(residuals, x0, loss="soft_l1", f_scale=LOSS_SCALE_PX, x_scale="jac", max_nfev=100,
                        jac_sparsity=_sparsity(data, m))
    att, dz, g = unpack(fit.x)
    poses.angles[used] = att
    poses.centres[used, 2] += dz
    poses.ground_z = g
    poses.tilt_rms = float(np.sqrt(np.mean(att[:, :2] ** 2)))
    return poses


def _sparsity(data: list[tuple[int, int, np.ndarray, np.ndarray, float]], m: int) -> np.ndarray:
    """Which unknowns each residual of `fit_poses` depends on: a pair's rows on its two frames and the ground
    height, a prior's row on its one unknown (finite differences then take a few evaluations, not 4m + 1)."""
    rows = []
    for a, b, ra, _, _ in data:
        block = np.zeros((2 * len(ra), 4 * m + 1), bool)
        for k in (a, b):
            block[:, 3 * k:3 * k + 3] = True
            block[:, 3 * m + k] = True
        block[:, -1] = True
        rows.append(block)
    priors = np.zeros((3 * m, 4 * m + 1), bool)
    for k in range(m):
        priors[2 * k, 3 * k] = priors[2 * k + 1, 3 * k + 1] = True
        priors[2 * m + k, 3 * m + k] = True
    return np.concatenate(rows + [priors])


def _rays(xy: np.ndarray, K: np.ndarray) -> np.ndarray:
    return np.column_stack([xy, np.ones(len(xy))]) @ np.linalg.inv(K).T


def _meet(centre: np.ndarray, rays: np.ndarray, ground_z: float) -> np.ndarray:
    """East/north (k, 2) where rays (k, 3, ENU) from `centre` meet the plane up = ground_z (rays pointing up are
    clamped to just below the horizon, so the fit stays smooth)."""
    down = np.minimum(rays[:, 2], -1e-3)
    t = (ground_z - centre[2]) / down
    return centre[:2] + t[:, None] * rays[:, :2]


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
           attitude: tuple[float, float] = (float("nan"), float("nan"))) -> QueryPose | None:
    """The camera that sees ground points (m, 3, ENU, near one plane) at pixels (m, 2): a RANSAC homography
    ground → image decomposed with K, refined by iterative PnP on its inliers, then with roll and pitch pulled
    towards level with the standard deviation `tilt_rms` (the training frames' fitted tilts, clipped to
    `QUERY_TILT_RANGE_RAD`): matches from a part of the image hardly tell a tilt from a shift, and the map says
    how much this camera tilts (a gimbal: about 1°; a fixed-wing without one: about 5°). Where the aircraft says
    its `attitude` (roll, pitch radians), they are pulled to it instead, within `ATTITUDE_HINT_RAD`. None with too
    few inliers."""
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
    R, centre, cov = _level_prior(obj, img, K, world_to_camera.T, (-world_to_camera.T @ tvec).ravel(), sigma, level)
    projected = _project(obj, K, R, centre)
    rms = float(np.sqrt(np.mean(np.sum((projected - img) ** 2, axis=1))))
    centre = origin + centre
    up = R @ [0.0, -1.0, 0.0]
    tilt = math.degrees(math.acos(float(np.clip(-R[2, 2], -1.0, 1.0))))
    return QueryPose(centre, angles(R), float(np.mod(math.degrees(math.atan2(up[0], up[1])), 360.0)), tilt,
                     int(inliers.sum()), rms, cov[:2, :2], float(np.sqrt(max(cov[2, 2], 0.0))))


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
    tilt = np.degrees(np.arccos(np.clip(np.cos(poses.angles[:, 0]) * np.cos(poses.angles[:, 1]), -1.0, 1.0)))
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
    """A sub-map's poses as plain arrays for its refine arrays (`skyloc.registration.register.pack`)."""
    return {"pose_angles": poses.angles.astype(np.float64), "pose_centres": poses.centres.astype(np.float64),
            "pose_focal": poses.focal.astype(np.float64), "pose_ground_z": np.array([poses.ground_z]),
            "pose_tilt_rms": np.array([poses.tilt_rms])}


def unpack(arrays: dict[str, np.ndarray]) -> Poses | None:
    """The poses stored with a sub-map, or None for maps learnt without them."""
    if "pose_angles" not in arrays:
        return None
    return Poses(np.asarray(arrays["pose_angles"], float), np.asarray(arrays["pose_centres"], float),
                 np.asarray(arrays["pose_focal"], float), float(arrays["pose_ground_z"][0]),
                 float(arrays["pose_tilt_rms"][0]))


def fit_submap(centres: np.ndarray, pairs: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]],
               sizes: np.ndarray, focal: np.ndarray, factors: np.ndarray) -> Poses:
    """`fit_poses` started from the similarity fit: each frame's yaw from its pixel → ground factor (the compass
    azimuth of its image "up"), the height from the factors' scale (metres per pixel × focal length in pixels)."""
    up = factors * 1j  # image "up" (0, −1 px) is +1j in east/north-positive pixels
    yaw0 = np.arctan2(up.real, up.imag)
    known = np.isfinite(factors)
    height0 = float(np.median(np.abs(factors[known]) * focal[known] * sizes[known, 0])) if known.any() else 0.0
    usable = {(i, j): p for (i, j), p in pairs.items() if known[i] and known[j]}
    if height0 <= 0:
        usable = {}
    return fit_poses(centres, usable, sizes, focal, yaw0, height0)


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


def yaw_offsets(poses: Poses, frames: np.ndarray, straight_deg: float = 0.0) -> np.ndarray:
    """Yaw less the flight direction, wrapped to (−π, π], of the frames a boolean mask selects (NaN where the
    direction is not known: `track_azimuth`)."""
    return np.angle(np.exp(1j * (poses.angles[frames, 2] - track_azimuth(poses.centres, straight_deg)[frames])))


def with_priors(poses: Poses, height: float, yaw_offset: float,
                straight_deg: float = 0.0) -> tuple[Poses, np.ndarray]:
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


def factors(poses: Poses, sizes: np.ndarray) -> np.ndarray:
    """The similarity placement's pixel → ground factor (complex metres per east/north-positive pixel) that a
    frame's pose implies at its image centre, for a nadir camera: scale h / f, turned by the yaw."""
    height = poses.centres[:, 2] - poses.ground_z
    return height / (poses.focal * sizes[:, 0]) * np.exp(-1j * poses.angles[:, 2])
