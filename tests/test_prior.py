"""The prior map (`skyloc prior`): rendered views with exact poses in cells, localising frames never flown."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import rasterio
from rasterio.crs import CRS
from rasterio.transform import Affine
from rasterio.warp import Resampling, calculate_default_transform, reproject

from skyloc import mapstore
from skyloc.cli import main
from skyloc.config import Config
from skyloc.flight import Anchor
from skyloc.learner import Learner
from skyloc.localiser import Localiser
from skyloc.registration import camera
from skyloc.search.sequence import SequenceFilter
from skyloc.sim.prior import PriorConfig, build_prior
from skyloc.sim.render import Camera, Pose, load_ortho, photometric, render_frame
from skyloc.sim.world import CRS_WORLD, ORIGIN, world_image

GSD = 0.5
SIZE = (440, 440)  # 220 × 220 m
PRIOR = PriorConfig(altitude_m=40.0, image_size=(192, 144), headings_deg=(0.0,))


def _config() -> Config:
    config = Config()
    config.submap.kind, config.submap.cell_m = "cells", 60.0
    return config


def _write(path: Path, image: np.ndarray, nodata: int | None = None, alpha: np.ndarray | None = None) -> Path:
    bands = image.transpose(2, 0, 1)
    if alpha is not None:
        bands = np.concatenate([bands, alpha[None]])
    profile = {"driver": "GTiff", "width": image.shape[1], "height": image.shape[0], "count": len(bands),
               "dtype": "uint8", "crs": CRS_WORLD, "transform": Affine(GSD, 0, ORIGIN[0], 0, -GSD, ORIGIN[1])}
    if nodata is not None:
        profile["nodata"] = nodata
    if alpha is not None:
        profile["photometric"] = "RGB"
        profile["alpha"] = "YES"
    with rasterio.open(path, "w", **profile) as ds:
        ds.write(bands)
    return path


@pytest.fixture(scope="module")
def world() -> np.ndarray:
    return world_image(SIZE, GSD, seed=3)


@pytest.fixture
def raster(tmp_path: Path, world: np.ndarray) -> Path:
    return _write(tmp_path / "area_20120731.tif", world)


def _queries(raster: Path, n: int = 10, seed: int = 0) -> tuple[list[np.ndarray], np.ndarray, list[Pose]]:
    """Frames rendered from the raster 20 % higher than the prior, at other headings, darker and blurred."""
    ortho = load_ortho(raster)
    rng = np.random.default_rng(seed)
    cam = Camera(192, 144)
    images, truth, poses = [], [], []
    anchor = Anchor(ortho.centre[0], ortho.centre[1], 0.0)
    while len(images) < n:
        e, nn = rng.uniform(-60, 60, 2)
        lat, lon, _ = anchor.to_geodetic(np.array([e, nn, 0.0]))
        pose = Pose(float(lat), float(lon), 48.0, rng.normal(0, 1), rng.normal(0, 1), rng.uniform(-25, 25))
        image, valid = render_frame(ortho, pose, cam)
        if not valid.all():
            continue
        images.append(photometric(image, brightness=-30, contrast=0.8, blur_sigma_px=0.8))
        truth.append((lat, lon))
        poses.append(pose)
    return images, np.array(truth), poses


def _placed(localiser: Localiser, images: list[np.ndarray]) -> np.ndarray:
    return np.array([[e.lat, e.lon] for e in map(localiser.localise, images)])


def _metres(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    dlat = (a[:, 0] - b[:, 0]) * 111_320.0
    dlon = (a[:, 1] - b[:, 1]) * 111_320.0 * math.cos(math.radians(b[0, 0]))
    return np.hypot(dlat, dlon)


def test_prior_localises_frames_beating_trivial_answers(tmp_path: Path, raster: Path, describer) -> None:
    report = build_prior(raster, tmp_path / "p.map", PRIOR, _config(), describer, progress=False)
    assert report.views > 20 and report.cells >= 4
    localiser = Localiser(tmp_path / "p.map", describer)
    images, truth, _ = _queries(raster)
    error = _metres(_placed(localiser, images), truth)
    centre = load_ortho(raster).centre
    centre_error = _metres(np.tile(centre, (len(truth), 1)), truth)
    views = np.concatenate([s.track for s in localiser.submaps])
    true_enu = localiser.manifest.anchor.to_enu(truth[:, 0], truth[:, 1], 0.0)
    nearest_view = np.linalg.norm(views[None, :, :2] - true_enu[:, None, :2], axis=2).min(1)
    assert np.median(error) < 0.35 * np.median(nearest_view), (error, nearest_view)
    assert np.median(error) < 0.1 * np.median(centre_error)
    assert np.percentile(error, 80) < 3.0
    # the exact poses are stored, flagged, never fitted
    s = localiser.submaps[0]
    poses = camera.unpack(s.refine)
    assert s.refine["pose_fixed"].all() and np.allclose(poses.angles, 0.0)
    assert np.allclose(poses.centres[:, 2] - poses.ground_z, 40.0)
    entry = localiser.manifest.flights[0]
    assert entry["prior"] and entry["date"] == "2012-07-31" and entry["crs"] == "EPSG:32631"
    assert entry["gsd_m"] == pytest.approx(GSD, rel=0.01) and entry["complete"]


def _estimates(localiser: Localiser, images: list[np.ndarray]) -> list[tuple]:
    return [(e.enu, e.submap, e.refined, e.inliers, e.heading_deg, e.sigma_m, e.confidence, e.outside_map)
            for e in map(localiser.localise, images)]


def test_lazy_opening_gives_the_same_positions_as_reading_every_file(tmp_path: Path, raster: Path,
                                                                   describer) -> None:
    map_dir = tmp_path / "p.map"
    build_prior(raster, map_dir, PRIOR, _config(), describer, progress=False)
    index = map_dir / mapstore.INDEX
    assert index.exists()  # written by the build
    images, _, _ = _queries(raster, n=6, seed=1)
    want = _estimates(Localiser(map_dir, describer, lazy=False), images)
    assert sum(e[2] for e in want) >= 4  # registered: keypoints and models were read on demand below
    lazy = Localiser(map_dir, describer)
    assert not lazy._held._by_file  # nothing but the index read on opening
    np.testing.assert_equal(_estimates(lazy, images), want)
    assert 0 < len(lazy._held._by_file) < len(lazy.submaps)
    np.testing.assert_equal(_estimates(Localiser(map_dir, describer, held=1), images), want)  # read again each time
    data = bytearray(index.read_bytes())
    data[len(data) // 2] ^= 0xFF
    index.write_bytes(bytes(data))  # a corrupt index is read past (zip CRC) and written again
    np.testing.assert_equal(_estimates(Localiser(map_dir, describer), images), want)
    with np.load(index) as rewritten:
        assert all(rewritten[k] is not None for k in rewritten.files)  # whole again (else a CRC error here)
    index.unlink()  # a map from before the index opens as it did, and gains one
    np.testing.assert_equal(_estimates(Localiser(map_dir, describer), images), want)
    assert index.exists()


def _same(e) -> tuple:
    """What a map opened by area must give as the whole map does (confidence and sigma_m calibrate on what is held)."""
    return e.enu, e.submap, e.refined, e.inliers, e.heading_deg


def test_opening_by_area_gives_the_same_estimates_inside_the_radius(tmp_path: Path, raster: Path,
                                                                    describer) -> None:
    map_dir = tmp_path / "p.map"
    build_prior(raster, map_dir, PRIOR, _config(), describer, progress=False)
    images, truth, _ = _queries(raster, n=6, seed=2)
    whole = Localiser(map_dir, describer)
    want = [_same(whole.localise(image)) for image in images]
    assert sum(w[2] for w in want) >= 4
    at = whole.manifest.anchor.to_enu(truth[:, 0], truth[:, 1], 0.0)[:, :2]
    radius = 60.0  # the cells are 60 m, the views' footprints 46 m wide
    for image, en, w in zip(images, at, want):
        window = Localiser(map_dir, describer, radius_m=radius, around=en)
        assert 0 < len(window.submaps) < len(whole.submaps)  # only the sub-maps about the frame are held
        assert not window._held._by_file
        np.testing.assert_equal(_same(window.localise(image, near=(en, 5.0))), w)
        assert len(window.submaps) < len(whole.submaps) and window.revision == 0  # the window did not move
    # a frame far outside the window: no position known (or the filter lost), the whole map's keyframes say where
    corner = np.array([-110.0, -110.0])
    window = Localiser(map_dir, describer, radius_m=radius, around=corner)
    far = [k for k, en in enumerate(at) if np.linalg.norm(en - corner) > radius + 30]
    assert far
    k = far[0]
    np.testing.assert_equal(_same(window.localise(images[k])), want[k])
    assert window.revision > 0  # it moved
    assert sorted(s.id for s in window.every_submap()) == sorted(s.id for s in whole.submaps)  # what evaluate judges on
    # a confident prediction at the corner keeps the search there: the frame is not found about it
    cornered = Localiser(map_dir, describer, radius_m=radius, around=corner)
    e = cornered.localise(images[k], near=(corner, 5.0))
    assert cornered.revision == 0 and np.linalg.norm(e.enu[:2] - at[k]) > 30
    # the sequence filter gives its prediction: frames in flight order keep the window about the track
    order = np.argsort(at[:, 0])
    track = SequenceFilter(Localiser(map_dir, describer, radius_m=radius, around=at[order[0]]))
    predicted = 0
    for t, k in enumerate(order):
        predicted += track.near() is not None  # (none at first, nor after a rejected fix: then the whole map's)
        np.testing.assert_equal(_same(track.localise(images[k], 3.0 * t).raw), want[k])
    assert predicted >= 3
    (map_dir / mapstore.INDEX).unlink()  # a map from before the index opens by area too (and gains one)
    window = Localiser(map_dir, describer, radius_m=radius, around=at[0])
    np.testing.assert_equal(_same(window.localise(images[0], near=(at[0], 5.0))), want[0])
    assert (map_dir / mapstore.INDEX).exists()
    with np.load(map_dir / mapstore.INDEX) as npz:  # an index that cannot be memory-mapped is written again
        np.savez_compressed(map_dir / mapstore.INDEX, **{k: npz[k] for k in npz.files})
    window = Localiser(map_dir, describer, radius_m=radius, around=at[0])
    np.testing.assert_equal(_same(window.localise(images[0], near=(at[0], 5.0))), want[0])
    assert window.tiles.index is not None


def sub_map_hashes(map_dir: Path) -> list[tuple]:
    """Each sub-map's cell, frames and file hash: equal for two builds of the same raster, byte for byte."""
    return [(r.id, r.cell, r.frames, r.sha256) for r in mapstore.read_manifest(map_dir).submaps]


