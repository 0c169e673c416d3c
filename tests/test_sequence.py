"""The sequence filter (Kalman gated at the top speed + sub-map prior) and the outside-the-map flag."""

from types import SimpleNamespace

import numpy as np
import pytest

from skyloc import mapstore
from skyloc.config import Config
from skyloc.evaluate import evaluate
from skyloc.flight import Anchor
from skyloc.io.image import load_image
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Estimate, Localiser
from skyloc.search import outside
from skyloc.search.outside import Calibration, OwnMatches, confidence
from skyloc.search.sequence import FilterConfig, SequenceFilter

from conftest import ground_texture, results_arrays, write_line_flight

ANCHOR = Anchor(46.0, 7.0, 500.0)


class Scripted:
    """A stand-in localiser that answers a given position per call: to test the filter's own logic."""

    def __init__(self, answers, refined=False):
        self.answers = list(answers)
        self.refined = refined
        self.manifest = SimpleNamespace(anchor=ANCHOR)
        self.calibration = Calibration(0.1, 0.5, 10)
        self.submaps = []

    def localise(self, image, weigh=None, *, hint=None, near=None):
        enu = np.array(self.answers.pop(0), float)
        lat, lon, alt = ANCHOR.to_geodetic(enu)
        return Estimate(enu, lat, lon, alt, 0, 0.1, {"total": 1.0}, refined=self.refined, confidence=1.0)


def test_filter_rejects_teleports_and_smooths_noise():
    rng = np.random.default_rng(0)
    truth = np.array([[10.0 * t, 0.0, 0.0] for t in range(40)])
    answers = truth + rng.normal(0, 8.0, truth.shape) * [1, 1, 0]
    answers[[10, 20, 21, 30]] += [[900, 0, 0], [0, -700, 0], [0, -700, 0], [-500, 400, 0]]  # wrong sub-maps
    f = SequenceFilter(Scripted(answers), FilterConfig(max_speed_mps=30.0, sigma_m=8.0))
    f.reset(truth[0], 0.0, velocity=np.array([10.0, 0, 0]))
    out = [f.localise(None, float(t)) for t in range(40)]
    filtered = np.array([o.estimate.enu for o in out])
    assert [t for t, o in enumerate(out) if o.rejected] == [10, 20, 21, 30]
    assert all(out[t].estimate.confidence == 0.5 for t in (10, 20, 21, 30))
    raw_error = np.linalg.norm(answers - truth, axis=1)
    error = np.linalg.norm(filtered - truth, axis=1)
    assert error.max() < 30.0 < raw_error.max()
    assert error.mean() < 0.6 * raw_error.mean()


def test_registered_fixes_are_followed_through_a_turn():
    """GPS is lost at a turn (the filter still believes the way out's velocity): metre-level fixes from
    registration must be followed at once, not smoothed for tens of seconds as a CNN-only fix would be."""
    rng = np.random.default_rng(1)
    times = np.arange(0.0, 20.0, 0.1)  # 10 frames/s, flying home west at 20 m/s
    truth = np.array([[-20.0 * t, 0.0, 80.0] for t in times])
    answers = truth + rng.normal(0, 1.0, truth.shape) * [1, 1, 0]
    errors = {}
    for refined in (False, True):
        f = SequenceFilter(Scripted(answers, refined))
        f.reset(truth[0], 0.0, velocity=np.array([20.0, 0, 0]))  # the way out's velocity
        filtered = np.array([f.localise(None, float(t)).estimate.enu for t in times])
        errors[refined] = np.linalg.norm(filtered - truth, axis=1)
    raw = np.linalg.norm(answers - truth, axis=1)
    assert np.median(errors[True]) < 1.5 * np.median(raw) and errors[True][20:].max() < 5.0
    assert errors[False][20:].max() > 10.0 and errors[False].mean() > 3 * errors[True].mean()  # as CNN-only fixes


def test_filter_restarts_on_vision_when_the_track_was_wrong():
    answers = [[0, 0, 0]] * 3 + [[2000, 0, 0]] * 8  # the start was wrong: vision keeps saying 2 km away
    f = SequenceFilter(Scripted(answers), FilterConfig(reset_after=5))
    out = [f.localise(None, float(t)) for t in range(11)]
    assert [o.rejected for o in out[3:8]] == [True] * 4 + [False]  # the fifth rejection restarts the filter
    assert out[-1].estimate.enu[0] == pytest.approx(2000, abs=5)


