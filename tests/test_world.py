"""The generated world: deterministic, fast, geo-referenced, locally distinctive, cached."""

import hashlib

import numpy as np
import pytest
import rasterio
from rasterio.warp import transform as warp_transform

from skyloc.errors import SkylocError
from skyloc.sim import world
from skyloc.sim.simulate import SimConfig, simulate

SMALL = dict(size_px=(400, 300), gsd_m=2.0)  # 800 × 600 m


def _digest(image: np.ndarray) -> str:
    return hashlib.sha256(image.tobytes()).hexdigest()


def test_same_seed_same_pixels_other_seed_differs():
    a = world.world_image(seed=1, **SMALL)
    assert a.shape == (300, 400, 3) and a.dtype == np.uint8
    assert _digest(a) == _digest(world.world_image(seed=1, **SMALL))
    assert _digest(a) != _digest(world.world_image(seed=2, **SMALL))


def test_world_of_any_size_is_rgb_and_textured():
    """Speed is for benchmarks/ (a timed assertion here failed on a busy machine); this checks what is made."""
    image = world.world_image(size_px=(800, 600), gsd_m=1.0, seed=3)
    assert image.shape == (600, 800, 3) and image.dtype == np.uint8
    assert image.reshape(-1, 3).std(0).min() > 10  # not a flat fill


def test_geotiff_is_georeferenced_in_utm_31n(tmp_path):
    path = world.generate_world(tmp_path / "w.tif", seed=1, **SMALL)
    with rasterio.open(path) as ds:
        assert ds.crs.to_epsg() == 32631 and ds.count == 3 and (ds.width, ds.height) == (400, 300)
        assert ds.res == (2.0, 2.0) and (ds.bounds.left, ds.bounds.top) == world.ORIGIN
        assert ds.tags()["generator_version"] == str(world.GENERATOR_VERSION)
        lon, lat = warp_transform(ds.crs, "EPSG:4326", [ds.bounds.left], [ds.bounds.top])
        assert lat[0] == pytest.approx(45.0, abs=0.05) and lon[0] == pytest.approx(3.0, abs=0.05)
        assert _digest(ds.read().transpose(1, 2, 0)) == _digest(world.world_image(seed=1, **SMALL))


def test_places_100_m_apart_look_different():
    image = world.world_image(size_px=(600, 450), gsd_m=1.0, seed=5).astype(float).mean(axis=2)
    rng = np.random.default_rng(0)
    side, offset = 50, 100  # 50 m patches, 100 m apart
    scores = []
    for _ in range(60):
        r, c = rng.integers(0, 450 - side), rng.integers(0, 600 - side - offset)
        a, b = image[r:r + side, c:c + side], image[r:r + side, c + offset:c + offset + side]
        scores.append(abs(np.corrcoef(a.ravel(), b.ravel())[0, 1]))
        assert a.std() > 2.0  # textured everywhere
    assert np.median(scores) < 0.3


def test_ensure_world_generates_once_and_caches(tmp_path, monkeypatch):
    monkeypatch.setattr(world, "DEFAULT_SIZE_PX", (200, 150))
    monkeypatch.setattr(world, "DEFAULT_GSD_M", 4.0)
    monkeypatch.setenv("SKYLOC_CACHE", str(tmp_path / "cache"))
    assert world.default_cache_dir() == tmp_path / "cache"
    path = world.ensure_world()
    assert path.parent == tmp_path / "cache" and f"v{world.GENERATOR_VERSION}" in path.name
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary left behind
    stamp = path.stat().st_mtime_ns
    assert world.ensure_world() == path and path.stat().st_mtime_ns == stamp
    monkeypatch.delenv("SKYLOC_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert world.default_cache_dir() == tmp_path / "xdg" / "skyloc"
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(SkylocError, match="cannot write"):
        world.ensure_world(blocker / "sub")


def test_a_flight_over_the_world(tmp_path):
    path = world.generate_world(tmp_path / "w.tif", size_px=(500, 400), gsd_m=1.0, seed=2)
    report = simulate(path, tmp_path / "flight", SimConfig(image_size=(128, 96), speed_mps=25.0), progress=False)
    assert report.n_written > 20 and report.n_dropped == 0
