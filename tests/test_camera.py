"""The camera model: tilted training frames' poses are recovered, and PnP places a tilted query where the
similarity placement (GPS under the image centre) is off by about h·tan(tilt)."""

import csv
import dataclasses
import math

import cv2
import numpy as np
import pytest
from PIL import Image
from PIL.TiffImagePlugin import IFDRational
from rasterio.crs import CRS
from rasterio.transform import Affine
from rasterio.warp import transform as warp_transform

from skyloc import mapstore
from skyloc.config import Config
from skyloc.describe import make_describer
from skyloc.errors import SkylocError
from skyloc.evaluate import evaluate
from skyloc.flight import Anchor
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser
from skyloc.registration import camera, factorfit, intrinsics, posefit, register
from skyloc.sim.render import Camera, Ortho, Pose, camera_rotation, render_frame

from conftest import DATA, ground_texture, need_data, results_arrays, trivial_errors

LAT0, LON0, HEIGHT = 45.0, 3.0, 50.0
ANCHOR = Anchor(LAT0, LON0, 0.0)
CAMERA = Camera(512, 384, 60.0)
EASTS = [12.0 * i - 60.0 for i in range(11)]  # flown east along north = 0, a frame every 12 m
QUERY = (6.0, 3.0, 10.0, -6.0, 95.0)  # east, north, roll, pitch, yaw: 10° of bank puts the centre ~9 m aside


@pytest.fixture(scope="module")
def ortho() -> Ortho:
    """A 320 m square of fine random ground at 0.2 m a pixel, centred on LAT0, LON0 (UTM)."""
    crs, res, n = CRS.from_epsg(32631), 0.2, 1600
    x, y = warp_transform(CRS.from_epsg(4326), crs, [LON0], [LAT0])
    return Ortho(ground_texture(seed=5, width=n, height=n), np.ones((n, n), bool), crs,
                 Affine(res, 0, x[0] - n / 2 * res, 0, -res, y[0] + n / 2 * res))


def _attitudes() -> np.ndarray:
    """(roll, pitch) degrees of the training frames: a gimbal-less aircraft rocking by a few degrees."""
    return np.random.default_rng(1).normal(0.0, 5.0, (len(EASTS), 2))


def _render(ortho: Ortho, east: float, north: float, roll: float, pitch: float, yaw: float,
            height: float = HEIGHT) -> np.ndarray:
    lat, lon, _ = ANCHOR.to_geodetic(np.array([east, north, 0.0]))
    return render_frame(ortho, Pose(float(lat), float(lon), height, roll, pitch, yaw), CAMERA)[0]


def _learn_tilted_line(folder, ortho, describer, config: Config) -> Localiser:
    """The tilted training frames along the line, learnt into one sub-map; the map opened."""
    (folder / "images").mkdir(parents=True, exist_ok=True)
    rows = []
    for k, (e, (r, p)) in enumerate(zip(EASTS, _attitudes())):
        name = f"{k:03d}.png"
        cv2.imwrite(str(folder / "images" / name), cv2.cvtColor(_render(ortho, e, 0.0, r, p, 90.0), cv2.COLOR_RGB2BGR))
        lat, lon, alt = ANCHOR.to_geodetic(np.array([e, 0.0, HEIGHT]))
        rows.append([name, f"{lat:.9f}", f"{lon:.9f}", f"{alt:.3f}", f"{k}", "60"])
    with open(folder / "train.csv", "w", newline="") as f:
        csv.writer(f).writerows([["file", "lat", "lon", "alt", "time", "fov_deg"], *rows])
    config.submap.min_frames = 20  # one sub-map
    learn(read_manifest(folder / "train.csv"), folder / "map", config, describer, progress=False)
    return Localiser(folder / "map", describer)


def test_rotation_is_the_simulators_and_angles_invert_it():
    for roll, pitch, yaw in [(0, 0, 0), (10, -5, 95), (-20, 12, 250)]:
        R = camera.rotation(*np.radians([roll, pitch, yaw]))
        np.testing.assert_allclose(R, camera_rotation(roll, pitch, yaw), atol=1e-12)
        np.testing.assert_allclose(camera.angles(R), np.radians([roll, pitch, yaw if yaw < 180 else yaw - 360]),
                                   atol=1e-9)


