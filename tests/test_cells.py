"""Sub-maps by place (`[submap] kind = "cells"`): a revisit refits its cell's sub-map, atomically, and everything
that holds sub-maps (the learner, a live Localiser, `fly`) takes the refitted one in place of the old."""

import csv
import json
import os
import pathlib
import shutil
from pathlib import Path

import numpy as np
import pytest

from skyloc import mapstore
from skyloc.config import Config
from skyloc.errors import SkylocError
from skyloc.io.source import ManifestSource
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.live.fly import FlyOptions, fly
from skyloc.localiser import Localiser
from skyloc.registration import packing
from skyloc.submap import cell_of

from conftest import trivial_errors, write_line_flight

# 0–378 m: the map's anchor is a line's first frame, at the centre of cell 0 (100 m cells: 3, 6, 5, 6, 2 frames a
# line in cells 0–4; no frame on a cell's edge)
XS = [18.0 * i for i in range(22)]


def cells_config(refine: bool = True) -> Config:
    c = Config()
    c.submap.kind, c.submap.cell_m = "cells", 100.0
    c.search.method = "cnn"
    c.estimator.refine = refine
    return c


def lines(folder: Path, norths: list[float], name: str, first_westward: bool = False) -> Path:
    """One flight of east–west lines at these norths (metres), alternating direction, a second apart."""
    rows = []
    for k, north in enumerate(norths):
        westward = (k % 2 == 1) != first_westward
        path = write_line_flight(folder, XS[::-1] if westward else XS, f"{name}{k}.csv", westward=westward,
                                 north=int(north))
        with open(path, newline="") as f:
            rows += list(csv.DictReader(f))
    path = folder / f"{name}.csv"
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["file", "lat", "lon", "alt", "time"])
        w.writeheader()
        w.writerows({**r, "time": f"{1000 + i}"} for i, r in enumerate(rows))
    return path


def records(map_dir: Path) -> dict[int, mapstore.SubmapRecord]:
    return {r.id: r for r in mapstore.read_manifest(map_dir).submaps}


def test_a_lawnmower_learns_one_sub_map_per_cell_and_revisits_refit_it(tmp_path, describer):
    flight = lines(tmp_path, [-70.0, -30.0, 40.0], "survey")  # 0, 40, 110 m north of the anchor: rows 0, 0, 1
    report = learn(read_manifest(flight), tmp_path / "map", cells_config(), describer, progress=False)
    by_id = records(tmp_path / "map")
    assert sorted(tuple(r.cell) for r in by_id.values()) == sorted((i, j) for i in range(5) for j in (0, 1))
    assert sum(r.n_frames for r in by_id.values()) == 66
    assert len(report.new_submaps) == 10 and report.refits == 3  # row 0: cells 1–3 closed on line 1, refitted
    for r in by_id.values():
        submap = mapstore.load_submap(tmp_path / "map", r)
        assert {cell_of(p, 100.0) for p in submap.track} == {tuple(r.cell)}
        if r.cell[1] == 0:  # both lines' frames in one sub-map
            assert set(np.round(submap.track[:, 1])) == {0.0, 40.0}
        if r.revision:  # registered across the passes, not only along each
            track = submap.track
            _, relations = packing.unpack_pairs(submap.refine)
            assert any(abs(track[i, 1] - track[j, 1]) > 25 for i, j in relations)
            assert np.isfinite(packing.unpack(submap.refine)[1]).mean() > 0.8  # factors of most frames
    assert not list((tmp_path / "map" / "submaps").glob("*.tmp"))
    files = {p.name for p in (tmp_path / "map" / "submaps").iterdir()}
    assert files == {Path(r.file).name for r in by_id.values()}  # the refitted cells' old files are gone


