import numpy as np
import pytest
from sklearn.svm import SVR

from skyloc.descriptor import normalise
from skyloc.estimators import NearestEstimator, SvrEstimator


@pytest.fixture
def data():
    rng = np.random.default_rng(1)
    positions = np.c_[np.linspace(0, 100, 30), np.linspace(50, -50, 30), np.full(30, 80.0)]
    basis = rng.normal(size=(3, 40))
    features = np.tanh(positions / 60 @ basis) + 0.01 * rng.normal(size=(30, 40))
    return features.astype(np.float32), positions


def test_numpy_prediction_matches_sklearn(data):
    features, positions = data
    model = SvrEstimator().fit(features, positions)
    x = normalise(features).astype(np.float64)
    for axis in range(3):
        ref = SVR(kernel="rbf", C=100, epsilon=0.1, gamma=model.gamma).fit(x, positions[:, axis] - positions[:, axis].mean())
        np.testing.assert_allclose(model.predict(features)[:, axis], ref.predict(x) + positions[:, axis].mean(), atol=1e-3)


def test_svr_interpolates_between_training_frames(data):
    """Held-out frames lie half-way between training frames: the SVRs must beat copying the nearest one."""
    features, positions = data
    model = SvrEstimator().fit(features[::2], positions[::2])
    error = np.linalg.norm(model.predict(features[1::2]) - positions[1::2], axis=1)
    nearest = NearestEstimator().fit(features[::2], positions[::2])
    copied = np.linalg.norm(nearest.predict(features[1::2]) - positions[1::2], axis=1)
    centre = np.linalg.norm(positions[::2].mean(0) - positions[1::2], axis=1)
    assert error.mean() < 0.75 * copied.mean()  # measured 3.08 m vs 4.88 m (frames ~5 m apart on a 110 m line)
    assert error.mean() < 0.1 * centre.mean()  # the line's centre: 39 m


def test_round_trip_through_arrays(data):
    features, positions = data
    est = SvrEstimator()
    model = est.fit(features, positions)
    again = est.load({k: np.array(v) for k, v in model.to_arrays().items()})
    np.testing.assert_allclose(again.predict(features), model.predict(features), atol=1e-6)
    assert all(v.dtype != object for v in model.to_arrays().values())


def test_one_frame_predicts_its_own_position():
    model = SvrEstimator().fit(np.ones((1, 8)), np.array([[1.0, 2.0, 3.0]]))
    np.testing.assert_allclose(model.predict(np.random.default_rng(0).normal(size=(2, 8))), [[1, 2, 3], [1, 2, 3]])


def test_nearest_returns_the_most_similar_frame(data):
    """A held-out frame gets the position of a training frame beside it, whatever the feature's scale."""
    features, positions = data
    model = NearestEstimator().fit(features[::2], positions[::2])
    predicted = model.predict(features[1:-1:2] * 3.0)
    beside = np.linalg.norm(predicted[:, None] - np.stack([positions[0:-2:2], positions[2::2]], 1), axis=2).min(1)
    np.testing.assert_allclose(beside, 0.0, atol=1e-9)
    assert len({tuple(p) for p in predicted}) > 10  # not one answer for all