def test_workers_give_the_same_map(tmp_path: Path, raster: Path, describer) -> None:
    build_prior(raster, tmp_path / "one.map", PRIOR, _config(), describer, progress=False)
    build_prior(raster, tmp_path / "two.map", replace(PRIOR, workers=2), _config(), describer, progress=False)
    assert len(sub_map_hashes(tmp_path / "one.map")) >= 4
    assert sub_map_hashes(tmp_path / "two.map") == sub_map_hashes(tmp_path / "one.map")


def test_second_raster_joins_the_same_cells(tmp_path: Path, raster: Path, world: np.ndarray, describer) -> None:
    map_dir = tmp_path / "p.map"
    first = build_prior(raster, map_dir, PRIOR, _config(), describer, progress=False)
    other = _write(tmp_path / "area_2018-07-16.tif", photometric(world, brightness=20, hue_shift_deg=10))
    second = build_prior(other, map_dir, PRIOR, None, describer, progress=False)
    manifest = mapstore.read_manifest(map_dir)
    assert len(manifest.submaps) == first.cells == second.cells
    assert all(r.revision == 1 for r in manifest.submaps)
    for r in manifest.submaps:
        tags = {f.split("/")[1] for f in r.frames}
        assert tags == {"area_20120731", "area_2018-07-16"}
    assert [e["date"] for e in manifest.flights] == ["2012-07-31", "2018-07-16"]
    again = build_prior(other, map_dir, PRIOR, None, describer, progress=False)  # already there: nothing redone
    assert again.cells == 0 and again.skipped_cells == second.cells


