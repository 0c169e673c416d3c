"""The sequence filter (Kalman gated at the top speed + sub-map prior) and the outside-the-map flag."""

from types import SimpleNamespace

import numpy as np
import pytest

from skyloc.config import Config
from skyloc.evaluate import evaluate
from skyloc.flight import Anchor
from skyloc.io.image import load_image
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Estimate, Localiser
from skyloc.search.outside import Calibration, calibrate, confidence, own_scores
from skyloc.search.sequence import FilterConfig, SequenceFilter

from conftest import ground_texture, write_line_flight

ANCHOR = Anchor(46.0, 7.0, 500.0)


class Scripted:
    """A stand-in localiser that answers a given position per call: to test the filter's own logic."""

    def __init__(self, answers):
        self.answers = list(answers)
        self.manifest = SimpleNamespace(anchor=ANCHOR)
        self.calibration = Calibration(0.1, 0.5, 10)
        self.submaps = []

    def localise(self, image, weigh=None):
        enu = np.array(self.answers.pop(0), float)
        lat, lon, alt = ANCHOR.to_geodetic(enu)
        return Estimate(enu, lat, lon, alt, 0, 0.1, {"total": 1.0}, confidence=1.0)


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


def test_sequence_evaluation_on_a_return_leg(tmp_path, line_map):
    back = write_line_flight(tmp_path, [10.0 * (58 - i) + 5 for i in range(59)], "back.csv", westward=True, north=5)
    frame = evaluate(line_map, read_manifest(back), progress=False)
    filtered = evaluate(line_map, read_manifest(back), progress=False, sequence=True)
    assert filtered["sequence"] and not frame["sequence"]
    assert filtered["error_m"]["mean"] <= frame["error_m"]["mean"] + 0.5
    assert filtered["error_m"]["median"] < 10.0
    assert filtered["submap_accuracy"] >= frame["submap_accuracy"] - 0.05


def test_outside_map_fires_on_another_place_not_on_the_mapped_ground(tmp_path, line_map):
    other = write_line_flight(tmp_path, [10.0 * i for i in range(0, 60, 3)], "other.csv", texture=ground_texture(7))
    mapped = write_line_flight(tmp_path, [10.0 * i + 5 for i in range(0, 59, 3)], "mapped.csv")
    flags = [line_map.localise(load_image(f.path)).outside_map for f in read_manifest(other).frames]
    home = [line_map.localise(load_image(f.path)) for f in read_manifest(mapped).frames]
    assert np.mean(flags) == 1.0
    assert not any(e.outside_map for e in home)
    assert np.mean([e.confidence for e in home]) > 0.9


def test_calibration_leaves_each_frame_out():
    features = np.eye(6, dtype=np.float32)  # 3 frames at 2 rotations, rotation-major
    features[1] = features[0] + 0.1 * features[1]  # frame 1 looks like frame 0
    features[3] = features[0]  # frame 0 turned looks just like it: its own frame, so it is left out
    scores = own_scores(features, 3)
    assert len(scores) == 6 and scores[0] < 0.01 and scores[1] < 0.01 and scores[2] == pytest.approx(1.0)
    assert scores[3] < 0.01  # frame 0 turned still finds frame 1
    cal = calibrate([scores, own_scores(features[:1], 1)])  # a one-frame sub-map has no other frame
    assert cal.worst == pytest.approx(1.0) and cal.n == 6
    assert confidence(cal.typical, cal) == 1.0 and confidence(cal.worst + 0.1, cal) == 0.0
    assert confidence(0.1, calibrate([])) == 0.5  # nothing to calibrate on: undecided
