"""Registration: a shifted view is found at its true offset, and a return leg off the track is placed off it."""

import numpy as np
import pytest

from skyloc.config import Config
from skyloc.evaluate import evaluate
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser
from skyloc.registration import factorfit, packing, register

from conftest import ground_texture, write_line_flight


def test_centre_offset_of_a_shifted_view():
    texture = ground_texture(seed=3)
    a = texture[80:208, 300:428]
    b = texture[70:198, 312:440]  # b's window starts 12 px east and 10 px north of a's
    offset = register.centre_offset(register.detect(a), register.detect(b))
    assert offset == pytest.approx(complex(-12, -10), abs=1.0)  # a's centre lies west and south of b's


def test_unrelated_views_do_not_register():
    a, b = ground_texture(seed=3)[80:208, 100:228], ground_texture(seed=4)[80:208, 100:228]
    assert register.centre_offset(register.detect(a), register.detect(b)) is None


@pytest.mark.parametrize("matching", [m for m in register.MATCHING if m != "lighterglue"])  # XFeat's: test_features
def test_every_matching_finds_the_offset_and_refuses_unrelated_views(matching):
    texture, other = ground_texture(seed=3), ground_texture(seed=4)
    registrar = register.Registrar(matching=matching)
    a, b = registrar.detect(texture[80:208, 300:428]), registrar.detect(texture[70:198, 312:440])
    assert register.centre_offset(a, b, registrar) == pytest.approx(complex(-12, -10), abs=1.0)
    assert register.centre_offset(a, registrar.detect(other[80:208, 300:428]), registrar) is None


def test_queries_take_their_own_keypoint_count():
    e = Config().estimator
    e.refine_features, e.refine_query_features = 800, 300
    assert register.make_registrar(e).n_features == 800  # training frames
    assert register.make_registrar(e, query=True).n_features == 300
    e.refine_query_features = 0  # the training frames' count
    assert register.make_registrar(e, query=True).n_features == 800


def test_pixel_to_ground_factor_and_arrays_round_trip():
    texture = ground_texture(seed=3)
    xs = [300, 310, 320, 330, 340]
    keypoints = [register.detect(texture[86:214, x - 64:x + 64]) for x in xs]
    positions = np.array([[x, 0.0, 0.0] for x in xs])  # 1 px = 1 m, image right = east
    offsets = {}
    for j in range(1, len(xs)):
        offsets[j - 1, j], offsets[j, j - 1] = register.pair_offsets(keypoints[j], keypoints[j - 1])
    assert offsets[0, 1] == pytest.approx(10.0, abs=0.5)  # frame 1's centre lies 10 px east in frame 0
    factors = factorfit.factors_from_pairs(positions, offsets)
    np.testing.assert_allclose(factors, 1.0 + 0j, atol=0.05)
    again, factors_again = packing.unpack(packing.pack(keypoints, factors))
    np.testing.assert_array_equal(again[2].descriptors, keypoints[2].descriptors)
    np.testing.assert_allclose(factors_again, factors)


def test_refine_places_a_return_leg_flown_to_the_side(tmp_path, describer):
    """Learnt along y = 0, localised 12 m to the north: without registration the error cannot drop below 12 m."""
    train = read_manifest(write_line_flight(tmp_path, [10.0 * i for i in range(100)], "train.csv"))
    aside = read_manifest(write_line_flight(tmp_path, [10.0 * i + 5 for i in range(2, 97, 6)], "aside.csv", north=12))
    medians = {}
    for refine in (False, True):
        config = Config()
        config.estimator.refine = refine
        learn(train, tmp_path / str(refine), config, describer, progress=False)
        results = evaluate(Localiser(tmp_path / str(refine), describer), aside, progress=False)
        medians[refine] = results["error_m"]["median"]
    assert medians[False] > 10
    assert medians[True] < 3
    assert results["refined_share"] > 0.8


def test_joint_factors_beat_per_frame_ones_under_gps_noise():
    """Registrations tie the frames' rotations together: noisy 10 m baselines then constrain every factor."""
    rng = np.random.default_rng(0)
    true = np.array([[10.0 * i, 0.0, 0.0] for i in range(10)])
    noisy = true + np.c_[rng.normal(0, 1.0, (10, 2)), np.zeros(10)]
    offsets, relations = {}, {}
    for j in range(1, 10):
        for i in range(max(0, j - 2), j):
            d = complex(*(true[j, :2] - true[i, :2]))  # 1 px = 1 m, image up = north
            offsets[i, j], offsets[j, i], relations[j, i] = d, -d, 1.0 + 0j
    alone = factorfit.factors_from_pairs(noisy, offsets)
    joint = factorfit.factors_from_pairs(noisy, offsets, relations)
    assert np.abs(joint - 1).max() < 0.5 * np.abs(alone - 1).max()
    assert np.abs(np.angle(joint, deg=True)).max() < 2.0
