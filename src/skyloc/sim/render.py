"""Rendering a camera's view of a geo-referenced orthophoto: the ground plane projected into a pinhole camera.

Geometry is done in true ground metres: every frame uses the local East-North-Up frame at the camera's nadir
point and the CRS's local Jacobian d(x, y)/d(east, north) (computed with rasterio's transform), so any CRS
works: UTM, EPSG:3857 (whose metres are 1/cos(lat) ground metres) and geographic EPSG:4326 alike. Each frame
is one homography (ortho pixel → image pixel) and cv2.warpPerspective from the pyramid level of the ortho just
finer than the frame's ground sample distance (no aliasing). Attitude conventions: see `camera_rotation`.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pymap3d
import rasterio
from rasterio.crs import CRS
from rasterio.errors import NodataShadowWarning, NotGeoreferencedWarning, RasterioError
from rasterio.transform import Affine
from rasterio.warp import transform as warp_transform

from skyloc.errors import SkylocError

WGS84 = CRS.from_epsg(4326)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera, horizontal field of view, principal point at the image centre."""

    width: int = 512
    height: int = 384
    fov_deg: float = 60.0

    @property
    def focal_px(self) -> float:
        return self.width / 2.0 / math.tan(math.radians(self.fov_deg) / 2.0)

    def matrix(self) -> np.ndarray:
        """K, with OpenCV's convention that integer coordinates are pixel centres."""
        f = self.focal_px
        return np.array([[f, 0.0, (self.width - 1) / 2.0], [0.0, f, (self.height - 1) / 2.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Pose:
    """Camera position (WGS-84, height above the ground plane) and body attitude in degrees."""

    lat: float
    lon: float
    height_m: float
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0


@dataclass
class Ortho:
    """An orthophoto in memory: image (H, W, C), valid (H, W), its CRS and rasterio affine (pixel corner → CRS)."""

    image: np.ndarray
    valid: np.ndarray
    crs: CRS
    transform: Affine
    path: Path | None = None
    gsd_m: float = field(init=False)  # ground metres per pixel at the centre
    centre: tuple[float, float] = field(init=False)  # (lat, lon) of the central pixel
    px_to_crs: np.ndarray = field(init=False, repr=False)  # 3×3: OpenCV pixel (centre = integer) → CRS
    _levels: list = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.valid = np.ascontiguousarray(self.valid, dtype=np.uint8)
        self._levels = [(self.image, self.valid)]
        self.px_to_crs = np.array(self.transform, float).reshape(3, 3) @ _translation(0.5, 0.5)
        h, w = self.valid.shape
        cx, cy, _ = self.px_to_crs @ [(w - 1) / 2.0, (h - 1) / 2.0, 1.0]
        lon, lat = warp_transform(self.crs, WGS84, [cx], [cy])
        self.centre = (float(lat[0]), float(lon[0]))
        _, _, jac = local_jacobian(self.crs, lat, lon)
        self.gsd_m = math.sqrt(abs(np.linalg.det(np.linalg.inv(jac[0]) @ self.px_to_crs[:2, :2])))

    def level(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pyramid level k (halved k times, INTER_AREA): image, valid, and the 3×3 map level pixel → full pixel."""
        while len(self._levels) <= k:
            image, valid = self._levels[-1]
            size = (max(1, (valid.shape[1] + 1) // 2), max(1, (valid.shape[0] + 1) // 2))
            small = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
            if image.ndim == 3 and small.ndim == 2:
                small = small[:, :, None]
            # a coarse pixel is valid only if every pixel under it is
            ok = (cv2.resize(valid * 255, size, interpolation=cv2.INTER_AREA) == 255).astype(np.uint8)
            self._levels.append((small, ok))
        image, valid = self._levels[k]
        fx = self.valid.shape[1] / valid.shape[1]
        fy = self.valid.shape[0] / valid.shape[0]
        to_full = np.array([[fx, 0.0, 0.5 * fx - 0.5], [0.0, fy, 0.5 * fy - 0.5], [0.0, 0.0, 1.0]])
        return image, valid, to_full

    def level_for(self, gsd_m: float) -> int:
        """The coarsest pyramid level still at least as fine as `gsd_m` metres per pixel."""
        if gsd_m <= self.gsd_m:
            return 0
        k = int(math.floor(math.log2(gsd_m / self.gsd_m) + 1e-9))
        return max(0, min(k, int(math.log2(max(1, min(self.valid.shape)))) - 1))


def _translation(tx: float, ty: float) -> np.ndarray:
    return np.array([[1.0, 0.0, tx], [0.0, 1.0, ty], [0.0, 0.0, 1.0]])


def local_jacobian(crs: CRS, lat, lon) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CRS x, y (N,) of WGS-84 points and the Jacobian d(x, y)/d(east, north) (N, 2, 2) in CRS units per metre."""
    lat = np.atleast_1d(np.asarray(lat, float))[:, None]
    lon = np.atleast_1d(np.asarray(lon, float))[:, None]
    d = 5.0
    de = np.array([[0.0, d, -d, 0.0, 0.0]])
    dn = np.array([[0.0, 0.0, 0.0, d, -d]])
    la, lo, _ = pymap3d.enu2geodetic(de, dn, 0.0, lat, lon, 0.0)
    xs, ys = warp_transform(WGS84, crs, np.ravel(lo).tolist(), np.ravel(la).tolist())
    x = np.asarray(xs).reshape(-1, 5)
    y = np.asarray(ys).reshape(-1, 5)
    jac = np.stack([np.stack([x[:, 1] - x[:, 2], x[:, 3] - x[:, 4]], -1),
                    np.stack([y[:, 1] - y[:, 2], y[:, 3] - y[:, 4]], -1)], -2) / (2 * d)
    return x[:, 0], y[:, 0], jac


def camera_rotation(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """Rotation camera → local ENU (columns: the camera's x right, y down, z optical axis, in ENU)."""
    r, p, y = np.radians([roll_deg, pitch_deg, yaw_deg])
    rz = np.array([[math.cos(y), -math.sin(y), 0.0], [math.sin(y), math.cos(y), 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[math.cos(p), 0.0, math.sin(p)], [0.0, 1.0, 0.0], [-math.sin(p), 0.0, math.cos(p)]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(r), -math.sin(r)], [0.0, math.sin(r), math.cos(r)]])
    body_to_camera = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # x right, y aft, z down
    ned_to_enu = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    return ned_to_enu @ rz @ ry @ rx @ body_to_camera


def ground_homography(pose: Pose, camera: Camera) -> np.ndarray:
    """3×3 map from ground (east, north, 1) in metres about the camera's nadir point to image pixels."""
    rot = camera_rotation(pose.roll_deg, pose.pitch_deg, pose.yaw_deg)
    return camera.matrix() @ rot.T @ np.diag([1.0, 1.0, -pose.height_m])


def ground_to_image(pose: Pose, camera: Camera, lat, lon) -> np.ndarray:
    """Image pixel (u, v), shape (N, 2), where ground points (WGS-84, on the ground plane) appear."""
    e, n, _ = pymap3d.geodetic2enu(lat, lon, 0.0, pose.lat, pose.lon, 0.0)
    g = np.stack([np.atleast_1d(e), np.atleast_1d(n), np.ones(np.size(e))])
    p = ground_homography(pose, camera) @ g
    return (p[:2] / p[2]).T


def sees_only_ground(pose: Pose, camera: Camera) -> bool:
    """True when every corner ray points at least ~6° below the horizon."""
    rot = camera_rotation(pose.roll_deg, pose.pitch_deg, pose.yaw_deg)
    kinv = np.linalg.inv(camera.matrix())
    w, h = camera.width - 1, camera.height - 1
    rays = rot @ kinv @ np.array([[0, w, w, 0], [0, 0, h, h], [1, 1, 1, 1]], float)
    return bool(np.all(rays[2] < -0.1 * np.linalg.norm(rays, axis=0)))


def render_frame(ortho: Ortho, pose: Pose, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """The frame the camera sees and its per-pixel validity (bool); all-invalid when it sees the horizon."""
    channels = ortho.image.shape[2] if ortho.image.ndim == 3 else 1
    shape = (camera.height, camera.width, channels) if ortho.image.ndim == 3 else (camera.height, camera.width)
    blank = np.zeros(shape, ortho.image.dtype), np.zeros((camera.height, camera.width), bool)
    if pose.height_m <= 0 or not sees_only_ground(pose, camera):
        return blank
    x0, y0, jac = local_jacobian(ortho.crs, pose.lat, pose.lon)
    jinv = np.linalg.inv(jac[0])
    crs_to_ground = np.eye(3)
    crs_to_ground[:2, :2] = jinv
    crs_to_ground[:2, 2] = -jinv @ [x0[0], y0[0]]
    k = ortho.level_for(pose.height_m / camera.focal_px)
    image, valid, to_full = ortho.level(k)
    homography = ground_homography(pose, camera) @ crs_to_ground @ ortho.px_to_crs @ to_full
    # crop the source to the footprint: cheaper, and keeps remap's coordinates small on huge rasters
    corners = np.linalg.inv(homography) @ np.array(
        [[-1, camera.width, camera.width, -1], [-1, -1, camera.height, camera.height], [1, 1, 1, 1]], float)
    corners = corners[:2] / corners[2]
    c0, r0 = np.floor(corners.min(axis=1)).astype(int) - 2
    c1, r1 = np.ceil(corners.max(axis=1)).astype(int) + 3
    c0, r0 = max(c0, 0), max(r0, 0)
    c1, r1 = min(c1, valid.shape[1]), min(r1, valid.shape[0])
    if c1 <= c0 or r1 <= r0:
        return blank
    homography = homography @ _translation(c0, r0)
    size = (camera.width, camera.height)
    src = np.ascontiguousarray(image[r0:r1, c0:c1])
    frame = cv2.warpPerspective(src, homography, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    if frame.ndim == 2 and ortho.image.ndim == 3:
        frame = frame[:, :, None]
    ok = cv2.warpPerspective(np.ascontiguousarray(valid[r0:r1, c0:c1]), homography, size,
                             flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT) > 0
    return frame, ok


def load_ortho(path: Path) -> Ortho:
    """Read a GeoTIFF once: RGB (bands 1-3, or the red/green/blue ones; grey replicated) and its validity mask."""
    path = Path(path)
    if not path.is_file():
        raise SkylocError(f"{path}: no such orthophoto file")
    try:
        with warnings.catch_warnings():
            # nodata outranks an alpha band (GDAL's rule); an ungeoreferenced raster is reported below
            warnings.simplefilter("ignore", NodataShadowWarning)
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            data, valid, crs, transform = _read_raster(path)
    except RasterioError as e:
        raise SkylocError(f"{path}: cannot read as a GeoTIFF ({e})") from None
    if not valid.any():
        raise SkylocError(f"{path}: the raster has no valid pixel (all nodata or transparent)")
    if data.dtype != np.uint8:
        lo, hi = np.percentile(data[:, valid], [0.5, 99.5])
        data = np.clip((data.astype(np.float32) - lo) * (255.0 / max(hi - lo, 1e-9)), 0, 255).astype(np.uint8)
    return Ortho(np.ascontiguousarray(data.transpose(1, 2, 0)), valid, crs, transform, path)


def _read_raster(path: Path) -> tuple[np.ndarray, np.ndarray, CRS, Affine]:
    with rasterio.open(path) as ds:
        if ds.crs is None:
            raise SkylocError(f"{path}: the raster has no coordinate reference system")
        if ds.transform == Affine.identity():
            raise SkylocError(f"{path}: the raster is not geo-referenced (identity transform)")
        interp = {c.name: i + 1 for i, c in enumerate(ds.colorinterp)}
        if all(c in interp for c in ("red", "green", "blue")):
            bands = [interp["red"], interp["green"], interp["blue"]]
        else:
            bands = [1, 2, 3] if ds.count >= 3 else [1, 1, 1]
        return ds.read(bands), ds.dataset_mask() > 0, ds.crs, ds.transform


def photometric(image: np.ndarray, brightness: float = 0.0, contrast: float = 1.0, hue_shift_deg: float = 0.0,
                blur_sigma_px: float = 0.0, noise_std: float = 0.0,
                rng: np.random.Generator | None = None, gain: float = 1.0, gamma: float = 1.0) -> np.ndarray:
    """Lighting and sensor change on an RGB uint8 frame (hue, contrast about the mean, brightness, gain and gamma,
    blur, noise)."""
    if (hue_shift_deg == 0 and brightness == 0 and contrast == 1 and blur_sigma_px <= 0 and noise_std <= 0
            and gain == 1 and gamma == 1):
        return image
    x = image.astype(np.float32)
    if hue_shift_deg:
        hsv = cv2.cvtColor(x / 255.0, cv2.COLOR_RGB2HSV)
        hsv[:, :, 0] = np.mod(hsv[:, :, 0] + hue_shift_deg, 360.0)
        x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB) * 255.0
    if contrast != 1 or brightness:
        x = (x - x.mean()) * contrast + x.mean() + brightness
    if gain != 1 or gamma != 1:
        x = 255.0 * np.clip(x * (gain / 255.0), 0.0, 1.0) ** gamma
    if blur_sigma_px > 0:
        x = cv2.GaussianBlur(x, (0, 0), blur_sigma_px)
    if noise_std > 0:
        x = x + (rng or np.random.default_rng(0)).normal(0.0, noise_std, x.shape).astype(np.float32)
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)
