import numpy as np
import pytest

from skyloc.config import Config
from skyloc.evaluate import evaluate
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser
from skyloc.search.hierarchical import HierarchicalSearch


def test_fine_stage_decides_only_among_the_coarse_shortlist():
    s = HierarchicalSearch(candidates=2)
    hist = np.eye(4, dtype=np.float32)
    feat = np.eye(3, dtype=np.float32)
    s.add(0, hist[[0]], feat[[0]])
    s.add(1, hist[[1]], feat[[1]])
    s.add(2, hist[[3]], feat[[2]])
    query_hist = np.array([0.6, 0.4, 0.0, 0.0], np.float32)  # colours of sub-maps 0 and 1, not 2
    assert s.shortlist(query_hist) == [0, 1]
    # the CNN feature alone would pick sub-map 2; the shortlist rules it out
    match = s.search(query_hist, np.array([0.1, 0.3, 1.0]))
    assert match.submap == 1
    assert match.distance == pytest.approx(1 - 0.3 / np.linalg.norm([0.1, 0.3, 1.0]), abs=1e-6)
    with pytest.raises(ValueError):
        s.search(None, np.ones(3))


def test_hierarchical_beats_the_trivial_answer_and_reports_timing(tmp_path, line_flight, describer):
    train, test = line_flight
    c = Config()
    c.search.method = "hierarchical"
    c.estimator.refine = False  # registration would choose the sub-map itself: this tests the search
    learn(read_manifest(train), tmp_path / "map", c, describer, progress=False)
    results = {}
    for method in ("histogram", "cnn", "hierarchical"):
        localiser = Localiser(tmp_path / "map", describer, search=method)
        results[method] = evaluate(localiser, read_manifest(test), progress=False)
    first = np.mean([r["true_submap"] == localiser.submaps[0].id for r in results["hierarchical"]["frames"]])
    h = results["hierarchical"]
    assert h["submap_accuracy"] >= 0.6 > first + 0.4
    assert h["submap_accuracy"] >= min(results["histogram"]["submap_accuracy"], results["cnn"]["submap_accuracy"])
    assert h["ms_per_frame"]["search"] > 0
