import json

import numpy as np
import pytest

from skyloc import cli
from skyloc.bench import metrics
from skyloc.bench.benchmark import flight_pairs, run_benchmark
from skyloc.bench.methods import PAPERS_SEARCHES, all_methods, parse_methods, split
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
    ours = [m for m in methods if not m.startswith("papers:")]
    theirs = [m.removeprefix("papers:") for m in methods if m.startswith("papers:")]
    assert set(ESTIMATORS) == {m.split("/")[0] for m in ours} == {m.split("/")[0] for m in theirs}
    assert {f"svr/{s}" for s in SEARCHES} <= set(ours) and "orb" in ours and "orb/cnn" not in ours
    assert {f"svr/{s}" for s in PAPERS_SEARCHES} <= set(theirs) and "svr/cnn" not in theirs and "cnn" not in PAPERS_SEARCHES
    assert parse_methods("all") == methods and parse_methods("papers") + parse_methods("skyloc") == methods
    assert parse_methods("svr/ranges,orb,svr/ranges") == ["svr/ranges", "orb"]
    assert parse_methods("svr") == [f"svr/{s}" for s in SEARCHES]
    assert parse_methods("papers:svr") == [f"papers:svr/{s}" for s in PAPERS_SEARCHES]
    assert split("papers:svr/histogram") == ("papers", "svr", "histogram") and split("orb") == ("skyloc", "orb", None)
    for bad, why in (("nope", "unknown estimator"), ("svr/nope", "unknown search"), ("orb/cnn", "whole map"),
                     (",", "no method"), ("papers:svr/cnn", "not the papers'")):
        with pytest.raises(SkylocError, match=why):
            parse_methods(bad)


def test_flight_pairs_from_folders_and_pairs(pair, tmp_path):
    pairs = flight_pairs([pair, pair / "train.csv", pair / "test.csv"])
    assert [p.name for p in pairs] == ["line", "line-2"]
    with pytest.raises(SkylocError, match="needs its test flight"):
        flight_pairs([pair / "train.csv"])
    with pytest.raises(SkylocError, match="no such file"):
        flight_pairs([pair / "train.csv", tmp_path / "missing.csv"])


def test_every_method_in_one_table_and_a_failure_shows_in_its_row(pair, tmp_path, describer, monkeypatch, capsys):
    def broken(*args, **kwargs):
        raise RuntimeError("vocabulary exploded")

    monkeypatch.setattr("skyloc.estimators.orb.fit_orb", broken)
    out = tmp_path / "out"
    # two searches, and an estimator of each scope: per sub-map, whole map, continual with snapshots (a classifier);
    # the papers' pipeline beside ours
    methods = parse_methods("svr/cnn,svr/hierarchical,single,nearest,replay/cnn,orb,papers:svr/histogram,"
                            "papers:replay/histogram,papers:single")
    config = small_config()
    config.estimator.refine = True  # ours registers; the papers' rows must not, whatever the base says
    report = run_benchmark(flight_pairs([pair]), methods, out, config, describer=describer, quiet=True)
    assert not capsys.readouterr().err  # --quiet: no progress
    rows = {r["method"]: r for r in report.rows}
    assert list(rows) == methods
    assert rows["orb"]["status"] == "failed: learn: RuntimeError: vocabulary exploded"
    ok = {m: r for m, r in rows.items() if m != "orb"}
    assert all(r["status"] == "ok" for r in ok.values())
    assert [m for m, r in ok.items() if r["pipeline"] == "papers"] == [m for m in methods if m.startswith("papers:")]
    assert not rows["papers:svr/histogram"]["refine"] and rows["svr/cnn"]["refine"]
    # without registration the papers' estimators place x and y themselves: they differ (the regression and the
    # classifier's class centres), where with it both would take the registered position
    assert abs(rows["papers:svr/histogram"]["error_m"]["mean"] - rows["papers:replay/histogram"]["error_m"]["mean"]) > 5
    svr = rows["papers:svr/histogram"]
    # the papers' finding on a long line, and the trivial answer (the track's centre) is far worse
    assert svr["error_m"]["mean"] < rows["papers:single"]["error_m"]["mean"] / 2
    centre = np.mean(np.abs(np.array(TEST_X) - np.mean(TRAIN_X)))  # the track's centre as the answer: 123 m
    first = np.mean(np.abs(np.array(TEST_X) - TRAIN_X[0]))
    # on this toy line the nearest frame (5 m: test frames lie half-way) beats the SVRs (7.6 m measured); the
    # real-data tests check interpolation (test_real_data.py); here the claim is against the trivial answers
    assert svr["error_m"]["mean"] < 0.15 * min(centre, first) and rows["nearest"]["error_m"]["mean"] < 0.15 * centre
    first_submap = 1 / svr["n_submaps"]  # sub-map accuracy of always answering one sub-map, about
    assert svr["submap_accuracy"] > first_submap + 0.5
    assert svr["total_pct"] == pytest.approx(100 * svr["error_3d_m"]["mean"] / svr["path_length_m"])
    assert svr["axis_pct"][0] == pytest.approx(100 * svr["axis_mae_m"][0] / svr["path_length_m"])
    assert svr["trains_in_flight"] is True and svr["model_bytes"] > 0 and svr["fps"] > 0
    assert rows["papers:single"]["scope"] == "map" and rows["papers:single"]["submap_accuracy"] is None
    # the classifier's own class against the class of the training frame nearest the truth: 10 classes, chance 0.1
    assert rows["svr/cnn"]["topological_accuracy"] is None
    assert rows["papers:replay/histogram"]["topological_accuracy"] > 0.6
    md = report.files["markdown"].read_text()
    assert "failed: learn: RuntimeError: vocabulary exploded" in md and "| svr/hierarchical |" in md
    assert "| hierarchical |" in md and "| papers:svr/histogram | papers |" in md  # the search table; pipelines
    data = json.loads(report.files["json"].read_text(), parse_constant=refuse)  # strict JSON: no NaN
    assert len(data["rows"]) == len(methods) and "total_pct" in data["formulas"]
    assert len(report.plots) == len(ok) and all(p.stat().st_size > 1000 for p in report.plots)
    assert report.files["figure"].stat().st_size > 1000