def test_killed_build_leaves_a_map_that_opens_and_resumes(tmp_path: Path, raster: Path, describer,
                                                         monkeypatch) -> None:
    full = build_prior(raster, tmp_path / "full.map", PRIOR, _config(), describer, progress=False)
    real = Learner.add_posed
    calls = []

    def dying(self, *args, **kwargs):
        if len(calls) == 3:
            raise KeyboardInterrupt  # killed between two cells' writes
        calls.append(1)
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Learner, "add_posed", dying)
    with pytest.raises(KeyboardInterrupt):
        build_prior(raster, tmp_path / "p.map", PRIOR, _config(), describer, progress=False)
    monkeypatch.setattr(Learner, "add_posed", real)
    opened = Localiser(tmp_path / "p.map", describer)
    assert len(opened.submaps) == 3 and not opened.manifest.flights[0]["complete"]
    resumed = build_prior(raster, tmp_path / "p.map", PRIOR, None, describer, progress=False)
    assert resumed.skipped_cells == 3 and resumed.cells == full.cells - 3
    manifest, whole = mapstore.read_manifest(tmp_path / "p.map"), mapstore.read_manifest(tmp_path / "full.map")
    assert sorted(f for r in manifest.submaps for f in r.frames) == sorted(f for r in whole.submaps for f in r.frames)