def test_focal_length_from_config_manifest_exif_or_default(tmp_path):
    canon = tmp_path / "canon.jpg"
    exif = Image.Exif()
    exif[0x0110] = "Canon PowerShot ELPH 300 HS"  # Model
    exif.get_ifd(0x8769)[0x920A] = IFDRational(43, 10)  # FocalLength, mm
    Image.new("RGB", (64, 48)).save(canon, exif=exif)
    assert intrinsics.focal_from_exif(canon) == pytest.approx(4.3 / 6.17)
    assert intrinsics.focal_for(canon, None, 0.0) == pytest.approx(4.3 / 6.17)
    assert intrinsics.focal_for(canon, 90.0, 0.0) == pytest.approx(0.5)  # a manifest's fov_deg outranks EXIF
    assert intrinsics.focal_for(canon, 90.0, 60.0) == pytest.approx(CAMERA.focal_px / CAMERA.width)  # the config, all
    plain = tmp_path / "plain.jpg"
    Image.new("RGB", (64, 48)).save(plain)
    assert intrinsics.focal_for(plain, None, 0.0) == pytest.approx(intrinsics.focal_from_fov(intrinsics.DEFAULT_FOV_DEG))


def test_unregistered_frames_get_a_level_pose_along_the_track():
    """No registration in the sub-map: level cameras yawed along the flight (plus the fitted offset) at the typical
    height, and the pixel → ground factors that such a camera implies (the similarity placement's)."""
    centres = np.array([[0.0, 10.0 * i, 100.0] for i in range(4)])  # flying north at 100 m
    empty = posefit.fit_poses(centres, {}, np.full((4, 2), [512, 384]), np.full(4, 0.5), np.zeros(4), 0.0)
    poses, prior = posefit.with_priors(empty, 40.0, math.radians(5.0))
    assert prior.all() and poses.ground_z == pytest.approx(60.0)
    np.testing.assert_allclose(np.degrees(poses.angles), [[0.0, 0.0, 5.0]] * 4, atol=1e-9)
    factors = camera.factors(poses, np.full((4, 2), [512, 384]))
    np.testing.assert_allclose(np.abs(factors), 40.0 / 256)  # metres per pixel: height over focal length
    up = factors[0] * 1j  # where the image's "up" points on the ground: 5° east of north
    assert math.degrees(math.atan2(up.real, up.imag)) == pytest.approx(5.0)


def test_a_bad_fov_deg_in_a_manifest_names_the_file(tmp_path):
    (tmp_path / "a.jpg").write_bytes(b"")
    (tmp_path / "m.csv").write_text("file,lat,lon,alt,fov_deg\na.jpg,45,3,100,wide\n")
    with pytest.raises(SkylocError, match="m.csv.*fov_deg"):
        read_manifest(tmp_path / "m.csv")


