"""Shared fixtures: a synthetic ground texture flown along a line, and a tiny stand-in backbone."""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from skyloc.describe import Describer
from skyloc.flight import Anchor

ANCHOR = Anchor(46.0, 7.0, 500.0)
DATA = Path(os.environ.get("SKYLOC_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data")  # ../shared/data


def need_data(path: Path) -> Path:
    """A file of ../shared/data that a slow test needs. Missing, the test fails (a run without the data must not
    pass); with SKYLOC_ALLOW_MISSING_DATA=1 it is skipped instead."""
    path = Path(path)
    if not path.exists():
        why = f"no shared data at {path} (set SKYLOC_DATA, or SKYLOC_ALLOW_MISSING_DATA=1 to skip)"
        if os.environ.get("SKYLOC_ALLOW_MISSING_DATA") == "1":
            pytest.skip(why)
        pytest.fail(why, pytrace=False)
    return path


def load_split(root: Path, split: str) -> tuple[list[np.ndarray], np.ndarray]:
    """RGB frames and their (north, east) metres from a flight folder's manifest."""
    with open(root / f"{split}.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    frames = [cv2.cvtColor(cv2.imread(str(root / "images" / r["file"])), cv2.COLOR_BGR2RGB) for r in rows]
    lat = np.array([float(r["lat"]) for r in rows])
    lon = np.array([float(r["lon"]) for r in rows])
    return frames, np.stack([lat * 111_320.0, lon * 111_320.0 * np.cos(np.radians(lat.mean()))], axis=1)


@dataclass
class TinyBackbone:
    """4 × 4 colour thumbnail as a 'CNN feature': similar views give similar features, and it is instant."""

    name: str = "tiny"
    dim: int = 48
    input_size: int = 128

    def preprocess(self, images) -> np.ndarray:
        return np.stack([cv2.resize(i, (4, 4), interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
                         for i in images])

    def forward_batch(self, x: np.ndarray) -> np.ndarray:
        return x - x.mean(1, keepdims=True)

    def describe(self, images) -> np.ndarray:
        return self.forward_batch(self.preprocess(images))


@pytest.fixture
def describer() -> Describer:
    return Describer(TinyBackbone())


def naip_colour(year: str) -> np.ndarray:
    """NAIP's tile of `year` (../shared/data/naip, 5 m/px) by its colour bands (the GeoTIFF's red, green and blue, as
    the simulator renders it and `benchmarks/bench_registration.py --naip` reads it; OpenCV's own reader takes the
    fourth band, near infrared, for alpha and multiplies the colours by it); skipped where the data is absent."""
    from skyloc.sim.render import load_ortho

    path = next((DATA / "naip").glob(f"m_*_{year}*.tif"), None)
    if path is None:
        pytest.skip("no NAIP data")
    return np.ascontiguousarray(load_ortho(path).image[:, :, :3])


def ground_texture(seed: int = 0, width: int = 1400, height: int = 300) -> np.ndarray:
    """Smooth random colour blobs plus fine grain, 1 px = 1 m: every place looks different and has corners."""
    rng = np.random.default_rng(seed)
    blobs = cv2.resize(rng.random((height // 10, width // 10, 3)).astype(np.float32), (width, height),
                       interpolation=cv2.INTER_CUBIC)
    grain = cv2.resize(rng.random((height // 3, width // 3, 3)).astype(np.float32), (width, height),
                       interpolation=cv2.INTER_LINEAR)
    return (np.clip(0.6 * blobs + 0.4 * grain, 0, 1) * 255).astype(np.uint8)


def write_line_flight(folder: Path, xs: list[float], name: str = "flight.csv", texture: np.ndarray | None = None,
                      anchor: Anchor = ANCHOR, westward: bool = False, north: int = 0) -> Path:
    """Frames of 128 m × 128 m centred at (x, 150 − north) of the texture (image up = north), flown east (or west:
    the view turned 180°)."""
    texture = ground_texture() if texture is None else texture
    (folder / "images").mkdir(parents=True, exist_ok=True)
    rows = []
    for i, x in enumerate(xs):
        x0 = int(round(x)) - 64 + 100
        crop = texture[86 - north:214 - north, x0:x0 + 128]
        if westward:
            crop = crop[::-1, ::-1]
        file = f"{name[:-4]}_{i:04d}.jpg"
        cv2.imwrite(str(folder / "images" / file), cv2.cvtColor(crop, cv2.COLOR_RGB2BGR))
        lat, lon, alt = anchor.to_geodetic(np.array([x, float(north), 0.0]))
        rows.append([file, f"{lat:.9f}", f"{lon:.9f}", f"{alt:.3f}", f"{1000 + i}"])
    path = folder / name
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["file", "lat", "lon", "alt", "time"])
        w.writerows(rows)
    return path


@pytest.fixture
def line_flight(tmp_path: Path) -> tuple[Path, Path]:
    """A 1 km line: training frames every 10 m, test frames half-way between them."""
    train = write_line_flight(tmp_path, [10.0 * i for i in range(100)], "train.csv")
    test = write_line_flight(tmp_path, [10.0 * i + 5 for i in range(0, 99, 7)], "test.csv")
    return train, test


@pytest.fixture(autouse=True, scope="session")
def private_cache(tmp_path_factory) -> Path:
    """Exported ONNX models and generated worlds go to a per-session folder, not the user's cache."""
    import os

    folder = tmp_path_factory.mktemp("skyloc-cache")
    old = os.environ.get("SKYLOC_CACHE")
    os.environ["SKYLOC_CACHE"] = str(folder)
    yield folder
    if old is None:
        os.environ.pop("SKYLOC_CACHE", None)
    else:
        os.environ["SKYLOC_CACHE"] = old


def trivial_errors(truth: np.ndarray, track: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame errors (m) of the answers a broken pipeline gives: always the centre of the training track, always
    the map's first frame. Accuracy tests must beat both on the same frames."""
    return {"centre": np.linalg.norm(truth - track.mean(0), axis=1), "first": np.linalg.norm(truth - track[0], axis=1)}


def results_arrays(results: dict) -> tuple[np.ndarray, np.ndarray]:
    """(truth, estimate) ENU arrays of an `evaluate` result."""
    return (np.array([r["truth"] for r in results["frames"]]), np.array([r["estimate"] for r in results["frames"]]))


def geodetic_distance(lat: float, lon: float, alt: float, lat0: float, lon0: float, alt0: float) -> float:
    """Metres between two WGS-84 points (pymap3d), for checks that a wrong lat/lon cannot pass."""
    import pymap3d

    return float(np.linalg.norm(pymap3d.geodetic2enu(lat, lon, alt, lat0, lon0, alt0)))


@pytest.fixture
def figures(monkeypatch) -> list:
    """Matplotlib figures that code under test closes, kept open so a test can read what was drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kept: list = []
    close = plt.close
    monkeypatch.setattr(plt, "close", lambda fig=None: kept.append(fig))
    yield kept
    for fig in kept:
        close(fig)


def drawn(fig, points: np.ndarray) -> list:
    """The lines of a figure whose (x, y) data are exactly these points' first two columns."""
    points = np.asarray(points, float)[:, :2]
    return [line for ax in fig.axes for line in ax.lines
            if np.shape(line.get_xydata()) == points.shape and np.allclose(line.get_xydata(), points, atol=1e-6)]


def colour_pixels(png: Path, rgb: tuple[float, float, float], tolerance: int = 12) -> int:
    """How many pixels of a PNG are this colour (matplotlib RGB in 0–1)."""
    image = cv2.cvtColor(cv2.imread(str(png)), cv2.COLOR_BGR2RGB).astype(int)
    return int((np.abs(image - np.array(rgb) * 255).max(axis=2) <= tolerance).sum())
