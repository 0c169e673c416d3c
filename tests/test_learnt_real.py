"""The papers' learnt estimators end to end on the real flights (slow: the real backbone, the real frames)."""

import numpy as np
import pytest

from skyloc import mapstore
from skyloc.config import Config
from skyloc.estimators.replay import topological_accuracy
from skyloc.evaluate import evaluate
from skyloc.io.sources import read_flight
from skyloc.learner import learn
from skyloc.localiser import Localiser

from conftest import DATA, need_data


def learn_and_evaluate(tmp_path, flight: str, kind: str) -> tuple[dict, float]:
    """Results on test.csv, and the trivial answer's mean error: every test frame at the training track's centre."""
    config = Config()
    config.estimator.kind, config.estimator.refine = kind, False  # the estimator alone, not the registration
    learn(read_flight(need_data(DATA / flight / "train.csv")), tmp_path / kind, config, progress=False)
    localiser = Localiser(tmp_path / kind)
    results = evaluate(localiser, read_flight(DATA / flight / "test.csv"), progress=False)
    track = np.concatenate([s.track for s in localiser.submaps])
    truth = np.array([r["truth"] for r in results["frames"]])
    return results, float(np.linalg.norm(truth - track.mean(0), axis=1).mean())


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["replay-single", "posenet"])
def test_seneca_feature_estimators_beat_the_track_centre(tmp_path, kind):
    results, centre = learn_and_evaluate(tmp_path, "seneca", kind)  # measured: 50 and 44 m against 125 m
    assert results["n"] == 42 and results["error_m"]["mean"] < 0.6 * centre
    if kind == "replay-single":
        manifest = mapstore.read_manifest(tmp_path / kind)
        state = mapstore.load_global_model(tmp_path / kind, manifest)
        assert len(state["centres"]) == 2 * len(manifest.submaps)
        frames = results["frames"]
        accuracy = topological_accuracy(state, np.array([f["truth"] for f in frames]),
                                        np.array([f["class"] for f in frames]))
        assert accuracy > 0.1  # 50 classes of 2–3 frames, chance 0.02; measured: docs/papers-vs-ours.md


@pytest.mark.slow
def test_brighton_bitnet_beats_the_track_centre(tmp_path):
    results, centre = learn_and_evaluate(tmp_path, "brighton", "bitnet")  # measured: 19.6 m against 26.6 m
    assert results["n"] == 4 and results["error_m"]["mean"] < 0.85 * centre