@pytest.fixture
def line_map(tmp_path, describer):
    train = write_line_flight(tmp_path, [10.0 * i for i in range(60)], "train.csv")
    c = Config()
    c.search.method = "cnn"
    c.submap.length_m = 60.0
    learn(read_manifest(train), tmp_path / "map", c, describer, progress=False)
    return Localiser(tmp_path / "map", describer)


def test_prior_favours_sub_maps_near_the_predicted_position(line_map):
    f = SequenceFilter(line_map)
    owners = np.array([s.id for s in line_map.submaps for _ in range(3)])
    flat = np.full(len(owners), 0.2)
    assert np.all(f.weigh(owners, flat) == flat)  # no track yet: the search is unchanged
    near = line_map.submaps[3]
    f.reset(near.track[len(near.track) // 2], 0.0)
    weighed = f.weigh(owners, flat)
    assert owners[np.argmin(weighed)] == near.id
    far = owners == line_map.submaps[-1].id
    assert weighed[far].min() > weighed[owners == near.id].max() + 5  # far sub-maps are nearly ruled out


def test_localise_follows_the_search_weighing(tmp_path, describer):
    """The filter steers the search through `weigh`: the sub-map it favours is the one the localiser uses (no
    registration, which would choose the sub-map itself)."""
    c = Config()
    c.search.method = "cnn"
    c.submap.length_m = 60.0
    c.estimator.refine = False
    train = read_manifest(write_line_flight(tmp_path, [10.0 * i for i in range(60)], "train.csv"))
    learn(train, tmp_path / "plain.map", c, describer, progress=False)
    localiser = Localiser(tmp_path / "plain.map", describer)
    image = load_image(train.frames[5].path)
    plain = localiser.localise(image)
    target = localiser.submaps[-1]
    seen = []

    def weigh(owners, distances):
        seen.append(len(owners))
        return np.where(owners == target.id, 0.0, 1.0) + 0.01 * distances

    steered = localiser.localise(image, weigh)
    assert seen and plain.submap != target.id and steered.submap == target.id
    assert np.linalg.norm(plain.enu[:2] - [50.0, 0.0]) < 15.0  # unsteered: near the frame's own place (x = 50)
    assert np.linalg.norm(steered.enu[:2] - [50.0, 0.0]) > 100.0  # steered: in the far sub-map's model


def test_sequence_evaluation_on_a_return_leg(tmp_path, line_map):
    back = write_line_flight(tmp_path, [10.0 * (58 - i) + 5 for i in range(59)], "back.csv", westward=True, north=5)
    frame = evaluate(line_map, read_manifest(back), progress=False)
    filtered = evaluate(line_map, read_manifest(back), progress=False, sequence=True)
    assert filtered["sequence"] and not frame["sequence"]
    assert filtered["error_m"]["mean"] <= frame["error_m"]["mean"] + 0.5
    truth, _ = results_arrays(filtered)
    track = np.concatenate([s.track for s in line_map.submaps])
    nearest = np.median(np.linalg.norm(truth[:, None, :2] - track[None, :, :2], axis=2).min(1))  # 7.1 m: 5 m aside
    assert filtered["error_m"]["median"] < 0.5 * nearest
    assert filtered["submap_accuracy"] >= frame["submap_accuracy"] - 0.05


def test_outside_map_fires_on_another_place_not_on_the_mapped_ground(tmp_path, line_map):
    other = write_line_flight(tmp_path, [10.0 * i for i in range(0, 60, 3)], "other.csv", texture=ground_texture(7))
    mapped = write_line_flight(tmp_path, [10.0 * i + 5 for i in range(0, 59, 3)], "mapped.csv")
    flags = [line_map.localise(load_image(f.path)).outside_map for f in read_manifest(other).frames]
    home = [line_map.localise(load_image(f.path)) for f in read_manifest(mapped).frames]
    away = [line_map.localise(load_image(f.path)) for f in read_manifest(other).frames]
    assert np.mean(flags) == 1.0 and all(e.outside_map for e in away)
    assert line_map._weak_inliers() >= 2 * 15  # this texture's own distant frames register falsely (21)
    assert not any(e.outside_map for e in home)
    assert np.mean([e.confidence for e in home]) > 0.9
    assert np.mean([e.confidence for e in away]) < 0.2  # another place: the match is worse than the map's own


def test_calibration_leaves_each_frame_out_across_sub_maps():
    features = np.eye(6, dtype=np.float32)  # a sub-map of 3 frames at 2 rotations, rotation-major
    features[1] = features[0] + 0.1 * features[1]  # frame 1 looks like frame 0
    features[3] = features[0]  # frame 0 turned looks just like it: its own frame, so it is left out
    own = OwnMatches(6)
    own.add(features, 3)
    assert own.best[0] < 0.01 and own.best[1] < 0.01 and own.best[2] == pytest.approx(1.0)
    assert own.best[3] < 0.01  # frame 0 turned still finds frame 1
    assert own.calibration().worst == pytest.approx(1.0) and own.calibration().n == 6
    own.add(features[2:3] + 0.05 * features[4:5], 1)  # a one-frame sub-map that looks like frame 2
    assert own.best[2] < 0.01 and own.best[-1] < 0.01  # each is the other's best match now
    assert own.nearest(features[2]) < 0.01 and own.nearest(-features[2]) == pytest.approx(1.0)
    cal = own.calibration()
    assert confidence(cal.typical, cal) == 1.0 and confidence(cal.worst + 0.1, cal) == 0.0
    lone = OwnMatches(6)
    lone.add(features[:1], 1)
    assert confidence(0.1, lone.calibration()) == 0.5  # nothing to calibrate on: undecided



def test_own_matches_are_kept_in_the_map_and_computed_only_for_new_sub_maps(tmp_path, describer, monkeypatch):
    """Opening a map restores each sample's best match from MAP/outside.npz instead of comparing every sample with
    every other (O(samples²)); sub-maps it does not cover (appended since, or changed) are computed, and the result
    is the same as computing everything."""
    c = Config()
    c.submap.length_m = 60.0
    learn(read_manifest(write_line_flight(tmp_path, [10.0 * i for i in range(40)], "a.csv")), tmp_path / "map", c,
          describer, progress=False)
    first = Localiser(tmp_path / "map", describer)
    assert (tmp_path / "map" / outside.CACHE).exists()
    learn(read_manifest(write_line_flight(tmp_path, [10.0 * i for i in range(40, 60)], "b.csv")), tmp_path / "map",
          c, describer, progress=False)
    compared = []
    add = OwnMatches.add
    monkeypatch.setattr(OwnMatches, "add", lambda own, f, n, submap=-1: (compared.append(len(f)), add(own, f, n, submap)))
    second = Localiser(tmp_path / "map", describer)  # only the second flight's sub-maps are compared
    new = second.submaps[len(first.submaps):]
    assert new and compared == [len(s.features) for s in new]
    compared.clear()
    assert Localiser(tmp_path / "map", describer).calibration == second.calibration and not compared
    (tmp_path / "map" / outside.CACHE).unlink()
    scratch = Localiser(tmp_path / "map", describer)
    assert len(compared) == len(scratch.submaps)
    np.testing.assert_allclose(scratch.own_matches.best, second.own_matches.best, rtol=1e-6)
    assert scratch.calibration == second.calibration and scratch.calibration.n == sum(len(s.features) for s in new) \
        + sum(len(s.features) for s in first.submaps)
    mapstore.atomic_write(tmp_path / "map" / outside.CACHE, b"not an npz")  # unreadable: computed again
    compared.clear()
    assert Localiser(tmp_path / "map", describer).calibration == scratch.calibration
    assert len(compared) == len(scratch.submaps)


@pytest.mark.slow
def test_seneca_sequence_filter_and_outside_map_on_real_frames(tmp_path):
    """Seneca: the filtered test flight is no worse than frame by frame and beats the track centre; Brighton's
    frames are outside the Seneca map, Seneca's own test frames are not."""
    from conftest import DATA, need_data

    learn(read_manifest(need_data(DATA / "seneca" / "train.csv")), tmp_path / "seneca.map", Config(), progress=False)
    localiser = Localiser(tmp_path / "seneca.map")
    test = read_manifest(DATA / "seneca" / "test.csv")
    frame = evaluate(localiser, test, progress=False)
    filtered = evaluate(localiser, test, progress=False, sequence=True)
    truth = np.array([r["truth"] for r in frame["frames"]])
    centre = np.linalg.norm(truth - truth.mean(0), axis=1).mean()
    assert filtered["error_m"]["mean"] <= frame["error_m"]["mean"] + 1.0
    assert filtered["error_m"]["mean"] < 0.5 * centre
    assert frame["outside_map_share"] == 0.0
    brighton = [localiser.localise_file(f.path) for f in read_manifest(DATA / "brighton" / "train.csv").frames]
    assert np.mean([e.outside_map for e in brighton]) >= 0.9
    assert np.mean([e.confidence for e in brighton]) < 0.2 < np.mean([r["confidence"] for r in frame["frames"]])
