import json

import numpy as np
import pytest

from skyloc import cli
from skyloc.bench import metrics
from skyloc.bench.benchmark import flight_pairs, run_benchmark
from skyloc.bench.methods import all_methods, parse_methods
from skyloc.config import Config
from skyloc.errors import SkylocError
from skyloc.estimators import ESTIMATORS
from skyloc.search import SEARCHES

from conftest import write_line_flight


TRAIN_X = [10.0 * i for i in range(50)]
TEST_X = [10.0 * i + 5 for i in range(0, 49, 4)]


@pytest.fixture
def pair(tmp_path):
    folder = tmp_path / "line"
    write_line_flight(folder, TRAIN_X, "train.csv")
    write_line_flight(folder, TEST_X, "test.csv")
    return folder


def small_config() -> Config:
    c = Config()
    c.submap.length_m = 95.0
    c.estimator.epochs, c.estimator.replay_epochs = 3, 1  # the networks: their learning is tested in their own files
    c.estimator.refine = False  # the estimators and searches themselves (verification is tested in test_verify)
    return c


def test_method_names_come_from_the_registries():
    methods = all_methods()
    assert set(ESTIMATORS) == {m.split("/")[0] for m in methods}
    assert {f"svr/{s}" for s in SEARCHES} <= set(methods) and "orb" in methods and "orb/cnn" not in methods
    assert parse_methods("svr/ranges,orb,svr/ranges") == ["svr/ranges", "orb"]
    assert parse_methods("svr") == [f"svr/{s}" for s in SEARCHES]
    for bad, why in (("nope", "unknown estimator"), ("svr/nope", "unknown search"), ("orb/cnn", "whole map"),
                     (",", "no method")):
        with pytest.raises(SkylocError, match=why):
            parse_methods(bad)


def test_flight_pairs_from_folders_and_pairs(pair, tmp_path):
    pairs = flight_pairs([pair, pair / "train.csv", pair / "test.csv"])
    assert [p.name for p in pairs] == ["line", "line-2"]
    with pytest.raises(SkylocError, match="needs its test flight"):
        flight_pairs([pair / "train.csv"])
    with pytest.raises(SkylocError, match="no such file"):
        flight_pairs([pair / "train.csv", tmp_path / "missing.csv"])


def test_every_method_in_one_table_and_a_failure_shows_in_its_row(pair, tmp_path, describer, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("vocabulary exploded")

    monkeypatch.setattr("skyloc.estimators.orb.fit_orb", broken)
    out = tmp_path / "out"
    # every search, and an estimator of each scope: per sub-map, whole map, continual with snapshots (a classifier)
    methods = parse_methods("svr,single,nearest,replay/cnn,orb")
    report = run_benchmark(flight_pairs([pair]), methods, out, small_config(), describer=describer)
    rows = {r["method"]: r for r in report.rows}
    assert list(rows) == methods
    assert rows["orb"]["status"] == "failed: learn: RuntimeError: vocabulary exploded"
    ok = {m: r for m, r in rows.items() if m != "orb"}
    assert all(r["status"] == "ok" for r in ok.values())
    svr = rows["svr/cnn"]
    # the papers' finding on a long line, and the trivial answer (the track's centre) is far worse
    assert svr["error_m"]["mean"] < rows["single"]["error_m"]["mean"] / 2
    centre = np.mean(np.abs(np.array(TEST_X) - np.mean(TRAIN_X)))  # the track's centre as the answer: 123 m
    first = np.mean(np.abs(np.array(TEST_X) - TRAIN_X[0]))
    # on this toy line the nearest frame (5 m: test frames lie half-way) beats the SVRs (7.6 m measured); the
    # real-data tests check interpolation (test_real_data.py); here the claim is against the trivial answers
    assert svr["error_m"]["mean"] < 0.15 * min(centre, first) and rows["nearest"]["error_m"]["mean"] < 0.15 * centre
    first_submap = 1 / svr["n_submaps"]  # sub-map accuracy of always answering one sub-map, about
    assert svr["submap_accuracy"] > first_submap + 0.5
    assert svr["total_pct"] == pytest.approx(100 * svr["error_m"]["mean"] / svr["path_length_m"])
    assert svr["axis_pct"][0] == pytest.approx(100 * svr["axis_mae_m"][0] / svr["path_length_m"])
    assert svr["trains_in_flight"] is True and svr["model_bytes"] > 0 and svr["fps"] > 0
    assert rows["single"]["scope"] == "map" and rows["single"]["submap_accuracy"] is None
    assert rows["svr/cnn"]["topological_accuracy"] is None and 0 <= rows["replay/cnn"]["topological_accuracy"] <= 1
    md = report.files["markdown"].read_text()
    assert "failed: learn: RuntimeError: vocabulary exploded" in md and "| svr/hierarchical |" in md
    assert "| hierarchical |" in md  # the search table
    data = json.loads(report.files["json"].read_text())  # strict JSON: no NaN
    assert len(data["rows"]) == len(methods) and "total_pct" in data["formulas"]
    assert len(report.plots) == len(ok) and all(p.stat().st_size > 1000 for p in report.plots)
    assert report.files["figure"].stat().st_size > 1000


def test_local_processes_give_the_same_results(pair, tmp_path, describer):
    methods = ["svr/cnn", "svr/ranges", "orb"]
    runs = [run_benchmark(flight_pairs([pair]), methods, tmp_path / f"w{w}", small_config(), workers=w,
                          describer=describer, plots=False) for w in (1, 2)]
    assert all(r["status"] == "ok" for r in runs[0].rows)
    assert [metrics.without_timings(r) for r in runs[0].rows] == [metrics.without_timings(r) for r in runs[1].rows]


def test_cli_benchmark(pair, tmp_path, capsys):
    code = cli.main(["benchmark", str(pair), "--methods", "bogus", "--out", str(tmp_path / "o")])
    assert code == 2 and "unknown estimator 'bogus'" in capsys.readouterr().err
    assert cli.main(["benchmark", str(pair), "--workers", "0"]) == 2


@pytest.mark.slow
def test_benchmark_every_method_on_the_real_brighton_flight(tmp_path):
    from conftest import DATA

    report = run_benchmark(flight_pairs([DATA / "brighton"]), all_methods(), tmp_path / "out")
    assert [r["status"] for r in report.rows] == ["ok"] * len(all_methods())
    rows = {r["method"]: r for r in report.rows}
    truth_centre_m = 26.6  # mean distance of the 4 test frames to the training track's centre
    assert rows["orb"]["error_m"]["mean"] < truth_centre_m * 0.75 and rows["orb"]["breaks"] < rows["orb"]["n"]
    assert rows["svr/cnn"]["submap_accuracy"] is not None and rows["single"]["submap_accuracy"] is None
    assert "| orb |" in report.files["markdown"].read_text()
