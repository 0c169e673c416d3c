"""Benchmark runs: one per (flight pair × pipeline × estimator), independent of each other, so they can run in
order, in local processes (`workers`) or on a Ray cluster (`ray_address`) with the same results; each result is
handed back as soon as its run finishes (`done`), so the tables grow as the benchmark goes.

A run learns the training flight into a fresh map in a temporary folder, evaluates the test flight with each of
its searches, draws the trajectory plots, and returns rows and PNG bytes (nothing is written by a worker, so a
Ray worker on another machine only needs skyloc installed and the flights on a path it can read). A method
that fails on a flight gives a row saying why; the other runs go on.
"""

from __future__ import annotations

import multiprocessing
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from skyloc.bench import metrics
from skyloc.bench.methods import PAPERS, group_by_estimator, papers_config
from skyloc.bench.methods import name as method_name
from skyloc.cluster import connected, why
from skyloc.config import Config
from skyloc.describe import Describer, make_describer
from skyloc.evaluate import evaluate, plot
from skyloc.io.sources import read_flight
from skyloc.learner import learn
from skyloc.localiser import Localiser


@dataclass
class FlightPair:
    """A training flight and the test flight localised against what it learnt."""

    name: str
    train: Path
    test: Path
    altitude: str = "gps"


@dataclass
class Task:
    pair: FlightPair
    estimator: str
    searches: list[str | None]  # [None] for whole-map estimators
    config: dict[str, Any]  # the base configuration (estimator.kind and search.method are set per run)
    describer: Describer | None = None  # None: the configured backbone (tests pass a small one)
    plots: bool = True
    pipeline: str = "skyloc"  # or "papers": the papers' settings over the base configuration
    quiet: bool = False

    @property
    def names(self) -> list[str]:
        return [method_name(self.pipeline, self.estimator, s) for s in self.searches]


@dataclass
class TaskResult:
    rows: list[dict[str, Any]]
    plots: dict[str, bytes] = field(default_factory=dict)  # file name under plots/ → PNG


def say(text: str, quiet: bool = False) -> None:
    if not quiet:
        print(f"benchmark: {text}", file=sys.stderr, flush=True)


def run_task(task: Task) -> TaskResult:
    """Learn one estimator on one flight pair and evaluate it with each of its searches."""
    pair, names, quiet = task.pair, task.names, task.quiet
    config = Config.from_dict(task.config)
    if task.pipeline == PAPERS:
        config = papers_config(config)
    config.estimator.kind = task.estimator
    config.search.method = task.searches[0] or config.search.method
    with tempfile.TemporaryDirectory(prefix="skyloc-bench-") as tmp:
        map_dir = Path(tmp) / "map"
        try:
            say(f"{pair.name} {names[0].partition('/')[0]}: learning", quiet)
            train = read_flight(pair.train, altitude=pair.altitude)
            test = read_flight(pair.test, altitude=pair.altitude)
            describer = task.describer or make_describer(config.descriptor)
            t0 = time.perf_counter()
            learnt = learn(train, map_dir, config, describer, progress=False)
            learn_s = time.perf_counter() - t0
        except Exception as exc:  # the run goes on: this estimator's rows say why
            say(f"{pair.name} {names[0].partition('/')[0]}: failed to learn: {why(exc)}", quiet)
            return TaskResult([metrics.failed(pair.name, n, f"learn: {why(exc)}") for n in names])
        result = TaskResult([])
        for search, name in zip(task.searches, names):
            try:
                localiser = Localiser(map_dir, describer, search=search)
                results = evaluate(localiser, test, progress=False)
                row = metrics.row(pair.name, name, results, localiser, learnt, learn_s, task.pipeline)
                if task.plots:
                    e = results["error_m"]
                    png = plot(localiser, results, Path(tmp) / "plot.png",
                               title=f"{pair.name}, {name}: mean {e['mean']:.1f} m, median {e['median']:.1f} m, "
                                     f"n = {results['n']}, breaks {results.get('breaks', 0)}")
                    result.plots[f"{pair.name}/{file_name(name)}.png"] = png.read_bytes()
                say(f"{pair.name} {name}: mean {row['error_m']['mean']:.1f} m, {row['total_ms']:.1f} ms/frame", quiet)
            except Exception as exc:
                row = metrics.failed(pair.name, name, why(exc), task.pipeline)
                say(f"{pair.name} {name}: failed: {why(exc)}", quiet)
            result.rows.append(row)
        return result


def file_name(method: str) -> str:
    """A method name as a file name: papers:svr/histogram → papers-svr-histogram."""
    return method.replace(":", "-").replace("/", "-")


def tasks_for(pairs: list[FlightPair], methods: list[str], config: Config, describer: Describer | None = None,
              plots: bool = True, quiet: bool = False) -> list[Task]:
    groups = group_by_estimator(methods)
    return [Task(p, e, s, config.to_dict(), describer, plots, pipeline, quiet)
            for p in pairs for (pipeline, e), s in groups.items()]


Done = Callable[[Task, TaskResult], None]


def run_tasks(tasks: list[Task], workers: int = 1, ray_address: str | None = None,
              done: Done | None = None) -> list[TaskResult]:
    """Every task's result, in task order, however they ran; `done(task, result)` as each finishes."""
    done = done or (lambda task, result: None)
    if ray_address is not None:
        return _on_ray(tasks, ray_address, done)
    results: dict[int, TaskResult] = {}
    if workers <= 1:
        for i, t in enumerate(tasks):
            results[i] = run_task(t)
            done(t, results[i])
        return [results[i] for i in range(len(tasks))]
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(run_task, t): i for i, t in enumerate(tasks)}
        for f in as_completed(futures):
            i = futures[f]
            results[i] = _collect(f.result, tasks[i])
            done(tasks[i], results[i])
    return [results[i] for i in range(len(tasks))]


def _collect(get, task: Task) -> TaskResult:
    """A task's result, or failed rows when its worker died (the others go on)."""
    try:
        return get()
    except Exception as exc:
        return TaskResult([metrics.failed(task.pair.name, n, f"worker: {why(exc)}", task.pipeline)
                           for n in task.names])


def _on_ray(tasks: list[Task], address: str, done: Done) -> list[TaskResult]:
    with connected(address) as ray:
        remote = ray.remote(run_task)
        refs = {remote.remote(t): i for i, t in enumerate(tasks)}
        results: dict[int, TaskResult] = {}
        waiting = list(refs)
        while waiting:
            ready, waiting = ray.wait(waiting, num_returns=1)
            i = refs[ready[0]]
            results[i] = _collect(lambda r=ready[0]: ray.get(r), tasks[i])
            done(tasks[i], results[i])
        return [results[i] for i in range(len(tasks))]