def test_raster_in_another_crs_gives_the_same_positions(tmp_path: Path, raster: Path, describer) -> None:
    geo = tmp_path / "geo.tif"
    with rasterio.open(raster) as src:
        dst_crs = CRS.from_epsg(4326)
        transform, width, height = calculate_default_transform(src.crs, dst_crs, src.width, src.height, *src.bounds)
        profile = src.profile | {"crs": dst_crs, "transform": transform, "width": width, "height": height,
                                 "nodata": 0}
        with rasterio.open(geo, "w", **profile) as dst:
            for b in range(1, src.count + 1):
                reproject(rasterio.band(src, b), rasterio.band(dst, b), dst_crs=dst_crs, resampling=Resampling.bilinear)
    images, truth, _ = _queries(raster, n=6, seed=1)
    placed = []
    for name, r in (("utm", raster), ("geo", geo)):
        build_prior(r, tmp_path / f"{name}.map", PRIOR, _config(), describer, progress=False)
        placed.append(_placed(Localiser(tmp_path / f"{name}.map", describer), images))
    assert np.median(_metres(placed[0], truth)) < 1.5 and np.median(_metres(placed[1], truth)) < 1.5
    assert np.median(_metres(placed[0], placed[1])) < 1.0


@pytest.mark.parametrize("how", ["nodata", "alpha"])
def test_nodata_is_never_in_a_view(tmp_path: Path, world: np.ndarray, describer, how: str) -> None:
    hole = np.zeros(world.shape[:2], bool)
    hole[150:300, 100:260] = True  # 75 × 80 m
    image = world.copy()
    if how == "nodata":
        image = np.maximum(image, 1)
        image[hole] = 0
        path = _write(tmp_path / "holed.tif", image, nodata=0)
    else:
        path = _write(tmp_path / "holed.tif", image, alpha=np.where(hole, 0, 255).astype(np.uint8))
    report = build_prior(path, tmp_path / "p.map", PRIOR, _config(), describer, progress=False)
    assert report.views > 10
    ortho = load_ortho(path)
    assert not ortho.valid[hole].any()
    manifest = mapstore.read_manifest(tmp_path / "p.map")
    cam = Camera(*PRIOR.image_size, PRIOR.fov_deg)
    for record in manifest.submaps:
        submap = mapstore.load_submap(tmp_path / "p.map", record)
        poses = camera.unpack(submap.refine)
        for centre, angles in zip(poses.centres, poses.angles):
            lat, lon, _ = manifest.anchor.to_geodetic(np.array([centre[0], centre[1], 0.0]))
            _, valid = render_frame(ortho, Pose(lat, lon, centre[2] - poses.ground_z, *np.degrees(angles)), cam)
            assert valid.all()


def test_bad_input_is_one_line_and_exit_2(tmp_path: Path, raster: Path, capsys) -> None:
    text = tmp_path / "notes.tif"
    text.write_text("not a raster")
    plain = tmp_path / "plain.tif"
    with rasterio.open(plain, "w", driver="GTiff", width=64, height=64, count=3, dtype="uint8") as ds:
        ds.write(np.zeros((3, 64, 64), np.uint8))
    far = tmp_path / "far.csv"
    far.write_text("lat,lon\n10.0,10.0\n10.001,10.0\n10.001,10.001\n")
    cases = [[str(text)], [str(plain)], [str(raster), "--area", str(far)], [str(raster), "--altitude", "90000"],
             [str(tmp_path / "missing.tif")]]
    for args in cases:
        assert main(["prior", *args, "--map", str(tmp_path / "bad.map"), "--quiet"]) == 2, args
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("skyloc: error:"), err


@pytest.mark.slow
def test_sigkill_during_prior_leaves_a_map_that_opens(tmp_path: Path, raster: Path) -> None:
    """The real command killed (SIGKILL) once a few cells are written: the map opens; a rerun completes it."""
    import os
    import signal
    import subprocess
    import sys
    import time

    map_dir = tmp_path / "k.map"
    cmd = [sys.executable, "-m", "skyloc.cli", "prior", str(raster), "--map", str(map_dir), "--altitude", "40",
           "--size", "192x144", "--quiet"]
    env = os.environ | {"PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if (map_dir / "manifest.json").exists() and len(mapstore.read_manifest(map_dir).submaps) >= 2:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    opened = Localiser(map_dir)
    assert len(opened.submaps) >= 2
    assert subprocess.run(cmd, env=env, capture_output=True).returncode == 0
    manifest = mapstore.read_manifest(map_dir)
    assert manifest.flights[0]["complete"] and len(manifest.submaps) > len(opened.submaps)
