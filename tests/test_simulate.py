"""The flight simulator: renderer geometry in true ground metres, manifest contents, dropping, reproducibility."""

import csv
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pymap3d
import pytest
import rasterio
from rasterio.crs import CRS
from rasterio.transform import Affine
from rasterio.warp import transform as warp_transform

from skyloc.errors import SkylocError
from skyloc.sim.render import Camera, Ortho, Pose, ground_to_image, load_ortho, render_frame
from skyloc.sim.simulate import SimConfig, simulate, split_legs

from conftest import DATA, need_data

UTM = CRS.from_epsg(32631)
MERC = CRS.from_epsg(3857)
GEO = CRS.from_epsg(4326)
LAT0, LON0 = 45.0, 3.0


def _origin(crs: CRS, lat: float = LAT0, lon: float = LON0) -> tuple[float, float]:
    x, y = warp_transform(GEO, crs, [lon], [lat])
    return x[0], y[0]


def _lonlat(crs: CRS, x, y) -> tuple[np.ndarray, np.ndarray]:
    lon, lat = warp_transform(crs, GEO, np.ravel(x).tolist(), np.ravel(y).tolist())
    return np.array(lon), np.array(lat)


def _coord_ortho(crs: CRS, res: float, n: int = 600) -> tuple[Ortho, float, float]:
    """An ortho whose pixels hold their CRS coordinates (offsets from the upper-left corner), centred on LAT0, LON0."""
    cx, cy = _origin(crs)
    x0, y0 = cx - n / 2 * res, cy + n / 2 * res
    cols, rows = np.meshgrid(np.arange(n), np.arange(n))
    image = np.stack([(cols + 0.5) * res, -(rows + 0.5) * res, np.zeros((n, n))], -1).astype(np.float32)
    return Ortho(image, np.ones((n, n), bool), crs, Affine(res, 0, x0, 0, -res, y0)), x0, y0


def _ground_seen(frame: np.ndarray, x0: float, y0: float, crs: CRS, u: int, v: int) -> tuple[float, float]:
    """(lat, lon) that image pixel (u, v) of a coordinate-ortho frame shows."""
    lon, lat = _lonlat(crs, [x0 + float(frame[v, u, 0])], [y0 + float(frame[v, u, 1])])
    return lat[0], lon[0]


def _enu(lat, lon, pose: Pose) -> np.ndarray:
    e, n, _ = pymap3d.geodetic2enu(lat, lon, 0.0, pose.lat, pose.lon, 0.0)
    return np.array([e, n])


# one ground metre is 1/cos(lat) EPSG:3857 metres: these resolutions give ~0.2 m ground pixels in each CRS
CASES = [(UTM, 0.2), (MERC, 0.2 / math.cos(math.radians(LAT0))), (GEO, 0.2 / 111_000)]


@pytest.mark.parametrize("crs,res", CASES, ids=["utm", "3857", "4326"])
def test_nadir_footprint_is_fov_in_true_ground_metres(crs, res):
    ortho, x0, y0 = _coord_ortho(crs, res)
    camera = Camera(65, 49, 60.0)  # odd sizes: a pixel at the exact centre
    pose = Pose(LAT0, LON0, 50.0)
    frame, valid = render_frame(ortho, pose, camera)
    assert valid.all()
    left = _enu(*_ground_seen(frame, x0, y0, crs, 0, 24), pose)
    right = _enu(*_ground_seen(frame, x0, y0, crs, 64, 24), pose)
    centre = _enu(*_ground_seen(frame, x0, y0, crs, 32, 24), pose)
    expected = 2 * 50.0 * math.tan(math.radians(30)) * 64 / 65  # between the centres of the first and last pixel
    assert np.linalg.norm(right - left) == pytest.approx(expected, rel=1e-3)
    assert np.linalg.norm(centre) < 0.02
    assert right[0] > 0 > left[0] and abs(right[1]) < 0.02  # heading 0: image right is east
    if crs == MERC:  # the CRS's own metres would be 1/cos(lat) longer: the test tells them apart
        naive = abs(frame[24, 64, 0] - frame[24, 0, 0])
        assert naive == pytest.approx(expected / math.cos(math.radians(LAT0)), rel=2e-3)


