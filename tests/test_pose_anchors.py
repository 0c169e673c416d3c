"""A closing sub-map tied to an earlier sub-map's ground (`posefit.Anchor`, `estimator.pose_anchor_frames`).

Synthetic geometry, no images: level cameras 100 m over flat ground, the closing sub-map's three tags all 5 m east
of the truth (a shift its own tilt priors cannot tell from the truth), and an earlier frame with its exact pose
overlapping its last frame. The anchors pull the sub-map's ground toward the earlier frame's, the further the more
they weigh."""

import numpy as np

from skyloc.registration import camera, posefit

SIZE = (640, 480)
FOCAL = 3.0  # image widths: a footprint 33 m wide at 100 m (a narrow lens: tilt and shift look alike)
HEIGHT = 100.0
K = camera.matrix(FOCAL, SIZE)
R = camera.rotation(0.0, 0.0, 0.0)


def _pixels(centre: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Pixels of ground points (k, 3) in a camera at `centre` with attitude R."""
    cam = (points - centre) @ R  # ENU → camera axes (R maps camera → ENU)
    uv = cam @ K.T
    return uv[:, :2] / uv[:, 2:]


def _seen(centre: np.ndarray, points: np.ndarray) -> np.ndarray:
    xy = _pixels(centre, points)
    return (xy[:, 0] > 0) & (xy[:, 0] < SIZE[0]) & (xy[:, 1] > 0) & (xy[:, 1] < SIZE[1])


def _fit(anchor_frames: float, lone: bool = False) -> tuple[camera.Poses, np.ndarray]:
    """The closing sub-map fitted; its true centres (ENU). `lone`: its last frame registered only to the anchor."""
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(-20, 60, 3000), rng.uniform(-15, 15, 3000), np.zeros(3000)])
    truth = np.array([[0.0, 0.0, HEIGHT], [10.0, 0.0, HEIGHT], [20.0, 0.0, HEIGHT]])
    tags = truth + [5.0, 0.0, 0.0]
    pairs = {}
    for i, j in ((1, 0), (2, 1)):
        if lone and 2 in (i, j):
            continue
        both = _seen(truth[i], points) & _seen(truth[j], points)
        pairs[i, j] = (_pixels(truth[i], points[both]), _pixels(truth[j], points[both]))
    earlier = np.array([30.0, 0.0, HEIGHT])  # exact: its own sub-map placed it right
    both = _seen(earlier, points) & _seen(truth[2], points)
    anchor = posefit.Anchor(2, earlier, R, K, 0.0, _pixels(earlier, points[both]), _pixels(truth[2], points[both]),
                            anchor_frames)
    n = len(truth)
    poses = posefit.fit_poses(tags, pairs, np.tile(SIZE, (n, 1)), np.full(n, FOCAL), np.zeros(n), HEIGHT,
                              [anchor], anchor_cap=1e6 if anchor_frames > 0 else 0.0)
    return poses, truth


def _ground_error(poses: camera.Poses, truth: np.ndarray, i: int) -> float:
    """How far the fit places the ground under frame i's image centre from the truth's (m, east/north)."""
    centre = np.array([[(SIZE[0] - 1) / 2, (SIZE[1] - 1) / 2]])
    return float(np.linalg.norm(poses.ground(i, centre, SIZE)[0, :2] - truth[i, :2]))


def test_anchors_pull_the_sub_map_toward_the_earlier_ground_by_their_weight():
    alone, truth = _fit(0.0)
    assert abs(_ground_error(alone, truth, 0) - 5.0) < 0.5  # each sub-map alone: where its tags say
    light, _ = _fit(1.0)  # one frame's worth against this sub-map's three: part of the way (the tilts help it
    assert 0.5 < _ground_error(light, truth, 0) < 4.0  # along, so more than a quarter)
    heavy, _ = _fit(300.0)
    assert _ground_error(heavy, truth, 0) < 0.5
    assert _ground_error(heavy, truth, 2) < 0.5
    assert abs(heavy.ground_z) < 0.5  # the ground held at the earlier sub-map's, not moved to meet wrong rays


def test_a_frame_registered_only_to_the_earlier_sub_map_is_fitted_on_it():
    poses, truth = _fit(300.0, lone=True)
    assert poses.known(2)  # without the anchor it would have no pose (a level prior at its tag, later)
    assert _ground_error(poses, truth, 2) < 1.5
    none, _ = _fit(0.0, lone=True)
    assert not none.known(2)