def refuse(constant: str):
    raise ValueError(f"not JSON: {constant}")


def test_an_interrupted_benchmark_resumes_and_writes_its_tables_as_it_goes(pair, tmp_path, describer, monkeypatch):
    from skyloc.bench import runner

    out, methods = tmp_path / "out", ["nearest", "papers:svr/histogram"]
    real, seen = runner.run_task, []

    def run_then_stop(task):
        if task.estimator == "svr":
            raise KeyboardInterrupt  # the second run is interrupted ...
        result = real(task)
        seen.append(json.loads((out / "benchmark.json").read_text()) if (out / "benchmark.json").exists() else None)
        return result

    monkeypatch.setattr(runner, "run_task", run_then_stop)
    with pytest.raises(KeyboardInterrupt):
        run_benchmark(flight_pairs([pair]), methods, out, small_config(), describer=describer, plots=False, quiet=True)
    data = json.loads((out / "benchmark.json").read_text())  # ... after the first one's table was written
    assert [r["method"] for r in data["rows"]] == ["nearest"] and (out / "runs" / "line" / "nearest.json").exists()
    calls = []
    monkeypatch.setattr(runner, "run_task", lambda task: calls.append(task.names) or real(task))
    again = run_benchmark(flight_pairs([pair]), methods, out, small_config(), describer=describer, plots=False,
                          quiet=True)
    assert calls == [["papers:svr/histogram"]]  # only what was missing
    assert [r["method"] for r in again.rows] == methods and all(r["status"] == "ok" for r in again.rows)
    assert again.rows[0] == data["rows"][0]
    calls.clear()
    other = small_config()
    other.submap.length_m = 60.0  # another configuration: nothing stored matches
    run_benchmark(flight_pairs([pair]), methods, out, other, describer=describer, plots=False, quiet=True)
    assert sorted(map(tuple, calls)) == [("nearest",), ("papers:svr/histogram",)]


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
    from conftest import DATA, need_data

    need_data(DATA / "brighton" / "train.csv")
    methods = ["papers:svr/histogram", "papers:single", "svr/cnn", "orb"]  # every method: docs/papers-vs-ours.md
    report = run_benchmark(flight_pairs([DATA / "brighton"]), methods, tmp_path / "out", quiet=True)
    assert [r["status"] for r in report.rows] == ["ok"] * len(methods)
    rows = {r["method"]: r for r in report.rows}
    truth_centre_m = 26.6  # mean distance of the 4 test frames to the training track's centre
    assert rows["orb"]["error_m"]["mean"] < truth_centre_m * 0.75 and rows["orb"]["breaks"] < rows["orb"]["n"]
    assert rows["papers:svr/histogram"]["error_m"]["mean"] < truth_centre_m
    assert rows["svr/cnn"]["error_m"]["mean"] < 0.5 * rows["papers:svr/histogram"]["error_m"]["mean"]
    assert rows["svr/cnn"]["submap_accuracy"] is not None and rows["papers:single"]["submap_accuracy"] is None
    assert "| orb | skyloc |" in report.files["markdown"].read_text()
