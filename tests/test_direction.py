"""A GPS tag offset from the image in the aircraft's frame (a camera–GPS lag): measured by the map where it holds
ground flown both ways, unobservable (not measured) where it holds one way; candidates flown the other way
corrected by the measured offset (`estimator.tag_offset`)."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from skyloc.config import Config
from skyloc.evaluate import evaluate
from skyloc.flight import Flight, flight_enu
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser
from skyloc.registration import offset

from skyloc.describe import Describer, make_describer

from conftest import ANCHOR, DATA, TinyBackbone, ground_texture, need_data, trivial_errors, write_line_flight

LAG_M = 6.0  # each tag lies this far behind its image along the flight (0.6 s at 10 m/s)


def _lagged(folder: Path, xs: list[float], name: str, westward: bool, texture: np.ndarray) -> list[list[str]]:
    """Rows of a line flown east (or west) whose tags trail their images by LAG_M."""
    path = write_line_flight(folder, xs, name, texture, westward=westward)
    rows = list(csv.reader(open(path)))[1:]
    for row, x in zip(rows, xs):
        lat, lon, _ = ANCHOR.to_geodetic(np.array([x + (LAG_M if westward else -LAG_M), 0.0, 0.0]))
        row[1], row[2] = f"{lat:.9f}", f"{lon:.9f}"
    return rows


def _write(folder: Path, name: str, rows: list[list[str]]) -> Path:
    path = folder / name
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows([["file", "lat", "lon", "alt", "time"], *rows])
    return path


@pytest.fixture(scope="module")
def both_ways(tmp_path_factory):
    """A 600 m line flown east, then back west over the same ground, tags lagging; test frames flown east."""
    tmp_path = tmp_path_factory.mktemp("both_ways")
    texture = ground_texture(seed=5)
    xs = [10.0 * i for i in range(60)]
    east = _lagged(tmp_path, xs, "east.csv", False, texture)
    west = _lagged(tmp_path, xs[::-1], "west.csv", True, texture)
    for i, row in enumerate(west):
        row[4] = str(2000 + i)
    train = _write(tmp_path, "train.csv", east + west)
    test = _write(tmp_path, "test.csv", _lagged(tmp_path, [10.0 * i + 5 for i in range(3, 56, 4)], "q.csv", False,
                                                texture))
    report = learn(read_manifest(train), tmp_path / "map", Config(), Describer(TinyBackbone()), progress=False)
    return tmp_path / "map", test, report


def read_manifest_json(map_dir: Path) -> dict:
    return json.loads((map_dir / "manifest.json").read_text())


def _errors(map_dir: Path, test: Path, describer, tag_offset: bool) -> np.ndarray:
    """Per test frame, the horizontal error (m) against its tag, with the correction on or off."""
    localiser = Localiser(map_dir, describer)
    localiser.verifier.correct = tag_offset
    result = evaluate(localiser, read_manifest(test), progress=False)
    return np.array([np.linalg.norm(np.subtract(f["estimate"][:2], f["truth"][:2])) for f in result["frames"]])


def test_the_map_measures_the_tag_offset_of_a_line_flown_both_ways(both_ways):
    map_dir, _, report = both_ways
    tags = report.tag_offset
    assert tags is not None and tags.registrations >= offset.MIN_PLACED
    assert tags.along_m == pytest.approx(-LAG_M, abs=1.5) and tags.across_m == pytest.approx(0.0, abs=1.5)
    assert tags.speed_mps == pytest.approx(10.0, rel=0.05) and tags.lag_s == pytest.approx(0.6, abs=0.15)
    stored = [f["tag_offset"] for f in read_manifest_json(map_dir)["flights"]]
    assert stored[-1]["along_m"] == pytest.approx(tags.along_m, abs=1e-3)


def test_a_line_flown_one_way_measures_no_offset(tmp_path, describer):
    """One direction learnt: the offset shifts the whole map rigidly, and nothing in its images can see it."""
    rows = _lagged(tmp_path, [10.0 * i for i in range(60)], "east.csv", False, ground_texture(seed=5))
    report = learn(read_manifest(_write(tmp_path, "train.csv", rows)), tmp_path / "map", Config(), describer,
                   progress=False)
    assert report.tag_offset is None
    assert "tag_offset" not in read_manifest_json(tmp_path / "map")["flights"][-1]


def test_the_measured_offset_places_a_query_in_its_tags_convention(both_ways, describer):
    """Placed from every candidate uncorrected, some test frames take the westbound frames' tags (2 × 6 m off);
    with the candidates flown the other way corrected by the measured offset, each is placed near its own (lagging)
    tag, and better than the trivial answers."""
    map_dir, test, _ = both_ways
    every = _errors(map_dir, test, describer, False)
    corrected = _errors(map_dir, test, describer, True)
    assert np.max(every) > 1.5 * LAG_M  # the other way's tags: twice the offset
    assert np.median(corrected) < 2.5 and np.max(corrected) < LAG_M
    truth = np.array([[10.0 * i + 5 - LAG_M, 0.0] for i in range(3, 56, 4)])
    track = np.array([[10.0 * i - LAG_M, 0.0] for i in range(60)] + [[10.0 * i + LAG_M, 0.0] for i in range(60)])
    for name, trivial in trivial_errors(truth, track).items():
        assert np.median(corrected) < 0.3 * np.median(trivial), name
    nearest = np.min(np.linalg.norm(truth[:, None] - track[None], axis=2), axis=1)  # 3 m: a westbound tag
    assert np.median(corrected) < 0.5 * np.median(nearest) and np.median(corrected) < 0.5 * np.median(every)


@pytest.mark.slow
def test_the_offset_m2ea_measures_flown_both_ways_explains_and_removes_its_one_way_shift(tmp_path):
    """m2ea (real, thermal): learnt eastbound, its westbound test frames are placed ~10 m east of their tags. Its
    frames both ways together measure the tags' offset; −2·b predicts that shift, and applied to the one-way map
    it places the frames closer than without it and than the trivial answers. (b is measured with the test frames'
    own tags: this checks the measurement and the correction, it is not a result of the split.)"""
    folder = need_data(DATA / "thermal" / "m2ea")
    train, test = read_manifest(folder / "train.csv"), read_manifest(folder / "test.csv")
    describer = make_describer(Config().descriptor)
    both = Flight(sorted(train.frames + test.frames, key=lambda f: f.time), train.source)
    tags = learn(both, tmp_path / "both", Config(), describer, progress=False).tag_offset
    assert tags is not None and tags.significant
    learn(train, tmp_path / "one", Config(), describer, progress=False)
    localiser = Localiser(tmp_path / "one", describer)
    result = evaluate(localiser, test, progress=False)
    truth, estimate = (np.array([f[k][:2] for f in result["frames"]]) for k in ("truth", "estimate"))
    west = np.array([-1.0, 0.0])  # the test line's direction of flight
    shift = float(np.median((estimate - truth) @ west))
    assert shift == pytest.approx(-2.0 * tags.along_m, abs=3.0)
    localiser.verifier.offset, localiser.verifier.correct = tags, True
    fixed = evaluate(localiser, test, progress=False)
    after = np.median([np.linalg.norm(np.subtract(f["estimate"][:2], f["truth"][:2])) for f in fixed["frames"]])
    before = np.median(np.linalg.norm(estimate - truth, axis=1))
    assert after < 0.6 * before
    track = flight_enu(train, localiser.manifest.anchor)[:, :2]
    nearest = np.min(np.linalg.norm(truth[:, None] - track[None], axis=2), axis=1)
    for name, trivial in {**trivial_errors(truth, track), "nearest": nearest}.items():
        assert after < 0.3 * np.median(trivial), name
