"""`skyloc benchmark`: flight pairs × methods → runs → benchmark.md, benchmark.json, plots/, summary.png, runs/."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from skyloc import strict_json
from skyloc.bench import report
from skyloc.bench.runner import FlightPair, Task, TaskResult, file_name, run_tasks, say, tasks_for
from skyloc.config import Config
from skyloc.describe import Describer
from skyloc.errors import SkylocError
from skyloc.mapstore import atomic_write


RUNS = "runs"  # OUT/runs/FLIGHT/METHOD.json: one finished (flight × method), with the key it was run under


@dataclass
class BenchmarkReport:
    rows: list[dict[str, Any]]
    files: dict[str, Path]  # markdown, json, figure
    plots: list[Path]


def flight_pairs(paths: list[Path], altitude: str = "gps") -> list[FlightPair]:
    """FOLDER (holding train.csv and test.csv) or TRAIN TEST, any mix; each pair named after its folder."""
    pairs, i = [], 0
    while i < len(paths):
        path = Path(paths[i])
        if path.is_dir() and (path / "train.csv").is_file():
            if not (path / "test.csv").is_file():
                raise SkylocError(f"{path}: has train.csv but no test.csv")
            pairs.append((path.resolve().name, path / "train.csv", path / "test.csv"))
            i += 1
            continue
        if i + 1 >= len(paths):
            raise SkylocError(f"{path}: a training flight needs its test flight after it "
                              "(or give a folder holding train.csv and test.csv)")
        for p in (path, Path(paths[i + 1])):
            if not p.exists():
                raise SkylocError(f"{p}: no such file or folder")
        name = path.resolve().parent.name if path.is_file() else path.resolve().name
        pairs.append((name, path, Path(paths[i + 1])))
        i += 2
    out, seen = [], {}
    for name, train, test in pairs:  # flight names are table headings and plot folders: make them unique
        seen[name] = seen.get(name, 0) + 1
        out.append(FlightPair(name if seen[name] == 1 else f"{name}-{seen[name]}", train, test, altitude))
    return out


def _key(task: Task, search: str | None) -> str:
    """What one (flight × method) result depends on: the flights, the base configuration, the pipeline, the
    estimator and search, the backbone. A stored result whose key differs is run again."""
    describer = task.describer.backbone.name if task.describer is not None else None
    what = {"train": str(Path(task.pair.train).resolve()), "test": str(Path(task.pair.test).resolve()),
            "altitude": task.pair.altitude, "config": task.config, "pipeline": task.pipeline,
            "estimator": task.estimator, "search": search, "describer": describer, "plots": task.plots}
    return hashlib.sha256(strict_json.dumps(what, indent=None).encode()).hexdigest()


def _stored(out: Path, task: Task) -> dict[str | None, dict[str, Any]]:
    """search → stored row of this task's methods already done with the same key (finished runs, resumed)."""
    found = {}
    for search, method in zip(task.searches, task.names):
        path = out / RUNS / task.pair.name / f"{file_name(method)}.json"
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if data.get("key") == _key(task, search) and data.get("row", {}).get("status") == "ok":
            found[search] = data["row"]
    return found


def run_benchmark(pairs: list[FlightPair], methods: list[str], out: Path, config: Config | None = None,
                  workers: int = 1, ray_address: str | None = None, describer: Describer | None = None,
                  plots: bool = True, quiet: bool = False) -> BenchmarkReport:
    """Learn and evaluate every method on every pair; write the tables, the plots and the summary figure, again as
    each (flight × estimator) run finishes. A (flight × method) whose result is in OUT/runs/ with the same
    flights and configuration is not run again: an interrupted benchmark resumes where it stopped."""
    config, out = config or Config(), Path(out)
    flights = [{"name": p.name, "train": str(p.train), "test": str(p.test)} for p in pairs]
    order = {m: i for i, m in enumerate(methods)}
    names = [p.name for p in pairs]
    rows: dict[tuple[str, str], dict[str, Any]] = {}
    todo = []
    for task in tasks_for(pairs, methods, config, describer, plots, quiet):
        stored = _stored(out, task)
        for search, method in zip(task.searches, task.names):
            if search in stored:
                rows[task.pair.name, method] = stored[search]
        missing = [s for s in task.searches if s not in stored]
        if missing:
            todo.append(dataclasses.replace(task, searches=missing))
    say(f"{len(pairs)} flight pair(s) × {len(methods)} method(s): {len(rows)} result(s) on disk, {len(todo)} run(s) "
        "to go" + (f" on Ray at {ray_address}" if ray_address else f", {workers} at a time"), quiet)
    files: dict[str, Path] = {}

    def write_tables() -> None:
        table = sorted(rows.values(), key=lambda r: (names.index(r["flight"]), order[r["method"]]))
        files.update(report.write(out, table, flights, config.to_dict()))

    def done(task: Task, result: TaskResult) -> None:
        for png_name, png in result.plots.items():
            atomic_write(out / "plots" / png_name, png)
        for search, row in zip(task.searches, result.rows):
            rows[task.pair.name, row["method"]] = row
            if row["status"] == "ok":
                atomic_write(out / RUNS / task.pair.name / f"{file_name(row['method'])}.json",
                             strict_json.dumps({"key": _key(task, search), "row": row}).encode())
        write_tables()

    run_tasks(todo, workers, ray_address, done)
    write_tables()
    table = sorted(rows.values(), key=lambda r: (names.index(r["flight"]), order[r["method"]]))
    written = sorted(p for p in (out / "plots").rglob("*.png")) if (out / "plots").is_dir() else []
    wanted = {f"{p.name}/{file_name(m)}.png" for p in pairs for m in methods}
    written = [p for p in written if p.relative_to(out / "plots").as_posix() in wanted]
    return BenchmarkReport(table, files, written)
