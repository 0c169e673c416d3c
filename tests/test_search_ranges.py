import numpy as np
import pytest

from skyloc.config import Config
from skyloc.configure import validate
from skyloc.errors import SkylocError
from skyloc.evaluate import evaluate
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser
from skyloc.search import SEARCHES, make_search
from skyloc.search.ranges import RangeSearch

from conftest import results_arrays, trivial_errors, write_line_flight


def test_query_goes_to_the_box_it_fits():
    s = RangeSearch()
    s.add(7, np.zeros((3, 1)), np.array([[1.0, 0.0, 0.0], [1.0, 0.2, 0.0]]))
    s.add(9, np.zeros((3, 1)), np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.3]]))
    # normalised, the first box spans dim 1 in [0, 0.196], the second dim 2 in [0, 0.287]
    assert s.search(None, np.array([1.0, 0.1, 0.0])).submap == 7
    inside = s.search(None, np.array([1.0, 0.1, 0.0]))
    assert inside.distance == pytest.approx(0.0, abs=1e-4)
    assert s.search(None, np.array([0.1, 1.0, 0.1])).submap == 9
    # outside both: the box nearest in Euclidean distance wins, by the amounts outside each range
    q = np.array([0.6, 0.8, 0.0])
    d = s.distances(q)
    low0, high0 = np.array([0.98, 0.0, 0.0]), np.array([1.0, 0.196, 0.0])
    assert d[0] == pytest.approx(np.linalg.norm(np.maximum(low0 - q, 0) + np.maximum(q - high0, 0)), abs=2e-3)
    with pytest.raises(ValueError):
        RangeSearch().search(None, q)


def test_registry_names_every_search_and_the_config_checks_them():
    assert {"cnn", "histogram", "ranges", "hierarchical"} <= set(SEARCHES)
    assert isinstance(make_search("ranges"), RangeSearch)
    c = Config()
    c.search.method = "nope"
    with pytest.raises(SkylocError, match="ranges"):
        validate(c)


def test_ranges_find_the_sub_map_far_better_than_chance(tmp_path, line_flight, describer):
    train, test = line_flight
    c = Config()
    c.search.method = "ranges"
    c.submap.keyframes = 5
    c.estimator.refine = False  # registration would choose the sub-map itself: this tests the search
    # with the default quarter turns learnt, the boxes take the keyframes at 0° and 180° (measured out / home: 0.67 /
    # 0.64; with all four turns 0.27 / 0.21, every box widened; at 0° alone 0.87 / 0.00)
    learn(read_manifest(train), tmp_path / "map", c, describer, progress=False)
    localiser = Localiser(tmp_path / "map", describer)
    results = evaluate(localiser, read_manifest(test), progress=False)
    first = np.mean([r["true_submap"] == localiser.submaps[0].id for r in results["frames"]])  # trivial answer
    assert results["search"] == "ranges"
    assert results["submap_accuracy"] >= 0.6 > first + 0.4
    truth, estimate = results_arrays(results)
    track = np.concatenate([s.track for s in localiser.submaps])
    trivial = {k: float(np.median(v)) for k, v in trivial_errors(truth, track).items()}
    assert results["error_m"]["median"] < 0.2 * min(trivial.values())
    # the way home over the same line sees every frame turned 180°
    home = write_line_flight(tmp_path, [10.0 * i + 5 for i in range(98, 0, -7)], "home.csv", westward=True)
    results = evaluate(localiser, read_manifest(home), progress=False)
    first = np.mean([r["true_submap"] == localiser.submaps[0].id for r in results["frames"]])
    assert results["submap_accuracy"] >= 0.5 > first + 0.3