def test_pose_fit_recovers_tilts_and_pnp_places_a_tilted_query(ortho):
    """Training frames rock by ~5°; the fit finds each roll and pitch and the ground height; a query banked 10°
    is placed by PnP within a metre, where the similarity placement is several metres off."""
    registrar = register.Registrar()
    attitudes = _attitudes()
    centres = np.array([[e, 0.0, HEIGHT] for e in EASTS])
    keypoints = [registrar.detect(_render(ortho, e, 0.0, r, p, 90.0)) for e, (r, p) in zip(EASTS, attitudes)]
    offsets, relations, pairs = {}, {}, {}
    for j in range(len(EASTS)):
        for i in range(max(0, j - 2), j):
            reg = registrar.register(keypoints[j], keypoints[i])
            if reg is None:
                continue
            offsets[i, j], offsets[j, i], relations[j, i] = register.relation(reg, keypoints[j], keypoints[i])
            pairs[j, i] = (reg.query_xy, reg.train_xy)
    factors = factorfit.factors_from_pairs(centres, offsets, relations)
    sizes = np.array([k.size for k in keypoints])
    focal = np.full(len(EASTS), CAMERA.focal_px / CAMERA.width)
    poses = posefit.fit_submap(centres, pairs, sizes, focal, factors)
    assert poses.ground_z == pytest.approx(0.0, abs=1.0)
    np.testing.assert_allclose(np.degrees(poses.angles[:, :2]), attitudes, atol=1.0)
    np.testing.assert_allclose(np.degrees(poses.angles[:, 2]), 90.0, atol=1.0)

    east, north, roll, pitch, yaw = QUERY
    query = registrar.detect(_render(ortho, east, north, roll, pitch, yaw))
    similarity, pixels, ground = [], [], []
    for i in (5, 6, 7):  # the training frames around the query
        reg = registrar.register(query, keypoints[i])
        similarity.append(register.place(reg, query, keypoints[i], factors[i], centres[i]))
        pixels.append(reg.query_xy)
        ground.append(poses.ground(i, reg.train_xy, keypoints[i].size))
    fused = register.fuse(similarity)
    pose = camera.locate(np.concatenate(pixels), np.concatenate(ground), camera.matrix(focal[0], query.size))
    truth = np.array([east, north, HEIGHT])
    similarity_error = np.linalg.norm(fused.en - truth[:2])
    assert similarity_error > 5.0  # ~ h·tan(tilt) less the training frames' own tilt
    assert np.linalg.norm(pose.centre[:2] - truth[:2]) < 2.0  # the fitted tilts are good to ~1°: ~1 m
    assert pose.centre[2] == pytest.approx(HEIGHT, abs=1.5)  # the height from vision
    assert pose.heading_deg == pytest.approx(yaw, abs=1.0)
    np.testing.assert_allclose(np.degrees(pose.angles[:2]), [roll, pitch], atol=1.5)
    heights = poses.centres[:, 2] - poses.ground_z
    assert camera.plausible(pose, heights, poses.ground_z)
    high = dataclasses.replace(pose, centre=pose.centre + [0.0, 0.0, 2.0 * HEIGHT])  # three times the training height
    for bad in (high, dataclasses.replace(pose, tilt_deg=camera.MAX_TILT_DEG + 5.0),
                dataclasses.replace(pose, rms_px=camera.MAX_RMS_PX * 2.0),
                dataclasses.replace(pose, inliers=camera.MIN_PNP_INLIERS - 1)):
        assert not camera.plausible(bad, heights, poses.ground_z)


def test_learnt_map_places_a_tilted_query_by_its_camera(tmp_path, ortho, describer):
    """End to end: the manifest's fov_deg column, the poses stored with the sub-map, the localiser's PnP."""
    east, north, roll, pitch, yaw = QUERY
    query = _render(ortho, east, north, roll, pitch, yaw)
    errors = {}
    for placement in ("similarity", "camera"):
        config = Config()
        config.estimator.placement = placement
        localiser = _learn_tilted_line(tmp_path / placement, ortho, describer, config)
        estimate = localiser.localise(query)
        assert estimate.refined
        truth = localiser.manifest.anchor.to_enu(*ANCHOR.to_geodetic(np.array([east, north, HEIGHT])))
        errors[placement] = float(np.linalg.norm(estimate.enu[:2] - truth[:2]))
    refine = mapstore.load_submap(localiser.map_dir, localiser.manifest.submaps[0]).refine
    assert camera.unpack(refine).focal[0] == pytest.approx(CAMERA.focal_px / CAMERA.width)
    assert errors["camera"] < 2.0 < 5.0 < errors["similarity"]
    assert estimate.enu[2] == pytest.approx(truth[2], abs=1.5)  # the height from vision
    assert estimate.heading_deg == pytest.approx(yaw, abs=1.5)
    assert math.isfinite(estimate.heading_deg)


def test_a_query_flown_higher_than_learnt_takes_the_pose_height(tmp_path, ortho, describer):
    """estimator.height "auto": a query flown 50 % above the learnt height gets its PnP pose's height, where the
    estimator's is the learnt one (25 m off); one at the learnt height keeps the estimator's."""
    localiser = _learn_tilted_line(tmp_path, ortho, describer, Config())
    east, north, roll, pitch, yaw = QUERY
    truth = localiser.manifest.anchor.to_enu(*ANCHOR.to_geodetic(np.array([east, north, HEIGHT])))
    heights = {}
    for factor in (1.0, 1.5):
        query = _render(ortho, east, north, roll / 3, pitch / 3, yaw, HEIGHT * factor)
        for rule in ("learnt", "pose", "auto"):
            localiser.config.estimator.height = rule
            estimate = localiser.localise(query)
            assert estimate.refined
            heights[factor, rule] = estimate.enu[2]
    up = truth[2] + HEIGHT * 0.5  # the higher query's height in the map's ENU frame
    assert abs(heights[1.5, "learnt"] - up) > 20.0  # the learnt heights: all at 50 m
    assert heights[1.5, "auto"] == heights[1.5, "pose"] == pytest.approx(up, abs=3.0)
    assert heights[1.0, "auto"] == heights[1.0, "learnt"] == pytest.approx(truth[2], abs=1.0)