def test_a_second_flight_joins_the_cells_of_the_first(tmp_path, describer):
    first = lines(tmp_path, [0.0], "a")
    second = lines(tmp_path, [40.0], "b", first_westward=True)  # 40 m north: the same five cells
    learn(read_manifest(first), tmp_path / "map", cells_config(), describer, progress=False)
    before = records(tmp_path / "map")
    report = learn(read_manifest(second), tmp_path / "map", cells_config(), describer, progress=False)
    after = records(tmp_path / "map")
    assert report.new_submaps == [] and report.refits == 5
    assert sorted(after) == sorted(before)
    for i, r in after.items():
        assert r.cell == before[i].cell and r.revision == 1 and r.n_frames > before[i].n_frames
        assert r.frames[:before[i].n_frames] == before[i].frames  # the old frames, then the new
    assert mapstore.read_manifest(tmp_path / "map").flights[-1]["submaps"] == sorted(after)
    # a grid of another size does not join these cells: new sub-maps beside them
    other = cells_config()
    other.submap.cell_m = 50.0
    assert learn(read_manifest(second), tmp_path / "map", other, describer, progress=False).refits == 0


def test_cells_localise_a_lawnmower_better_than_the_trivial_answers(tmp_path, describer):
    train = lines(tmp_path, [-70.0, -30.0, 40.0], "train")
    test = read_manifest(write_line_flight(tmp_path, [18.0 * i + 9 for i in range(21)], "test.csv", north=-60))
    learn(read_manifest(train), tmp_path / "map", cells_config(), describer, progress=False)
    from skyloc.evaluate import evaluate

    localiser = Localiser(tmp_path / "map", describer)
    results = evaluate(localiser, test, progress=False)
    truth = np.array([r["truth"] for r in results["frames"]])
    error = np.linalg.norm(np.array([r["estimate"] for r in results["frames"]]) - truth, axis=1)
    trivial = trivial_errors(truth, np.concatenate([s.track for s in localiser.submaps]))
    assert np.median(error) < 0.25 * min(np.median(trivial["centre"]), np.median(trivial["first"]))
    # 10 sub-maps (chance 0.1); measured hit 0.71; the true sub-map is the nearest training frame's
    assert results["submap_hit_m"] > 0.5 and results["submap_accuracy"] > 0.5


# --- atomic replacement ---------------------------------------------------------------------------------------


@pytest.fixture
def one_line_map(tmp_path, describer) -> tuple[Path, Path]:
    """A map of one line in cells, and a second flight over it (each of its cells is a revisit)."""
    learn(read_manifest(lines(tmp_path, [0.0], "a")), tmp_path / "map", cells_config(), describer, progress=False)
    return tmp_path / "map", lines(tmp_path, [40.0], "b", first_westward=True)


def check_whole(map_dir: Path, describer) -> dict[int, mapstore.SubmapRecord]:
    """The map opens, every sub-map passes its hash, and a Localiser opens it; its records."""
    by_id = records(map_dir)
    for r in by_id.values():
        mapstore.load_submap(map_dir, r)
    Localiser(map_dir, describer)
    assert not list(map_dir.rglob(".*.tmp"))
    return by_id


@pytest.mark.parametrize("step", ["npz", "manifest", "unlink"])
def test_a_crash_inside_a_refit_leaves_the_old_sub_map_or_the_new(tmp_path, one_line_map, describer, monkeypatch,
                                                                   step):
    map_dir, second = one_line_map
    pristine = tmp_path / "pristine"
    shutil.copytree(map_dir, pristine)
    before = records(map_dir)
    real_replace, real_unlink, replaces = os.replace, pathlib.Path.unlink, []

    def replace(src, dst):  # the first refit writes its npz (call 1), then the manifest (call 2)
        replaces.append(dst)
        if (step, len(replaces)) in (("npz", 1), ("manifest", 2)):
            raise KeyboardInterrupt
        real_replace(src, dst)

    def unlink(path, missing_ok=False):
        if step == "unlink" and path.suffix == ".npz":
            raise KeyboardInterrupt
        real_unlink(path, missing_ok=missing_ok)

    monkeypatch.setattr(os, "replace", replace)
    monkeypatch.setattr(pathlib.Path, "unlink", unlink)
    with pytest.raises(KeyboardInterrupt):
        learn(read_manifest(second), map_dir, cells_config(), describer, progress=False)
    monkeypatch.undo()
    after = check_whole(map_dir, describer)
    changed = [i for i in after if after[i].sha256 != before[i].sha256]
    if step == "unlink":  # the manifest names the new file; the old one is left over, unnamed
        assert len(changed) == 1 and after[changed[0]].revision == 1
        assert (map_dir / before[changed[0]].file).exists()
    else:
        assert changed == [] and after == before
    learn(read_manifest(second), map_dir, cells_config(), describer, progress=False)  # and learning goes on
    again = check_whole(map_dir, describer)
    assert all(r.revision >= 1 for r in again.values())
    if step != "unlink":  # the flight learnt again from the old map: as if the crash had not happened
        learn(read_manifest(second), pristine, cells_config(), describer, progress=False)
        assert [(r.n_frames, r.frames) for r in again.values()] == [(r.n_frames, r.frames)
                                                                     for r in records(pristine).values()]