@pytest.mark.parametrize("crs,res", CASES[:2], ids=["utm", "3857"])
def test_heading_and_attitude_conventions(crs, res):
    ortho, x0, y0 = _coord_ortho(crs, res)
    camera = Camera(65, 49, 60.0)
    h, f = 50.0, camera.focal_px
    pose = Pose(LAT0, LON0, h, yaw_deg=90.0)  # nose east: image up is east, image right is south
    frame, _ = render_frame(ortho, pose, camera)
    up = _enu(*_ground_seen(frame, x0, y0, crs, 32, 0), pose)
    right = _enu(*_ground_seen(frame, x0, y0, crs, 64, 24), pose)
    np.testing.assert_allclose(up, [24 / f * h, 0.0], atol=0.03)
    np.testing.assert_allclose(right, [0.0, -32 / f * h], atol=0.03)
    # heading north: nose up tilts the belly camera forward, right wing down tilts it to the left
    for pose, expected in ((Pose(LAT0, LON0, h, pitch_deg=10.0), [0.0, h * math.tan(math.radians(10))]),
                           (Pose(LAT0, LON0, h, roll_deg=10.0), [-h * math.tan(math.radians(10)), 0.0])):
        frame, _ = render_frame(ortho, pose, camera)
        np.testing.assert_allclose(_enu(*_ground_seen(frame, x0, y0, crs, 32, 24), pose), expected, atol=0.03)


def _write_tif(path: Path, image: np.ndarray, crs: CRS, transform: Affine, nodata=None) -> Path:
    profile = {"driver": "GTiff", "width": image.shape[1], "height": image.shape[0], "count": image.shape[2],
               "dtype": "uint8", "crs": crs, "transform": transform, "nodata": nodata}
    with rasterio.open(path, "w", **profile) as ds:
        ds.write(image.transpose(2, 0, 1))
    return path


