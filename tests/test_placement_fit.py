"""The placement's fusion of candidates and the checks of a sub-map's fit (synthetic geometry: fast)."""

import math

import numpy as np
import pytest

from skyloc.registration import camera, factorfit, register
from skyloc.registration.features import Keypoints
from skyloc.search.verify import Candidate, FrameSet, Verifier

HEIGHT, SIZE = 60.0, (512, 384)
FOCAL = 0.7  # image widths (Seneca's camera: 71° across)
K = camera.matrix(FOCAL, SIZE)


def _candidates(seed: int, error_deg: float = 3.0):
    """A query camera level at (5, 0, 60) m; seven training frames on a line 25 m north, each registered to it on
    30–60 matches (0.5 px noise), each stored with its own error: roll, pitch and yaw off by up to `error_deg`.
    Returns the verifier, its candidates as `verify` places them, the truth and the training track."""
    rng = np.random.default_rng(seed)
    truth = np.array([5.0, 0.0, HEIGHT])
    query_R = camera.rotation(0.0, 0.0, 0.0)
    track = np.array([[e, 25.0, HEIGHT] for e in (-45.0, -30.0, -15.0, 0.0, 15.0, 30.0, 45.0)])
    verifier = Verifier(register.Registrar(), placement="camera")
    placed = []
    for k, centre in enumerate(track):
        true_R = camera.rotation(0.0, 0.0, 0.0)
        pixels = np.column_stack([rng.uniform(0, SIZE[0], 400), rng.uniform(0, SIZE[1], 400)])
        ground = camera._cast(truth, query_R, K, pixels, 0.0)
        seen = camera._project(ground, K, true_R, centre)
        inside = (seen >= 0).all(axis=1) & (seen[:, 0] < SIZE[0]) & (seen[:, 1] < SIZE[1])
        pick = np.flatnonzero(inside)[:30 + 5 * k]
        query_xy = (pixels[pick] + rng.normal(0.0, 0.5, (len(pick), 2))).astype(np.float32)
        train_xy = (seen[pick] + rng.normal(0.0, 0.5, (len(pick), 2))).astype(np.float32)
        wrong = np.radians(rng.uniform(-error_deg, error_deg, 3))  # this frame's fitted pose errs on its own
        poses = camera.Poses(wrong[None, :], centre[None, :].copy(), np.array([FOCAL]), 0.0, math.radians(2.0))
        factor = complex(HEIGHT / (FOCAL * SIZE[0]))
        verifier.frames[k] = FrameSet(np.zeros((1, 4), np.float32), [Keypoints(np.zeros((0, 2), np.float32),
                                      np.zeros((0, 32), np.uint8), SIZE)], np.array([factor]), centre[None, :], poses)
        registration = register.Registration(np.eye(2, 3), len(pick), query_xy, train_xy)
        placed.append((Candidate(k, 0, 1.0), register.Placement(truth[:2], 0.0, len(pick)), registration))
    return verifier, placed, truth, track


def test_a_pnp_per_candidate_fused_by_median_averages_the_frames_own_errors():
    """Each training frame's fitted pose errs by a few degrees on its own; one joint PnP keeps one frame's matches
    (its RANSAC), so it inherits that frame's error; the median of a PnP per frame averages them."""
    joint_m, median_m = [], []
    for seed in range(8):
        verifier, placed, truth, track = _candidates(seed)
        verifier.fusion = "joint"
        joint = verifier._pose(SIZE, placed)  # None where the frames' matches disagree past plausibility
        verifier.fusion = "median"
        median = verifier._pose(SIZE, placed)
        if joint is not None:
            joint_m.append(np.linalg.norm(joint.centre[:2] - truth[:2]))
        median_m.append(np.linalg.norm(median.centre[:2] - truth[:2]))
        assert median.inliers <= max(r.inliers for _, _, r in placed)  # one candidate's pose, moved to the median
    nearest = np.linalg.norm(track[:, :2] - truth[:2], axis=1).min()
    centre = np.linalg.norm(track[:, :2].mean(axis=0) - truth[:2])
    assert np.mean(median_m) < 0.6 * np.mean(joint_m)  # measured 1.2 against 4.0 m (joint: 5 of 8 seeds)
    assert max(median_m) < 0.2 * min(nearest, centre, np.linalg.norm(track[0, :2] - truth[:2]))


def test_fitted_factors_that_leave_the_gps_unexplained_are_degenerate():
    """Frames 20 m apart at 0.17 m/px: factors of that scale explain the GPS; factors shrunk 50-fold by a joint fit
    of contradicting registrations do not."""
    positions = np.array([[20.0 * k, 0.0, 60.0] for k in range(4)])
    right = np.full(4, 0.17 + 0j)
    offsets = {}
    for i in range(4):
        for j in range(4):
            if i != j and abs(i - j) <= 2:
                offsets[i, j] = complex((positions[j, 0] - positions[i, 0]) / 0.17, 0.0)
    assert factorfit.explains_gps(positions, offsets, right)
    assert not factorfit.explains_gps(positions, offsets, right / 50)
    assert factorfit.explains_gps(positions, {}, right / 50)  # nothing to judge by


def test_a_pose_tilted_past_the_limit_or_at_another_height_is_not_sane():
    angles = np.radians([[2.0, -3.0, 90.0], [camera.MAX_TILT_DEG + 2.0, 0.0, 90.0], [0.0, 1.0, 90.0],
                         [0.0, 1.0, 90.0], [np.nan, np.nan, np.nan]])
    centres = np.array([[0.0, 0.0, 60.0], [20.0, 0.0, 60.0], [40.0, 0.0, 230.0], [60.0, 0.0, 25.0], [80, 0, 60]])
    poses = camera.Poses(angles, centres, np.full(5, FOCAL), 0.0)
    np.testing.assert_array_equal(camera.sane(poses, 62.0), [True, False, False, False, False])


@pytest.mark.parametrize("fusion", ["joint", "median"])
def test_every_fusion_places_an_error_free_map_exactly(fusion):
    verifier, placed, truth, _ = _candidates(0, error_deg=0.0)
    verifier.fusion = fusion
    assert np.linalg.norm(verifier._pose(SIZE, placed).centre - truth) < 0.5