@pytest.mark.slow
def test_seneca_camera_placement_beats_the_similarity_one(tmp_path):
    """Seneca (fixed-wing, no gimbal, ~55 m): measured median 17.1 m by similarity, 8.3 m by camera model."""
    need_data(DATA / "seneca" / "train.csv")
    describer = make_describer(Config().descriptor)
    test = read_manifest(DATA / "seneca" / "test.csv")
    medians, results = {}, {}
    for placement in ("similarity", "camera"):
        config = Config()
        config.estimator.placement = placement
        learn(read_manifest(DATA / "seneca" / "train.csv"), tmp_path / placement, config, describer, progress=False)
        localiser = Localiser(tmp_path / placement, describer)
        results[placement] = evaluate(localiser, test, progress=False)
        medians[placement] = results[placement]["error_m"]["median"]
    assert medians["camera"] < 10.0
    assert medians["camera"] < 0.7 * medians["similarity"]
    truth, _ = results_arrays(results["camera"])
    trivial = trivial_errors(truth, np.concatenate([s.track for s in localiser.submaps]))
    assert medians["camera"] < 0.1 * min(np.median(trivial["centre"]), np.median(trivial["first"]))


def test_the_attitude_hint_places_a_high_tilted_query_where_the_images_cannot():
    """1,300 m up, tilted 1.4°: 40 matches from one quarter of the frame (1 px noise) hardly tell the tilt from a
    shift, and PnP pulled towards level lands near where a level camera would (h·tan tilt = 33 m off); pulled to
    the aircraft's roll and pitch it lands within a few metres."""
    rng = np.random.default_rng(4)
    height, size = 1300.0, (512, 384)
    K = camera.matrix(intrinsics.focal_from_fov(60.0), size)
    roll, pitch = math.radians(1.2), math.radians(-0.8)
    R = camera.rotation(roll, pitch, math.radians(30.0))
    centre = np.array([0.0, 0.0, height])
    pixels = np.column_stack([rng.uniform(0, 256, 40), rng.uniform(0, 192, 40)])
    ground = camera._cast(centre, R, K, pixels, 0.0)
    noisy = pixels + rng.normal(0.0, 1.0, pixels.shape)
    level = height * math.tan(math.hypot(roll, pitch))
    blind = camera.locate(noisy, ground, K, 0.0)
    hinted = camera.locate(noisy, ground, K, 0.0, (roll, pitch))
    blind_m = np.linalg.norm(blind.centre[:2] - centre[:2])
    hinted_m = np.linalg.norm(hinted.centre[:2] - centre[:2])
    assert blind_m > 0.5 * level  # measured 25.7 m
    assert hinted_m < 0.15 * min(blind_m, level) and hinted_m < 4.0  # measured 1.3 m
    np.testing.assert_allclose(np.degrees(hinted.angles[:2]), np.degrees([roll, pitch]), atol=0.3)