def _dot_tif(tmp_path: Path, crs: CRS, x: float, y: float, res: float, n: int = 800) -> tuple[Path, float, float]:
    """A dark raster with a bright 5×5-pixel dot; returns its path and the dot centre's lat/lon."""
    image = np.full((n, n, 3), 20, np.uint8)
    image[n // 2 - 2:n // 2 + 3, n // 2 - 2:n // 2 + 3] = 255
    transform = Affine(res, 0, x - n / 2 * res, 0, -res, y + n / 2 * res)
    lon, lat = _lonlat(crs, *(transform @ (n // 2 + 0.5, n // 2 + 0.5)))
    return _write_tif(tmp_path / "dot.tif", image, crs, transform), lat[0], lon[0]


def _centroid(frame: np.ndarray) -> np.ndarray:
    g = frame[:, :, 0].astype(float) - 20
    g[g < 20] = 0
    vs, us = np.nonzero(g)
    return np.array([np.average(us, weights=g[vs, us]), np.average(vs, weights=g[vs, us])])


# UTM far from its central meridian (grid north is ~1.9° off true north there) and Web Mercator
@pytest.mark.parametrize("crs,lon", [(UTM, 5.7), (MERC, LON0)], ids=["utm-off-meridian", "3857"])
def test_ground_dot_lands_where_camera_geometry_predicts(tmp_path, crs, lon):
    res = 0.1 if crs == UTM else 0.1 / math.cos(math.radians(LAT0))
    path, dot_lat, dot_lon = _dot_tif(tmp_path, crs, *_origin(crs, LAT0, lon), res)
    ortho = load_ortho(path)
    camera = Camera(129, 97, 60.0)
    h, f, cx, cy = 30.0, camera.focal_px, 64.0, 48.0
    de, dn = 10.0, 5.0  # camera 10 m east and 5 m north of the dot
    cam_lat, cam_lon, _ = pymap3d.enu2geodetic(de, dn, 0.0, dot_lat, dot_lon, 0.0)
    cases = [(Pose(dot_lat, dot_lon, h), [cx, cy]),
             (Pose(cam_lat, cam_lon, h), [cx - f * de / h, cy + f * dn / h]),
             (Pose(cam_lat, cam_lon, h, yaw_deg=90.0), [cx + f * dn / h, cy + f * de / h]),
             (Pose(cam_lat, cam_lon, h, roll_deg=3.0, pitch_deg=-2.0, yaw_deg=30.0), None)]
    for pose, expected in cases:
        frame, valid = render_frame(ortho, pose, camera)
        assert valid.all()
        predicted = ground_to_image(pose, camera, dot_lat, dot_lon)[0]
        if expected is not None:
            np.testing.assert_allclose(predicted, expected, atol=1e-3)
        np.testing.assert_allclose(_centroid(frame), predicted, atol=0.3)


def _texture_tif(tmp_path: Path, name="tex.tif", n=800, res=0.5, crs=UTM, lon=LON0, nodata=None, seed=1) -> Path:
    """Smooth random colour texture (features a few pixels across), values 10-250 so that 0 can be nodata."""
    rng = np.random.default_rng(seed)
    small = rng.uniform(10, 250, (n // 4, n // 4, 3)).astype(np.float32)
    image = np.clip(cv2.resize(small, (n, n), interpolation=cv2.INTER_CUBIC), 10, 250).astype(np.uint8)
    x, y = _origin(crs, LAT0, lon)
    transform = Affine(res, 0, x - n / 2 * res, 0, -res, y + n / 2 * res)
    return _write_tif(tmp_path / name, image, crs, transform, nodata)


def _waypoints(tmp_path: Path, points_en: list[tuple[float, float]], name="wp.csv", crs=UTM, lon=LON0) -> Path:
    """Waypoints given in metres east/north of the texture's centre."""
    x, y = _origin(crs, LAT0, lon)
    lines = ["lat,lon"]
    for e, n in points_en:
        la, lo, _ = pymap3d.enu2geodetic(e, n, 0.0, LAT0, lon, 0.0)
        lines.append(f"{la:.10f},{lo:.10f}")
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def _rows(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _small(**kw) -> SimConfig:
    base = dict(image_size=(128, 96), altitude_m=40.0, speed_mps=10.0, attitude_jitter_deg=0.0, jpeg_quality=95)
    base.update(kw)
    return SimConfig(**base)


def test_manifest_positions_are_where_the_camera_was(tmp_path):
    tif = _texture_tif(tmp_path)
    wp = _waypoints(tmp_path, [(0.0, -100.0), (0.0, 100.0)])
    report = simulate(tif, tmp_path / "out", _small(trajectory="waypoints", waypoints=wp), progress=False)
    rows = _rows(report.csv)
    assert report.n_written == len(rows) == 21 and report.n_dropped == 0
    assert list(rows[0])[:5] == ["file", "lat", "lon", "alt", "time"]
    assert rows[0]["file"] == "images/000000.jpg" and float(rows[1]["time"]) - float(rows[0]["time"]) == 1.0
    la, lo, _ = pymap3d.enu2geodetic(0.0, -100.0, 0.0, LAT0, LON0, 0.0)
    assert (float(rows[0]["lat"]), float(rows[0]["lon"])) == pytest.approx((la, lo), abs=1e-8)
    for r in rows:
        assert r["lat"] == r["true_lat"] and r["lon"] == r["true_lon"] and float(r["alt"]) == 40.0
        assert float(r["heading_deg"]) == pytest.approx(0.0, abs=1e-6)
    gsd = 40.0 / Camera(128, 96, 60.0).focal_px
    with rasterio.open(tif) as ds:
        ortho = ds.read([1, 2, 3]).transpose(1, 2, 0)
        for r in rows[::5]:  # each frame is the ortho around the manifest's position, found with rasterio
            x, y = warp_transform(GEO, ds.crs, [float(r["lon"])], [float(r["lat"])])
            col, row = ~ds.transform @ (x[0], y[0])
            # heading north on the central meridian: frame axes are the ortho's; UTM's scale there is 0.9996
            k = gsd * 0.9996 / ds.res[0]
            to_ortho = np.array([[k, 0, col - 0.5 - 63.5 * k], [0, k, row - 0.5 - 47.5 * k]])
            expect = cv2.warpAffine(ortho, to_ortho, (128, 96), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
            frame = cv2.cvtColor(cv2.imread(str(report.out / r["file"])), cv2.COLOR_BGR2RGB)
            ncc = np.corrcoef(frame.astype(float).ravel(), expect.astype(float).ravel())[0, 1]
            assert ncc > 0.99
    meta = json.loads((report.out / "sim.json").read_text())
    assert meta["n_written"] == 21 and meta["config"]["trajectory"] == "waypoints"
    assert Path(meta["ortho"]) == tif.resolve()


def test_frames_outside_the_valid_area_are_dropped(tmp_path):
    tif = _texture_tif(tmp_path, nodata=0)
    with rasterio.open(tif, "r+") as ds:  # the eastern half becomes nodata
        data = ds.read()
        data[:, :, 400:] = 0
        ds.write(data)
    wp = _waypoints(tmp_path, [(-150.0, 0.0), (150.0, 0.0)])
    report = simulate(tif, tmp_path / "out", _small(trajectory="waypoints", waypoints=wp), progress=False)
    half_along = 40.0 * math.tan(math.radians(30)) * 96 / 128  # heading east: image height is along track
    rows = _rows(report.csv)
    assert report.n_dropped > 5 and report.n_written == len(rows) > 5
    east = [pymap3d.geodetic2enu(float(r["lat"]), float(r["lon"]), 0, LAT0, LON0, 0)[0] for r in rows]
    assert -half_along - 10.0 < max(east) < -half_along  # the last footprint ends short of the nodata edge (east 0)
    for r in rows:
        assert cv2.imread(str(report.out / r["file"])).max(axis=2).min() > 0
    assert json.loads((report.out / "sim.json").read_text())["dropped"]["outside"] == report.n_dropped
    wp = _waypoints(tmp_path, [(100.0, 0.0), (150.0, 0.0)], name="east.csv")
    with pytest.raises(SkylocError, match="valid area"):
        simulate(tif, tmp_path / "out2", _small(trajectory="waypoints", waypoints=wp), progress=False)


def test_alpha_band_and_nir_band_rasters(tmp_path):
    rgba = np.zeros((100, 100, 4), np.uint8)
    rgba[..., :3] = 100
    rgba[:50, :, 3] = 255
    x, y = _origin(UTM)
    transform = Affine(0.5, 0, x, 0, -0.5, y)
    with rasterio.open(tmp_path / "rgba.tif", "w", driver="GTiff", width=100, height=100, count=4, dtype="uint8",
                       crs=UTM, transform=transform, photometric="RGB", alpha="YES") as ds:
        ds.write(rgba.transpose(2, 0, 1))
    ortho = load_ortho(tmp_path / "rgba.tif")
    assert ortho.image.shape == (100, 100, 3) and ortho.valid[:50].all() and not ortho.valid[50:].any()
    nir = np.stack([np.full((50, 50), v, np.uint8) for v in (10, 20, 30, 200)], -1)
    ortho = load_ortho(_write_tif(tmp_path / "naip.tif", nir, UTM, transform, nodata=0))
    assert ortho.image[0, 0].tolist() == [10, 20, 30] and ortho.valid.all()
    assert ortho.gsd_m == pytest.approx(0.5, rel=1e-3)


def test_same_seed_same_bytes_other_seed_differs(tmp_path):
    tif = _texture_tif(tmp_path)
    cfg = dict(gps_noise_m=(3.0, 3.0, 2.0), attitude_jitter_deg=2.0, noise_std=4.0, brightness_std=5.0,
               contrast_std=0.1, hue_std_deg=5.0, blur_sigma_px=0.7, speed_mps=20.0)
    runs = [simulate(tif, tmp_path / name, _small(seed=seed, **cfg), progress=False)
            for name, seed in (("a", 3), ("b", 3), ("c", 4))]
    a, b, c = (r.csv.read_bytes() for r in runs)
    assert a == b and a != c
    for r in _rows(runs[0].csv):
        assert (runs[0].out / r["file"]).read_bytes() == (runs[1].out / r["file"]).read_bytes()
    rows = _rows(runs[0].csv)
    err = np.array([pymap3d.geodetic2enu(float(r["lat"]), float(r["lon"]), float(r["alt"]),
                                         float(r["true_lat"]), float(r["true_lon"]), float(r["true_alt"]))
                    for r in rows])
    assert 1.5 < err[:, 0].std() < 5.0 and 0.8 < err[:, 2].std() < 3.5
    assert 0.5 < np.std([float(r["roll_deg"]) for r in rows]) < 4.0


def test_out_and_back_has_lateral_offset_and_reversed_heading(tmp_path):
    tif = _texture_tif(tmp_path)
    wp = _waypoints(tmp_path, [(0.0, -100.0), (0.0, 100.0)])
    report = simulate(tif, tmp_path / "out", _small(waypoints=wp, lateral_offset_m=15.0), progress=False)
    rows = _rows(report.csv)
    out = [r for r in rows if r["leg"] == "out"]
    back = [r for r in rows if r["leg"] == "back"]
    assert len(out) == len(back) == 21
    assert set(report.leg_csvs) == {"out", "back"}
    assert [r["file"] for r in _rows(report.leg_csvs["back"])] == [r["file"] for r in back]
    for leg, heading, east in ((out, 0.0, 0.0), (back, 180.0, 15.0)):
        for r in leg:
            e, n, _ = pymap3d.geodetic2enu(float(r["lat"]), float(r["lon"]), 0, LAT0, LON0, 0)
            assert e == pytest.approx(east, abs=0.05) and -100.01 < n < 100.01
            assert float(r["heading_deg"]) == pytest.approx(heading, abs=1e-6)
    times = [float(r["time"]) for r in rows]
    assert all(t1 > t0 for t0, t1 in zip(times, times[1:]))
    (report.out / "out.csv").unlink()
    assert split_legs(report.csv) == (report.out / "out.csv", report.out / "back.csv")
    assert _rows(report.out / "out.csv") == out


def test_default_plans_stay_inside_the_valid_area(tmp_path):
    tif = _texture_tif(tmp_path, n=1000, crs=MERC, res=0.5 / math.cos(math.radians(LAT0)))
    report = simulate(tif, tmp_path / "s", _small(speed_mps=20.0), progress=False)
    assert report.n_dropped == 0 and report.n_written > 20
    assert report.path_length_m > 2 * 300  # the S spans most of the 500 m raster, both ways
    report = simulate(tif, tmp_path / "lm", _small(trajectory="lawnmower", line_spacing_m=60.0, speed_mps=20.0),
                      progress=False)
    rows = _rows(report.csv)
    assert report.n_dropped == 0 and "leg" not in rows[0]
    north = np.array([pymap3d.geodetic2enu(float(r["lat"]), float(r["lon"]), 0, LAT0, LON0, 0)[1]
                      for r in rows if float(r["heading_deg"]) in (90.0, 270.0)])
    lines = np.unique(np.round(north, 1))
    assert len(lines) >= 5 and np.allclose(np.diff(lines), 60.0, atol=0.2)  # true ground metres in EPSG:3857
    (lat0, lon0, _), (lat1, lon1, _) = (pymap3d.enu2geodetic(e, n, 0, LAT0, LON0, 0) for e, n in ((-80, -50), (80, 50)))
    report = simulate(tif, tmp_path / "box", _small(trajectory="lawnmower", region=(lon0, lat0, lon1, lat1),
                                                    line_spacing_m=25.0), progress=False)
    rows = _rows(report.csv)
    assert all(lat0 - 1e-7 < float(r["lat"]) < lat1 + 1e-7 and lon0 - 1e-7 < float(r["lon"]) < lon1 + 1e-7
               for r in rows)
    assert len({r["heading_deg"] for r in rows if float(r["heading_deg"]) in (90.0, 270.0)}) == 2


@pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")
def test_bad_inputs_raise_skyloc_error(tmp_path):
    with pytest.raises(SkylocError, match="no such"):
        simulate(tmp_path / "missing.tif", tmp_path / "o", SimConfig(), progress=False)
    plain = tmp_path / "plain.tif"
    with rasterio.open(plain, "w", driver="GTiff", width=8, height=8, count=3, dtype="uint8") as ds:
        ds.write(np.zeros((3, 8, 8), np.uint8))
    with pytest.raises(SkylocError, match="coordinate reference"):
        load_ortho(plain)
    tif = _texture_tif(tmp_path, n=200)
    with pytest.raises(SkylocError, match="fov_deg"):
        simulate(tif, tmp_path / "o", SimConfig(fov_deg=0.0), progress=False)
    with pytest.raises(SkylocError, match="waypoints"):
        simulate(tif, tmp_path / "o", SimConfig(trajectory="waypoints"), progress=False)
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y\n1,2\n3,4\n")
    with pytest.raises(SkylocError, match="bad.csv"):
        simulate(tif, tmp_path / "o", SimConfig(waypoints=bad), progress=False)
    assert not (tmp_path / "o" / "flight.csv").exists()


@pytest.mark.slow
def test_out_and_back_over_callas_orthomosaic(tmp_path):
    tif = need_data(DATA / "ortho" / "callas.tif")
    report = simulate(tif, tmp_path / "callas", SimConfig(speed_mps=25.0), progress=False)
    rows = _rows(report.csv)
    assert report.n_written > 40 and report.n_dropped <= 0.1 * (report.n_written + report.n_dropped)
    assert {r["leg"] for r in rows} == {"out", "back"}
    frame = cv2.imread(str(report.out / rows[len(rows) // 3]["file"]))
    assert frame.shape == (384, 512, 3) and frame.std() > 10  # textured, not blank


@pytest.mark.slow
def test_lawnmower_over_naip(tmp_path):
    tif = need_data(DATA / "naip" / "m_4709963_se_14_1_20200831.tif")
    report = simulate(tif, tmp_path / "naip", SimConfig(trajectory="lawnmower", altitude_m=600.0, speed_mps=80.0),
                      progress=False)
    assert report.n_written > 50 and report.n_dropped == 0
    assert report.gsd_m == pytest.approx(600 * math.tan(math.radians(30)) * 2 / 512)


def test_return_height_uniform_yaw_and_thermal_look(tmp_path):
    """The robustness benchmark's options: the back leg higher, any yaw, dusk gain and gamma, grey inverted."""
    tif = _texture_tif(tmp_path)
    wp = _waypoints(tmp_path, [(0.0, -60.0), (0.0, 60.0)])
    base = simulate(tif, tmp_path / "base", _small(waypoints=wp, attitude_jitter_deg=0.0), progress=False)
    varied = simulate(tif, tmp_path / "varied", _small(waypoints=wp, attitude_jitter_deg=0.0, return_height_factor=1.5,
                                                       yaw_mode="uniform"), progress=False)
    dusk = simulate(tif, tmp_path / "dusk", _small(waypoints=wp, attitude_jitter_deg=0.0, gain=0.5, gamma=1.4,
                                                   grey=True, invert=True), progress=False)
    rows = _rows(varied.csv)
    height = {leg: {float(r["true_alt"]) for r in rows if r["leg"] == leg} for leg in ("out", "back")}
    assert height["back"] == {1.5 * h for h in height["out"]}
    yaw = np.array([float(r["yaw_deg"]) - float(r["heading_deg"]) for r in rows])
    assert np.std(np.mod(yaw, 360.0)) > 60.0  # uniform on [0, 360): std 104°; the heading mode's: 0
    first = _rows(base.csv)[0]["file"]
    plain = cv2.imread(str(base.out / first)).astype(float)
    look = cv2.imread(str(dusk.out / first)).astype(float)
    assert np.abs(look[:, :, 0] - look[:, :, 2]).max() <= 2  # grey (JPEG leaves a grey level or two)
    assert np.corrcoef(look[:, :, 1].ravel(), plain[:, :, 1].ravel())[0, 1] < -0.5  # inverted
    assert 255 - look.mean() < 0.5 * plain.mean() + 20  # dusk: darker before the inversion
    with pytest.raises(SkylocError, match="yaw_mode"):
        simulate(tif, tmp_path / "bad", _small(waypoints=wp, yaw_mode="random"), progress=False)
