"""The method on the real flights of ../shared/data, against the answers a broken pipeline would give.

Every accuracy test computes on the same frames the trivial answers (the centre of the training track, the
map's first frame; the nearest frame where the claim is interpolation) and asserts the method beats them by a
margin set from the figure measured on these flights (given beside each threshold, default config unless said).
`tests/mutations.py` breaks the method on purpose and checks that these tests notice.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from skyloc import mapstore
from skyloc.cli import main
from skyloc.config import Config
from skyloc.describe import Describer, make_describer
from skyloc.evaluate import evaluate
from skyloc.io.sources import read_manifest
from skyloc.localiser import Localiser

from conftest import DATA, geodetic_distance, need_data, results_arrays, trivial_errors

pytestmark = pytest.mark.slow


def config(kind: str = "svr", refine: bool | None = None, search: str | None = None) -> Config:
    """The default config with an estimator (and optionally refinement and search) chosen."""
    c = Config()
    c.estimator.kind = kind
    if refine is not None:
        c.estimator.refine = refine
    if search is not None:
        c.search.method = search
    return c


class Maps:
    """Maps of the shared flights learnt on train.csv and evaluated on test.csv, once per configuration."""

    def __init__(self, folder: Path, describer: Describer) -> None:
        self.folder, self.describer = folder, describer
        self._done: dict[tuple, tuple[Localiser, dict]] = {}

    def evaluated(self, flight: str, **settings) -> tuple[Localiser, dict]:
        from skyloc.learner import learn

        c = config(**settings)
        key = (flight, json.dumps(c.to_dict(), sort_keys=True))
        if key not in self._done:
            need_data(DATA / flight / "train.csv")
            map_dir = self.folder / f"{flight}-{len(self._done)}.map"
            learn(read_manifest(DATA / flight / "train.csv"), map_dir, c, self.describer, progress=False)
            localiser = Localiser(map_dir, self.describer)
            self._done[key] = localiser, evaluate(localiser, read_manifest(DATA / flight / "test.csv"), progress=False)
        return self._done[key]


@pytest.fixture(scope="module")
def maps(tmp_path_factory) -> Maps:
    return Maps(tmp_path_factory.mktemp("maps"), make_describer(Config().descriptor))


def track(localiser: Localiser) -> np.ndarray:
    return np.concatenate([s.track for s in localiser.submaps])


def test_seneca_beats_the_trivial_answers(maps):
    localiser, results = maps.evaluated("seneca")
    truth, estimate = results_arrays(results)
    trivial = trivial_errors(truth, track(localiser))
    mean = results["error_m"]["mean"]
    # measured: mean 50.1 m; the track's centre 125.5 m, the first frame 219.1 m (42 test frames, 25 sub-maps)
    assert mean < 0.6 * trivial["centre"].mean()
    assert mean < 0.35 * trivial["first"].mean()
    swapped = np.linalg.norm(estimate[:, [1, 0, 2]] - truth, axis=1).mean()
    assert mean < 0.4 * swapped  # a frame turned about the diagonal (east ↔ north): measured 284 m


def test_seneca_finds_the_true_sub_map_far_more_often_than_chance(maps):
    localiser, results = maps.evaluated("seneca")
    chance = 1 / len(localiser.submaps)
    assert results["submap_accuracy"] > 5 * chance  # measured 0.36 with 25 sub-maps (chance 0.04)


@pytest.mark.parametrize("flight", ["brighton", "seneca"])
def test_keyframes_come_back_to_their_own_gps(maps, flight):
    """A keyframe image is in the map as it is: the search must find its sub-map and the estimate its GPS.
    (The search and the SVRs alone: verification may rightly place a frame by an overlapping sub-map's frame.)"""
    localiser, _ = maps.evaluated(flight, refine=False)
    frames = {f.path.name: f for f in read_manifest(DATA / flight / "train.csv").frames}
    errors, found = [], []
    for record in localiser.manifest.submaps:
        for k in record.keyframes:
            frame = frames[record.frames[k]]
            e = localiser.localise_file(frame.path)
            found.append(e.submap == record.id)
            errors.append(geodetic_distance(e.lat, e.lon, e.alt, frame.lat, frame.lon, frame.alt))
    assert all(found)
    # measured: 0.17 m (the SVRs' ε-tube of 0.1 m per axis) for 73 of Seneca's 75 keyframes, 9 and 12 m for two
    # whose sub-map holds a frame that looks alike elsewhere (C = 100 bounds the fit); Brighton 9 of 9 at 0.17 m
    assert np.median(errors) < 0.5 and np.mean(np.array(errors) < 1.0) > 0.9


def test_svr_places_test_frames_between_training_frames(maps):
    """The SVRs regress: a test frame's estimate lies between learnt positions, not on one of them."""
    localiser, results = maps.evaluated("seneca", kind="svr", refine=False)
    _, estimate = results_arrays(results)
    off_track = np.linalg.norm(estimate[:, None] - track(localiser)[None], axis=2).min(1)
    assert np.median(off_track) > 3.0  # measured 9.9 m; a nearest-frame answer is 0
    truth, _ = results_arrays(results)
    centre = trivial_errors(truth, track(localiser))["centre"]  # off the track too, but far from the truth
    assert results["error_m"]["mean"] < 0.6 * centre.mean()  # measured 50.1 m against 125.5 m


def test_svr_beats_the_nearest_frame_on_brighton(maps):
    """Brighton's test frames lie between training frames ~15 m apart: interpolating beats copying a neighbour."""
    _, svr = maps.evaluated("brighton", kind="svr", refine=False)
    _, nearest = maps.evaluated("brighton", kind="nearest", refine=False)
    assert svr["error_m"]["mean"] < 0.9 * nearest["error_m"]["mean"]  # measured 20.7 vs 26.1 m (4 test frames)


def test_refine_moves_registered_real_frames_closer(maps):
    _, plain = maps.evaluated("seneca", kind="svr", refine=False)
    _, refined = maps.evaluated("seneca", kind="svr", refine=True)
    registered = np.array([r["refined"] for r in refined["frames"]])
    before = np.linalg.norm(np.subtract(*results_arrays(plain)), axis=1)[registered]
    after = np.linalg.norm(np.subtract(*results_arrays(refined)), axis=1)[registered]
    assert refined["refined_share"] > 0.15  # measured 0.31
    assert np.median(after) < 0.6 * np.median(before)  # the registered frames: measured 11.0 m vs 28.0 m


def test_localise_search_override(maps, tmp_path, capsys):
    """`skyloc localise --search histogram` on a map learnt with cnn search uses the histograms (without
    verification, which would override either search's sub-map where the image registers)."""
    localiser, _ = maps.evaluated("seneca", refine=False)
    assert localiser.config.search.method == "cnn"
    images = [f.path for f in read_manifest(DATA / "seneca" / "test.csv").frames]
    out = tmp_path / "pos.csv"
    assert main(["localise", str(localiser.map_dir), *map(str, images), "--search", "histogram", "--csv", str(out),
                 "--quiet"]) == 0
    searched = [int(r["submap"]) for r in csv.DictReader(out.open())]
    by_histogram = Localiser(localiser.map_dir, maps.describer, search="histogram")
    assert searched == [by_histogram.localise_file(p).submap for p in images]
    assert sum(a != localiser.localise_file(p).submap for a, p in zip(searched, images)) >= 5  # measured 0.36 vs 0.43
    assert mapstore.read_manifest(localiser.map_dir).config["search"]["method"] == "cnn"  # the map is unchanged


# --- learning from an image folder, appending, datums ------------------------------------------------------------

def split_folders(root: Path, flight: str = "brighton") -> dict[str, Path]:
    """train/ and test/ folders of links to the flight's images, as a user's image folders."""
    folders = {}
    for split in ("train", "test"):
        folder = root / split
        folder.mkdir()
        for frame in read_manifest(DATA / flight / f"{split}.csv").frames:
            (folder / frame.path.name).symlink_to(frame.path)
        folders[split] = folder
    return folders


def relative_altitudes(flight: str = "brighton") -> dict[str, float]:
    with open(DATA / flight / "gps.csv", newline="") as f:
        return {r["file"]: float(r["rel_alt"]) for r in csv.DictReader(f)}


def test_learn_an_image_folder_with_relative_altitude(tmp_path, capsys):
    folders = split_folders(tmp_path)
    map_dir, metrics = tmp_path / "map", tmp_path / "m.json"
    assert main(["learn", str(folders["train"]), "--map", str(map_dir), "--altitude", "relative", "--quiet"]) == 0
    manifest = mapstore.read_manifest(map_dir)
    assert manifest.altitude_datum == "takeoff" and manifest.flights[0]["frames"] == 14
    assert main(["evaluate", str(map_dir), str(folders["test"]), "--altitude", "relative", "--json", str(metrics),
                 "--quiet"]) == 0
    results = json.loads(metrics.read_text())
    assert results["n"] == 4
    above_takeoff = relative_altitudes()
    assert all(abs(r["alt"] - above_takeoff[r["file"]]) < 1.0 for r in results["frames"])  # measured ≤ 0.1 m off 40 m
    truth, _ = results_arrays(results)
    trivial = trivial_errors(truth, track(Localiser(map_dir)))
    assert results["error_m"]["mean"] < 0.9 * trivial["centre"].mean()  # measured 20.7 m vs 26.6 m
    assert results["error_m"]["mean"] < 0.6 * trivial["first"].mean()  # measured 20.7 m vs 46.4 m


def test_appending_a_flight_of_another_altitude_datum_is_refused(tmp_path, capsys):
    folders = split_folders(tmp_path)
    map_dir = tmp_path / "map"
    assert main(["learn", str(folders["train"]), "--map", str(map_dir), "--altitude", "relative", "--quiet"]) == 0
    before = (map_dir / mapstore.MANIFEST).read_bytes()
    capsys.readouterr()
    assert main(["learn", str(folders["test"]), "--map", str(map_dir), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("skyloc: error:") and "\n" not in err and "takeoff" in err and "msl" in err
    assert (map_dir / mapstore.MANIFEST).read_bytes() == before


def write_rows(path: Path, frames) -> Path:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["file", "lat", "lon", "alt"])
        w.writerows([[str(fr.path), repr(fr.lat), repr(fr.lon), repr(fr.alt)] for fr in frames])
    return path


@pytest.mark.parametrize("options", [["--estimator", "svr"], ["--estimator", "single"],
                                     ["--estimator", "svr", "--refine"]], ids=["svr", "single", "svr-refine"])
def test_a_second_flight_grows_the_map(tmp_path, capsys, options):
    """Seneca's training frames as two flights (its west and its east half, each in time order): after the second
    is appended, test frames over the east half are localised there, through the command line."""
    from skyloc.flight import Anchor

    train = read_manifest(DATA / "seneca" / "train.csv").frames
    anchor = Anchor(train[0].lat, train[0].lon, train[0].alt)
    east = np.array([anchor.to_enu(f.lat, f.lon, f.alt) for f in train])
    west = east[:, 0] < np.median(east[:, 0])
    first, second = [f for f, w in zip(train, west) if w], [f for f, w in zip(train, west) if not w]
    test = [t for t in read_manifest(DATA / "seneca" / "test.csv").frames
            if not west[np.argmin(np.linalg.norm(east - anchor.to_enu(t.lat, t.lon, t.alt), axis=1))]]
    a, b = write_rows(tmp_path / "a.csv", first), write_rows(tmp_path / "b.csv", second)
    over_b = write_rows(tmp_path / "test_b.csv", test)
    map_dir = tmp_path / "map"

    def evaluated() -> dict:
        assert main(["evaluate", str(map_dir), str(over_b), "--json", str(tmp_path / "m.json"), "--quiet"]) == 0
        return json.loads((tmp_path / "m.json").read_text())

    assert main(["learn", str(a), "--map", str(map_dir), "--quiet", *options]) == 0
    n_first = len(mapstore.read_manifest(map_dir).submaps)
    alone = evaluated()
    assert main(["learn", str(b), "--map", str(map_dir), "--quiet"]) == 0
    grown = evaluated()
    manifest = mapstore.read_manifest(map_dir)
    assert len(manifest.flights) == 2 and len(manifest.submaps) > n_first
    truth, _ = results_arrays(grown)
    trivial = trivial_errors(truth, track(Localiser(map_dir)))
    # measured on the 18 test frames over the east half (svr / single / svr+refine): the west flight alone
    # 170 / 191 / 168 m, grown 36.9 / 36.8 / 40.7 m; the grown map's track centre 118.7 m, first frame 190.9 m
    assert grown["error_m"]["mean"] < 0.5 * alone["error_m"]["mean"]
    assert grown["error_m"]["mean"] < 0.6 * trivial["centre"].mean()
    if grown["submap_accuracy"] is not None:
        assert np.mean([r["submap"] >= n_first for r in grown["frames"]]) > 0.7  # the new sub-maps: measured 1.0
    if "--refine" in options:
        assert grown["refined_share"] > 0.1  # measured 0.33