# --- a live Localiser takes refitted sub-maps in place of the old ---------------------------------------------


def test_add_submap_replaces_a_refitted_sub_map(one_line_map, describer):
    map_dir, second = one_line_map
    live = Localiser(map_dir, describer)
    old_ids = [s.id for s in live.submaps]
    learn(read_manifest(second), map_dir, cells_config(), describer, progress=False)
    refitted = [r for r in mapstore.read_manifest(map_dir).submaps if r.revision == 1]
    assert len(refitted) == 5 and not any(live.holds(r) for r in refitted)
    for r in refitted:
        live.add_submap(r)
        assert live.holds(r)
    fresh = Localiser(map_dir, describer)
    assert [s.id for s in live.submaps] == [s.id for s in fresh.submaps] == old_ids
    assert [len(s.track) for s in live.submaps] == [len(s.track) for s in fresh.submaps]
    assert len(live.recogniser) == len(fresh.recogniser) == sum(len(s.keyframes) for s in fresh.submaps)
    assert sorted(live.verifier.frames) == sorted(fresh.verifier.frames)
    assert [len(live.verifier.frames[i].track) for i in old_ids] == [len(fresh.verifier.frames[i].track)
                                                                     for i in old_ids]
    for i in old_ids:  # one normalised copy of the features: the verifier's are views of the map's own matches'
        np.testing.assert_array_equal(live.verifier.frames[i].features, fresh.verifier.frames[i].features)
        assert np.shares_memory(live.verifier.frames[i].features, live.own_matches.features)
    assert len(live.own_matches.features) == len(fresh.own_matches.features)
    assert live.calibration == pytest.approx(fresh.calibration)
    np.testing.assert_allclose(np.sort(live.own_matches.best), np.sort(fresh.own_matches.best), atol=1e-6)
    for frame in read_manifest(second).frames[::5]:  # the new frames are found, as by a map opened afresh
        a, b = live.localise_file(frame.path), fresh.localise_file(frame.path)
        assert a.submap == b.submap and np.allclose(a.enu, b.enu)


def test_fly_with_cells_refits_revisited_cells_and_localises_home(tmp_path, describer):
    """Out east, back west 30 m to the north over the same cells (learnt: refits), then GPS is lost on a third
    line between the two: the live Localiser must end as a map opened afresh, and place the frames well."""
    flight = lines(tmp_path, [0.0, 30.0, 15.0], "flight")
    options = FlyOptions(gps_loss=(50, None), status=False)  # the third line's frames from x = 108 m on
    report = fly(ManifestSource(flight), tmp_path / "map", tmp_path / "out", cells_config(), options, describer)
    assert (report.learnt, report.localised) == (50, 16)
    # line 1 closes cells 1-3, line 2 refits them, the loss closes the rest (cells 0 and 4 new, cell 1 refitted)
    assert (report.new_submaps, report.refits) == (5, 4)
    manifest = mapstore.read_manifest(tmp_path / "map")
    assert sum(r.n_frames for r in manifest.submaps) == 50 and len({tuple(r.cell) for r in manifest.submaps}) == 5
    with open(tmp_path / "out" / "positions.csv", newline="") as f:
        back = [r for r in csv.DictReader(f) if r["state"] == "localise"]
    error = np.array([float(r["error_m"]) for r in back])
    assert np.median(error) < 10.0  # the third line lies between the two learnt ones
    fresh = Localiser(tmp_path / "map", describer)
    assert {r.id: r.revision for r in fresh.manifest.submaps} == {r.id: r.revision for r in manifest.submaps}


