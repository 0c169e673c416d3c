import numpy as np
import pytest

from skyloc import mapstore
from skyloc.config import Config
from skyloc.estimators.orb import OrbModel, fit_orb, inliers
from skyloc.evaluate import evaluate
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser
from skyloc.registration.register import detect

from conftest import ground_texture, write_line_flight


def orb_config() -> Config:
    c = Config()
    c.estimator.kind = "orb"
    return c


def test_relocalises_on_the_map_and_breaks_off_it(tmp_path, describer):
    train = write_line_flight(tmp_path, [10.0 * i for i in range(40)], "train.csv")
    test = write_line_flight(tmp_path, [10.0 * i + 5 for i in range(0, 39, 3)], "test.csv")
    elsewhere = write_line_flight(tmp_path, [50.0, 150.0, 250.0], "off.csv", texture=ground_texture(seed=9))
    report = learn(read_manifest(train), tmp_path / "map", orb_config(), describer, progress=False)
    assert report.global_train_ms is not None and report.global_train_ms > 0
    manifest = mapstore.read_manifest(tmp_path / "map")
    assert manifest.global_model["kind"] == "orb"
    localiser = Localiser(tmp_path / "map", describer)
    results = evaluate(localiser, read_manifest(test), progress=False)
    truth = np.array([r["truth"] for r in results["frames"]])
    centre = np.linalg.norm(truth - np.concatenate([s.track for s in localiser.submaps]).mean(0), axis=1).mean()
    assert results["breaks"] <= 2
    assert results["error_m"]["mean"] < 8.0 < centre / 10  # the nearest training frame is 5 m away
    assert results["submap_accuracy"] is None
    off = evaluate(localiser, read_manifest(elsewhere), progress=False)
    assert off["breaks"] == 3 and np.isnan(off["error_m"]["mean"])
    e = localiser.localise_file(read_manifest(elsewhere).frames[0].path)
    assert np.isnan(e.enu).all() and np.isnan(e.lat) and e.ms["describe"] > 0


def test_model_round_trips_through_plain_arrays(tmp_path):
    rng = np.random.default_rng(0)
    texture = ground_texture()
    frames = [np.ascontiguousarray(texture[50:250, x:x + 200]) for x in range(0, 1000, 100)]
    keypoints = [detect(f, 500) for f in frames]
    positions = np.c_[np.arange(10) * 100.0, np.zeros(10), np.zeros(10)]
    model = fit_orb(keypoints, positions)
    arrays = model.to_arrays()
    assert all(isinstance(a, np.ndarray) and a.dtype != object for a in arrays.values())
    again = OrbModel.from_arrays(arrays)
    query = detect(np.ascontiguousarray(texture[60:260, 310:510]), 500)  # 10 px from frame 3, 90 from frame 4
    np.testing.assert_array_equal(model.predict([query]), again.predict([query]))
    np.testing.assert_array_equal(again.predict([query])[0], positions[3])
    assert inliers(query, keypoints[3]) > inliers(query, keypoints[7])
    noise = detect(rng.integers(0, 255, (200, 200, 3), dtype=np.uint8), 500)
    assert np.isnan(model.predict([noise])).all()


def test_vocabulary_words_are_bitwise_majorities_of_their_descriptors():
    from skyloc.estimators.orb import learn_vocabulary

    a, b = np.zeros(32, np.uint8), np.full(32, 255, np.uint8)
    near_a = [a.copy() for _ in range(3)]
    near_a[0][0], near_a[1][1] = 1, 1  # one bit set in one descriptor each: the majority keeps them 0
    near_b = [b.copy() for _ in range(3)]
    near_b[0][5] = 0
    vocabulary = learn_vocabulary(np.stack(near_a + near_b), words=2)
    np.testing.assert_array_equal(sorted(map(bytes, vocabulary)), [bytes(a), bytes(b)])


@pytest.mark.slow
def test_orb_relocalises_the_real_seneca_test_flight(tmp_path):
    from conftest import DATA, need_data

    train, test = read_manifest(need_data(DATA / "seneca" / "train.csv")), read_manifest(DATA / "seneca" / "test.csv")
    learn(train, tmp_path / "map", orb_config(), progress=False)
    localiser = Localiser(tmp_path / "map")
    results = evaluate(localiser, test, progress=False)
    truth = np.array([r["truth"] for r in results["frames"]])
    track = np.concatenate([s.track for s in localiser.submaps])
    centre = np.linalg.norm(truth - track.mean(0), axis=1).mean()  # ~125 m
    assert results["breaks"] <= results["n"] // 2
    assert results["error_m"]["mean"] < centre / 4