def test_the_query_pose_fit_is_scipys_own_finite_differences_to_the_bit():
    """`_level_prior` hands least_squares its own 2-point Jacobian (cheaper: what a column leaves unchanged is
    computed once): the pose and covariance are those of scipy's default (`approx_derivative`) to the bit, blind and
    hinted."""
    from scipy.optimize import least_squares
    rng = np.random.default_rng(7)
    size = (512, 384)
    K = camera.matrix(intrinsics.focal_from_fov(60.0), size)
    R = camera.rotation(math.radians(2.0), math.radians(-1.5), math.radians(40.0))
    centre = np.array([3.0, -2.0, 80.0])
    pixels = np.column_stack([rng.uniform(0, size[0], 60), rng.uniform(0, size[1], 60)])
    points = camera._cast(centre, R, K, pixels, 0.0)
    noisy = pixels + rng.normal(0.0, 1.0, pixels.shape)
    start_R = camera.rotation(0.0, 0.0, math.radians(38.0))
    for sigma, level in ((math.radians(5.0), np.zeros(2)), (camera.ATTITUDE_HINT_RAD, np.radians([2.0, -1.5]))):
        def residuals(x):
            r = camera._project(points, K, camera.rotation(*x[:3]), x[3:]) - noisy
            return np.concatenate([r.ravel(), (x[:2] - level) / sigma])

        start = camera.angles(start_R)
        if level.any():
            start[:2] = level
        fit = least_squares(residuals, np.concatenate([start, centre + [2.0, 1.0, 3.0]]), loss="soft_l1",
                            f_scale=1.0, max_nfev=100)
        R_fit, c_fit, cov = camera._level_prior(points, noisy, K, start_R, centre + [2.0, 1.0, 3.0], sigma, level)
        np.testing.assert_array_equal(c_fit, fit.x[3:])
        np.testing.assert_array_equal(R_fit, camera.rotation(*fit.x[:3]))
        m = 2 * len(points)
        expected = np.linalg.inv(fit.jac.T @ fit.jac)[3:, 3:] * max(float(np.sum(fit.fun[:m] ** 2)) / (m - 6), 1e-6)
        np.testing.assert_array_equal(cov, expected)
        assert np.linalg.norm(c_fit[:2] - centre[:2]) < 2.0


def test_a_joint_pose_leaves_out_a_frame_whose_matches_mostly_disagree():
    """Two training frames' ground points, each through its own fitted pose: A's 29 matches in a 180 × 80 px patch,
    B's 20 elsewhere, its pose 0.45 m off (4 px at 50 m). The consensus keeps A's and the few of B's that fit by
    chance, and those decide the tilt against a shift (Brighton's DJI_0032): with the frames named, B is left out
    whole and the pose is A's alone; a B that agrees with A is kept."""
    size = (512, 384)
    K = camera.matrix(intrinsics.focal_from_fov(60.0), size)
    R, centre, tilt = camera.rotation(0.0, 0.0, math.radians(40.0)), np.array([0.0, 0.0, 50.0]), math.radians(5.0)
    groups = np.r_[np.zeros(29), np.ones(20)]
    for seed in (1, 4):
        rng = np.random.default_rng(seed)
        a = np.column_stack([rng.uniform(250, 430, 29), rng.uniform(170, 250, 29)])
        b = np.column_stack([rng.uniform(150, 290, 20), rng.uniform(40, 160, 20)])
        ground_a, ground_b = camera._cast(centre, R, K, a, 0.0), camera._cast(centre, R, K, b, 0.0)
        off = ground_b.copy()
        off[:, :2] += [0.4, -0.2] + rng.normal(0.0, 0.25, (20, 2))
        a, b = a + rng.normal(0.0, 1.0, a.shape), b + rng.normal(0.0, 1.0, b.shape)
        pixels = np.concatenate([a, b])
        error = {name: np.linalg.norm(pose.centre[:2] - centre[:2]) for name, pose in (
            ("joint", camera.locate(pixels, np.concatenate([ground_a, off]), K, tilt)),
            ("grouped", camera.locate(pixels, np.concatenate([ground_a, off]), K, tilt, groups=groups)),
            ("A", camera.locate(a, ground_a, K, tilt)))}
        assert error["grouped"] == pytest.approx(error["A"], abs=1e-6)
        assert error["joint"] > 2.5 * error["grouped"]  # measured 6.1 → 1.7 m and 6.2 → 2.2 m
        agreeing = camera.locate(pixels, np.concatenate([ground_a, ground_b]), K, tilt, groups=groups)
        assert agreeing.inliers > 40


