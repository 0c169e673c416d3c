import numpy as np
import pytest

from skyloc import mapstore
from skyloc.config import Config
from skyloc.estimators.replay import ReplayEstimator, balanced_memory, frame_ranks, topological_accuracy
from skyloc.evaluate import evaluate
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser

from conftest import write_line_flight


def mini_batches(n_batches: int = 6, frames: int = 10, dim: int = 64, seed: int = 0):
    """Sub-maps along a line: each frame's feature is what all aerial views share, its class's own direction and
    noise, at 0° and 180° (like backbone features, which are far from orthogonal from place to place)."""
    rng = np.random.default_rng(seed)
    directions = 2.0 * rng.normal(size=(1, dim)) + rng.normal(size=(2 * n_batches, dim))
    for b in range(n_batches):
        track = np.column_stack([np.arange(frames) * 10.0 + 100 * b, np.zeros(frames), np.zeros(frames)])
        cls = 2 * b + np.arange(frames) * 2 // frames
        features = directions[cls] + rng.normal(0, 0.8, (frames, dim))
        yield np.concatenate([features, features + rng.normal(0, 0.3, features.shape)]), np.tile(track, (2, 1))


def test_frames_keep_their_flight_order_across_rotations():
    positions = np.array([[5.0, 0, 0], [1.0, 0, 0], [3.0, 0, 0]] * 2)
    np.testing.assert_array_equal(frame_ranks(positions), [0, 1, 2, 0, 1, 2])


def test_memory_is_balanced_over_classes():
    y = np.array([0] * 50 + [1] * 50 + [2] * 4)
    keep = balanced_memory(np.zeros((len(y), 1)), y, 30, np.random.default_rng(0))
    assert np.bincount(y[keep]).tolist() == [10, 10, 4]


def forgetting(memory: int) -> tuple[float, float]:
    """Accuracy on the first mini-batch's classes, after it and after the last mini-batch."""
    estimator = ReplayEstimator(snapshots=False, memory=memory, epochs=4, lr=1e-3)
    batches = list(mini_batches())
    state, after_first = None, None
    for i, (features, positions) in enumerate(batches):
        state = estimator.update(state, features, positions)
        if i == 0:
            after_first = accuracy_on_first(estimator, state, batches[0])
    return after_first, accuracy_on_first(estimator, state, batches[0])


def accuracy_on_first(estimator, state, batch) -> float:
    features, positions = batch
    return topological_accuracy(state, positions, estimator.load(state).classify(features))


def test_replay_memory_prevents_forgetting_the_first_classes():
    learnt, with_replay = forgetting(memory=1500)
    _, without = forgetting(memory=0)
    assert learnt > 0.9  # both first classes learnt from one mini-batch of SGD at lr 1e-3
    assert with_replay > 0.9
    assert without < 0.2  # without the memory, the later classes' updates overwrite them


def test_state_holds_classes_memory_and_snapshots():
    estimator = ReplayEstimator(memory=25)
    state = None
    for features, positions in mini_batches(3):
        state = estimator.update(state, features, positions)
    assert state["weight"].shape == (6, 64) and state["centres"].shape == (6, 3) and int(state["batches"]) == 3
    np.testing.assert_allclose(state["centres"][:2, 0], [20.0, 70.0])  # mean of frames 0–4 and 5–9
    assert len(state["memory"]) <= 25 and set(np.bincount(state["memory_class"])) == {4}
    assert set(estimator.snapshot(state)) == {"weight", "bias", "centres"}
    assert ReplayEstimator(snapshots=False).snapshot(state) == {}


def config(kind: str) -> Config:
    """The test's 48-d stand-in for the backbone (4 × 4 thumbnails) tells neighbouring places apart far less well
    than a CNN feature, and a step moves its logits 27 times less (|h|² = 48, not 1280): it takes lr 0.1 and
    20 epochs for what the papers' lr 1e-3 and 4 epochs do on real features."""
    c = Config()
    c.estimator.kind, c.search.method = kind, "histogram"
    c.estimator.refine = False  # the estimator alone, not the registration
    c.estimator.lr, c.estimator.replay_epochs = 0.1, 20
    return c


@pytest.mark.parametrize("kind", ["replay", "replay-single"])
def test_learnt_in_flight_continues_on_append_and_localises(tmp_path, describer, kind):
    train = write_line_flight(tmp_path, [10.0 * i for i in range(30)], "train.csv")
    more = write_line_flight(tmp_path, [10.0 * i for i in range(30, 50)], "more.csv")
    test = write_line_flight(tmp_path, [10.0 * i + 5 for i in range(0, 49, 3)], "test.csv")
    learn(read_manifest(train), tmp_path / "map", config(kind), describer, progress=False)
    learn(read_manifest(more), tmp_path / "map", config(kind), describer, progress=False)
    manifest = mapstore.read_manifest(tmp_path / "map")
    last = manifest.submaps[-1].id
    assert manifest.global_model["file"] == f"continual-{last:06d}.npz"  # the state after the last sub-map ...
    assert [p.name for p in (tmp_path / "map").glob("continual-*")] == [manifest.global_model["file"]]  # ... alone
    state = mapstore.load_global_model(tmp_path / "map", manifest)
    assert int(state["batches"]) == len(manifest.submaps) and len(state["centres"]) == 2 * len(manifest.submaps)
    first = mapstore.load_submap(tmp_path / "map", manifest.submaps[0])
    assert (len(first.model["centres"]) == 2) if kind == "replay" else not first.model
    localiser = Localiser(tmp_path / "map", describer)
    results = evaluate(localiser, read_manifest(test), progress=False)
    assert (results["submap_accuracy"] is not None) == (kind == "replay")
    truth = np.array([r["truth"] for r in results["frames"]])
    track = state["frame_positions"]
    centre = np.linalg.norm(truth - track.mean(0), axis=1).mean()
    assert results["error_m"]["mean"] < 0.3 * min(centre, np.linalg.norm(truth - track[0], axis=1).mean())
    given = np.array([r["class"] for r in results["frames"]])
    assert topological_accuracy(state, truth, given) > 0.6
