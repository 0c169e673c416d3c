"""A training frame that registered with no neighbour gets a prior pose yawed along the flight direction only where
its neighbours say that direction (a straight run of three frames): a sub-map's frames are consecutive in what was
learnt, and across frames left out or a turn onto the next line its neighbours lie on another line."""

import csv
import math

import numpy as np
import pytest

from skyloc import mapstore
from skyloc.config import Config
from skyloc.describe import make_describer
from skyloc.evaluate import evaluate
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser
from skyloc.registration import camera

from conftest import DATA, need_data, results_arrays, trivial_errors


def test_the_flight_direction_is_known_only_on_a_straight_run():
    """A lawnmower: north along x = 0, a U-turn, south along x = 200. The old rule (centred difference) points
    the lines' last and first frames across the turn; on a straight run they take their line's direction."""
    track = np.array([[0, 0, 0], [0, 30, 0], [0, 60, 0], [200, 60, 0], [200, 30, 0], [200, 0, 0]], float)
    np.testing.assert_allclose(np.degrees(camera.track_azimuth(track, 30.0)), [0, 0, 0, 180, 180, 180], atol=1e-9)
    assert abs(math.degrees(camera.track_azimuth(track)[2])) > 45  # the old rule, across the turn
    # a line's last frame, then a straight return: the runs ending and starting at frame 1 disagree: unknown
    back = np.array([[0, 0, 0], [0, 30, 0], [0, 60, 0], [60, 0, 0], [120, -60, 0]], float)
    azimuth = np.degrees(camera.track_azimuth(back, 30.0))
    assert np.isnan(azimuth[2]) and azimuth[0] == pytest.approx(0.0) and azimuth[3] == pytest.approx(135.0)
    # no straight run anywhere: no direction, so no prior pose
    zigzag = np.array([[0, 0, 0], [30, 30, 0], [60, 0, 0], [90, 30, 0]], float)
    assert np.isnan(camera.track_azimuth(zigzag, 30.0)).all()
    empty = camera.fit_poses(np.c_[zigzag[:, :2], np.full(4, 100.0)], {}, np.full((4, 2), [512, 384]),
                             np.full(4, 0.5), np.zeros(4), 0.0)
    poses, prior = camera.with_priors(empty, 40.0, 0.0, 30.0)
    assert not prior.any() and not np.isfinite(poses.angles).any()


@pytest.mark.slow
def test_seneca_prior_poses_face_the_aircrafts_course_and_its_split_places_better(tmp_path):
    """Seneca's split (learn train.csv, evaluate test.csv): every prior pose is yawed within 45° of the aircraft's
    course (gps.csv's track) where the old rule yawed 12 of its 125 frames 45–180° off; measured with the rule
    median 5.3 m, p90 25.6 m (the old rule: 5.9 / 28.8 m), against the nearest training frame's 8.5 m."""
    need_data(DATA / "seneca" / "train.csv")
    course = {r["file"]: math.radians(float(r["gps_track_deg"]))
              for r in csv.DictReader((DATA / "seneca" / "gps.csv").read_text().splitlines())}
    describer = make_describer(Config().descriptor)
    learn(read_manifest(DATA / "seneca" / "train.csv"), tmp_path / "map", Config(), describer, progress=False)
    manifest = mapstore.read_manifest(tmp_path / "map")
    offsets, old_offsets = [], []
    for record in manifest.submaps:
        submap = mapstore.load_submap(tmp_path / "map", record)
        poses = camera.unpack(submap.refine)
        unfitted = ~np.isfinite(poses.angles).all(axis=1) | (poses.angles[:, :2] == 0).all(axis=1)  # level: a prior
        old = camera.track_azimuth(submap.track)  # the old rule's direction for the same frames
        for k in np.flatnonzero(unfitted):
            truth = course[record.frames[k]]
            old_offsets.append(abs(np.angle(np.exp(1j * (old[k] - truth)))))
            if np.isfinite(poses.angles[k]).all():
                offsets.append(abs(np.angle(np.exp(1j * (poses.angles[k, 2] - truth)))))
    assert len(offsets) >= 10
    assert np.degrees(max(offsets)) < 45.0  # (a prior's yaw is the direction plus the yaw offset fitted earlier)
    assert np.sum(np.degrees(old_offsets) > 45.0) >= 3  # the same frames by the old rule: this can fail

    results = evaluate(Localiser(tmp_path / "map", describer), read_manifest(DATA / "seneca" / "test.csv"),
                       progress=False)
    truth, estimate = results_arrays(results)
    error = np.linalg.norm((estimate - truth)[:, :2], axis=1)
    track = np.concatenate([mapstore.load_submap(tmp_path / "map", r).track for r in manifest.submaps])
    nearest = np.min(np.linalg.norm(truth[:, None, :2] - track[None, :, :2], axis=2), axis=1)
    trivial = trivial_errors(truth[:, :2], track[:, :2])
    assert np.median(error) < 0.8 * np.median(nearest)
    assert np.median(error) < 0.1 * min(np.median(trivial["centre"]), np.median(trivial["first"]))
    assert np.percentile(error, 90) < 27.5  # the old rule: 28.8 m