def test_cells_config_is_checked():
    c = Config()
    c.submap.kind = "hexagons"
    with pytest.raises(SkylocError, match="submap.kind"):
        c.validate()
    c.submap.kind, c.submap.cell_m = "cells", 0.0
    with pytest.raises(SkylocError, match="cell_m"):
        c.validate()


# --- the real survey ------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_seneca_cells_find_the_ground_more_often_than_track_sub_maps(tmp_path):
    """Seneca's lawnmower: track sub-maps of neighbouring lines overlap, cells do not (configs/survey.toml)."""
    from skyloc.configure import load_config
    from skyloc.describe import make_describer
    from skyloc.evaluate import evaluate

    from conftest import DATA, need_data

    need_data(DATA / "seneca" / "train.csv")
    describer = make_describer(Config().descriptor)
    survey = load_config(Path(__file__).resolve().parents[1] / "configs" / "survey.toml")
    results, localisers = {}, {}
    for name, config in (("track", Config()), ("cells", survey)):
        learn(read_manifest(DATA / "seneca" / "train.csv"), tmp_path / name, config, describer, progress=False)
        localisers[name] = Localiser(tmp_path / name, describer)
        results[name] = evaluate(localisers[name], read_manifest(DATA / "seneca" / "test.csv"), progress=False)
    track, cells = results["track"], results["cells"]
    assert all(r.cell is not None for r in localisers["cells"].manifest.submaps)
    assert cells["submap_hit_m"] >= track["submap_hit_m"] + 0.1  # measured 0.67 vs 0.45 (17 vs 25 sub-maps)
    truth = np.array([r["truth"] for r in cells["frames"]])
    error = np.linalg.norm(np.array([r["estimate"] for r in cells["frames"]]) - truth, axis=1)
    trivial = trivial_errors(truth, np.concatenate([s.track for s in localisers["cells"].submaps]))
    # measured mean 25.4 m (track 33.9 m); the track's centre 125 m, the first frame 219 m
    assert error.mean() < 0.4 * trivial["centre"].mean() and error.mean() < 0.25 * trivial["first"].mean()
    assert np.median(error) <= track["error_m"]["median"] + 2.0  # measured 14.8 vs 17.1 m


@pytest.mark.parametrize("method", ["cnn", "histogram", "ranges", "hierarchical"])
def test_every_search_drops_a_removed_sub_map(method):
    from skyloc.search import make_search

    rng = np.random.default_rng(0)
    histograms, features = rng.random((3, 3, 40)).astype(np.float32), rng.normal(size=(3, 3, 16)).astype(np.float32)
    search = make_search(method)
    for i in range(3):
        search.add(i, histograms[i], features[i])
    query = (histograms[1][0], features[1][0])
    assert search.search(*query).submap == 1
    search.remove(1)
    assert search.search(*query).submap in (0, 2) and len(search) == (2 if method == "ranges" else 6)
    search.add(1, histograms[1], features[1])  # the refitted sub-map comes back
    assert search.search(*query).submap == 1


def test_a_version_1_map_opens_and_its_sub_maps_read_as_track(tmp_path, describer):
    map_dir = tmp_path / "m"
    learn(read_manifest(lines(tmp_path, [0.0], "one")), map_dir, Config(), describer, progress=False)
    path = map_dir / mapstore.MANIFEST
    data = json.loads(path.read_text())
    data["version"] = 1
    for s in data["submaps"]:  # what a version 1 map says of a sub-map
        for key in ("cell", "cell_m", "revision"):
            s.pop(key, None)
    path.write_text(json.dumps(data))
    manifest = mapstore.read_manifest(map_dir)
    assert manifest.submaps and all(r.cell is None and r.revision == 0 for r in manifest.submaps)
    assert Localiser(map_dir, describer).localise_file(read_manifest(tmp_path / "one.csv").frames[3].path).refined
    data["version"] = 99
    path.write_text(json.dumps(data))
    with pytest.raises(SkylocError, match="in map format 99; this skyloc .* reads map formats up to 2: upgrade"):
        mapstore.read_manifest(map_dir)
