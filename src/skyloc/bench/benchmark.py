"""`skyloc benchmark`: flight pairs × methods → runs → benchmark.md, benchmark.json, plots/, summary.png."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from skyloc.bench import report
from skyloc.bench.runner import FlightPair, run_tasks, say, tasks_for
from skyloc.config import Config
from skyloc.describe import Describer
from skyloc.errors import SkylocError
from skyloc.mapstore import atomic_write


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


def run_benchmark(pairs: list[FlightPair], methods: list[str], out: Path, config: Config | None = None,
                  workers: int = 1, ray_address: str | None = None, describer: Describer | None = None,
                  plots: bool = True) -> BenchmarkReport:
    """Learn and evaluate every method on every pair; write the tables, the plots and the summary figure."""
    config = config or Config()
    tasks = tasks_for(pairs, methods, config, describer, plots)
    say(f"{len(pairs)} flight pair(s) × {len(methods)} method(s) in {len(tasks)} run(s)"
        + (f" on Ray at {ray_address}" if ray_address else f", {workers} at a time"))
    results = run_tasks(tasks, workers, ray_address)
    order = {m: i for i, m in enumerate(methods)}
    rows = [r for result in results for r in result.rows]
    rows.sort(key=lambda r: ([p.name for p in pairs].index(r["flight"]), order[r["method"]]))
    written = []
    for result in results:
        for name, png in result.plots.items():
            atomic_write(out / "plots" / name, png)
            written.append(out / "plots" / name)
    flights = [{"name": p.name, "train": str(p.train), "test": str(p.test)} for p in pairs]
    files = report.write(Path(out), rows, flights, config.to_dict())
    return BenchmarkReport(rows, files, written)
