import numpy as np
import pytest

from skyloc import mapstore
from skyloc.config import Config
from skyloc.estimators.ewc import EwcEstimator
from skyloc.estimators.posenet import PoseNetEstimator
from skyloc.evaluate import evaluate
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser

from conftest import write_line_flight


def places(n: int, start: float, dim: int = 64, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Features that vary smoothly with the position along a line (a random smooth map), positions in metres."""
    rng = np.random.default_rng(seed)
    basis = rng.normal(size=(8, dim))
    x = start + 10.0 * np.arange(n)
    phases = np.column_stack([np.sin(x / s + k) for k, s in enumerate((40, 55, 70, 90, 120, 150, 200, 260))])
    return phases @ basis + rng.normal(0, 0.05, (n, dim)) + 3.0, np.column_stack([x, 0.3 * x, np.zeros(n)])


def test_posenet_head_beats_the_track_centre_and_round_trips():
    features, positions = places(60, 0.0)
    estimator = PoseNetEstimator(epochs=100)
    model = estimator.fit(features, positions)
    error = np.linalg.norm(model.predict(features) - positions, axis=1).mean()
    assert error < 0.2 * np.linalg.norm(positions - positions.mean(0), axis=1).mean()
    np.testing.assert_allclose(estimator.load(model.to_arrays()).predict(features), model.predict(features))


def test_ewc_remembers_the_first_sub_map_better_than_plain_fine_tuning():
    first, then = places(12, 0.0), places(12, 300.0, seed=0)
    errors = {}
    for weight in (0.0, 1000.0):
        estimator = EwcEstimator(epochs=60, ewc_lambda=weight)
        state = estimator.update(estimator.update(None, *first), *then)
        assert int(state["updates"]) == 2 and any(k.startswith("fisher.") for k in state)
        errors[weight] = np.linalg.norm(estimator.load(state).predict(first[0]) - first[1], axis=1).mean()
    assert errors[1000.0] < 0.7 * errors[0.0]


@pytest.mark.parametrize("kind", ["posenet", "posenet-ewc"])
def test_learnt_from_a_flight_and_localises(tmp_path, describer, kind):
    train = write_line_flight(tmp_path, [10.0 * i for i in range(40)], "train.csv")
    test = write_line_flight(tmp_path, [10.0 * i + 5 for i in range(0, 39, 3)], "test.csv")
    c = Config()
    c.estimator.kind, c.estimator.epochs = kind, 60
    c.estimator.refine = False  # the estimator alone, not the registration
    learn(read_manifest(train), tmp_path / "map", c, describer, progress=False)
    manifest = mapstore.read_manifest(tmp_path / "map")
    assert manifest.global_model is not None
    results = evaluate(Localiser(tmp_path / "map", describer), read_manifest(test), progress=False)
    assert results["submap_accuracy"] is None  # one model, no search
    truth = np.array([r["truth"] for r in results["frames"]])
    centre = np.linalg.norm(truth - truth.mean(0), axis=1).mean()
    # PoseNet sees the whole flight; EWC sees a sub-map at a time and is the papers' weaker baseline
    assert results["error_m"]["mean"] < (0.5 if kind == "posenet" else 0.9) * centre