def test_a_pose_tilted_beyond_its_map_is_held_level_where_the_matches_do_not_demand_the_tilt():
    """A level camera whose 60 matches lie in one 120 × 80 px corner: free, the PnP trades tilt for shift (up to 3°
    and 3 m off at 50 m: thermal-m3t's 0035 was 12.3° and 16 m); beyond a limit, held level, it is placed within
    0.3 m. A camera really tilted 9°, its matches over the whole image, keeps its tilt (held level, its inliers
    reproject 4 × worse: 5.5 against 1.3 px), and without a limit nothing changes."""
    size = (512, 384)
    K = camera.matrix(intrinsics.focal_from_fov(60.0), size)
    centre = np.array([0.0, 0.0, 50.0])
    free, held = [], []
    for seed in range(8):
        rng = np.random.default_rng(seed)
        pixels = np.column_stack([rng.uniform(340, 460, 60), rng.uniform(40, 120, 60)])
        ground = camera._cast(centre, camera.rotation(0.0, 0.0, math.radians(30.0)), K, pixels, 0.0)
        ground[:, :2] += rng.normal(0.0, 0.15, (60, 2))  # the training frame's own pose and keypoint noise
        pixels = pixels + rng.normal(0.0, 1.0, pixels.shape)
        pose, level = (camera.locate(pixels, ground, K, math.radians(2.0), tilt_limit_deg=limit)
                       for limit in (float("nan"), 0.5))
        unlimited = camera.locate(pixels, ground, K, math.radians(2.0))
        np.testing.assert_array_equal(pose.centre, unlimited.centre)
        assert level.tilt_deg < 0.05 and level.rms_px <= camera.LEVEL_RMS_RATIO * pose.rms_px
        free.append(np.linalg.norm(pose.centre[:2] - centre[:2]))
        held.append(np.linalg.norm(level.centre[:2] - centre[:2]))
    assert max(held) < 0.3 and np.mean(free) > 4 * np.mean(held)  # measured 0.15 against 1.66 m
    rng = np.random.default_rng(0)
    pixels = np.column_stack([rng.uniform(20, 490, 120), rng.uniform(20, 360, 120)])
    ground = camera._cast(centre, camera.rotation(math.radians(8.0), math.radians(-4.0), 0.0), K, pixels, 0.0)
    tilted = camera.locate(pixels + rng.normal(0.0, 1.0, pixels.shape), ground, K, math.radians(2.0),
                           tilt_limit_deg=0.5)
    assert tilted.tilt_deg > 8.0 and np.linalg.norm(tilted.centre[:2] - centre[:2]) < 0.5


def _line(rolls_deg: np.ndarray, yaws_deg: np.ndarray, height: float = 50.0) -> camera.Poses:
    """Frames 10 m apart along a line east at `height` over the ground plane at 0, level but for the given rolls."""
    n = len(rolls_deg)
    angles = np.radians(np.column_stack([rolls_deg, np.zeros(n), yaws_deg]))
    centres = np.column_stack([10.0 * np.arange(n), np.zeros(n), np.full(n, height)])
    return camera.Poses(angles, centres, np.full(n, 0.9), 0.0, float(np.radians(1.0)))


def test_a_one_way_sub_maps_common_roll_is_taken_off_and_its_ground_lies_under_its_tags_again():
    """A roll common to a line flown one way moves its ground sideways by h·tan(roll) (1.3 m at 1.5° and 50 m), which
    its tags cannot see: `camera.unrolled` takes it off, so each frame's image centre falls under its GPS point again
    (within what its own roll about the mean moves it); not where the camera's rolling (here 2°) explains it. A line
    flown both ways keeps its rolls (the tags see them),
    and `roll_spread_deg` tells a camera held level (0.2°) from one that rolls (3°)."""
    rng = np.random.default_rng(0)
    rolls = -1.5 + rng.normal(0.0, 0.2, 8)
    one_way = _line(rolls, np.full(8, 90.0))
    size, centre = (640, 480), np.array([[319.5, 239.5]])

    def off_tag(poses: camera.Poses) -> np.ndarray:
        return np.array([np.linalg.norm(poses.ground(i, centre, size)[0, :2] - poses.centres[i, :2])
                         for i in range(8)])

    assert off_tag(one_way).min() > 1.0
    level = camera.unrolled(one_way, 0.2)
    assert off_tag(level).max() < 0.5
    assert np.degrees(level.angles[:, 0]).std() == pytest.approx(np.degrees(one_way.angles[:, 0]).std())
    both_ways = _line(rolls, np.tile([90.0, -90.0], 4))
    assert not camera.one_heading(both_ways) and camera.unrolled(both_ways, 0.2) is both_ways
    assert camera.unrolled(one_way, 2.0) is one_way  # a roll the camera's own rolling explains is kept
    with_views = dataclasses.replace(one_way, fixed=np.arange(8) < 2)  # exact poses (a prior map's) pin the roll
    assert camera.unrolled(with_views, 0.2) is with_views
    assert camera.roll_spread_deg([one_way, level]) < 0.3
    assert camera.roll_spread_deg([_line(rng.normal(0.0, 3.0, 8), np.full(8, 90.0))]) > 2.0
