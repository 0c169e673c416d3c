"""The papers' learnt estimators on real flights: learn each flight's train.csv, evaluate its test.csv, one table.

    PYTHONPATH=src .venv/bin/python benchmarks/bench_learnt.py --out /tmp/learnt [--methods svr,bitnet,...]
        [--flights ../shared/data/brighton,../shared/data/seneca] [--set estimator.net_input_size=224]

Per method and flight: sub-map search accuracy (searching methods), topological accuracy (replay), mean and
median error, % of path, ms per frame; training ms per sub-map (close → model on disk, median and max; for
whole-map methods the one refit at the end of learn, timed again on the learnt map) against the sub-map's
flight time at 10 m/s (its path length / 10 m/s: "in flight" is the share of sub-maps trained within it);
CPU ms of one sub-map's training (`cpu_ms`, not inflated by other processes); model bytes per sub-map (the
model arrays in the sub-map's file; whole-map and continual-single models: the one file). A map and its results already under --out are reused, so a table can be rebuilt without relearning.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from skyloc import mapstore
from skyloc.config import Config
from skyloc.estimators import learnt_rows, make_estimator
from skyloc.estimators.replay import topological_accuracy
from skyloc.evaluate import evaluate
from skyloc.io.sources import read_flight
from skyloc.learner import learn
from skyloc.localiser import Localiser

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
METHODS = "svr,single,nearest,bitnet,bitnet-single,cnn4,cnn4-single,replay,replay-single,posenet,posenet-ewc"
SPEED = 10.0  # m/s


def run(flight: Path, method: str, out: Path, overrides: dict[str, str]) -> dict:
    name = f"{flight.name}-{method}"
    map_dir, result = out / f"{name}.map", out / f"{name}.json"
    if not result.exists():
        config = Config()
        config.estimator.kind = method
        for key, value in overrides.items():
            part, field = key.split(".")
            setattr(getattr(config, part), field, type(getattr(getattr(config, part), field))(value))
        learn(read_flight(flight / "train.csv"), map_dir, config.validate(), progress=False)
        results = evaluate(Localiser(map_dir), read_flight(flight / "test.csv"), progress=False)
        result.write_text(json.dumps(results))
    results = json.loads(result.read_text())
    manifest = mapstore.read_manifest(map_dir)
    config = Config.from_dict(manifest.config)
    estimator = make_estimator(config.estimator)
    submaps = [mapstore.load_submap(map_dir, r) for r in manifest.submaps]
    train_ms = np.array([r.train_ms for r in manifest.submaps])
    flight_ms = np.array([r.path_length_m / SPEED * 1e3 for r in manifest.submaps])
    row = {"flight": flight.name, "method": method, "n": results["n"], "search": results["submap_accuracy"],
           "mean": results["error_m"]["mean"], "median": results["error_m"]["median"],
           "percent": results["percent_of_path"], "ms_frame": results["ms_per_frame"]["total"],
           "submaps": len(submaps), "flight_s_median": float(np.median(flight_ms)) / 1e3}
    if estimator.scope == "map":  # the refit at the end of learn: time it again on the learnt map
        rows = [learnt_rows(estimator, s.rotations) for s in submaps]  # the samples the learner fitted
        inputs = np.concatenate([(s.thumbnails if estimator.inputs == "thumbnails" else s.features)[r]
                                 for s, r in zip(submaps, rows)])
        t0, c0 = time.perf_counter(), time.process_time()
        estimator.fit(inputs, np.concatenate([s.positions[r] for s, r in zip(submaps, rows)]))
        row.update(train_ms_median=(time.perf_counter() - t0) * 1e3, in_flight=None,
                   cpu_ms=(time.process_time() - c0) * 1e3)
        row["train_ms_max"] = row["train_ms_median"]
        row["model_bytes"] = (map_dir / manifest.global_model["file"]).stat().st_size
    else:
        row.update(train_ms_median=float(np.median(train_ms)), train_ms_max=float(train_ms.max()),
                   in_flight=float(np.mean(train_ms <= flight_ms)),
                   cpu_ms=cpu_ms(estimator, map_dir, manifest, submaps))
        per_submap = [sum(v.nbytes for v in s.model.values()) for s in submaps]
        row["model_bytes"] = (float(np.mean(per_submap)) if any(per_submap)
                              else (map_dir / manifest.global_model["file"]).stat().st_size)
    row["topological"] = None
    if method.startswith("replay"):
        state = mapstore.load_global_model(map_dir, manifest)
        frames = results["frames"]
        row["topological"] = topological_accuracy(state, np.array([f["truth"] for f in frames]),
                                                  np.array([f["class"] for f in frames]))
    return row


def cpu_ms(estimator, map_dir: Path, manifest: mapstore.Manifest, submaps: list[mapstore.Submap]) -> float:
    """CPU ms of one more sub-map's training (the median-sized sub-map), which the other processes on a shared
    machine do not inflate as they do wall-clock ms. Networks on pixels train on random frames of its size (their
    cost does not depend on what the pixels show); continual ones update the map's final state. Timed on the
    second of two runs: the first pays torch's one-off start-up (the learner pays it on its first sub-map)."""
    sub = sorted(submaps, key=lambda s: len(s.positions))[len(submaps) // 2]
    rows = learnt_rows(estimator, sub.rotations)
    inputs, positions = sub.features[rows], sub.positions[rows]
    if estimator.inputs == "thumbnails":
        size = Config.from_dict(manifest.config).descriptor.input_size
        inputs = np.random.default_rng(0).integers(0, 256, (len(positions), size, size, 3), dtype=np.uint8)
    state = mapstore.load_global_model(map_dir, manifest) if estimator.scope == "continual" else None
    for _ in range(2):  # the first call pays torch's one-off start-up; time the second
        c0 = time.process_time()
        if estimator.scope == "continual":
            estimator.update(state, inputs, positions)
        else:
            estimator.fit(inputs, positions)
    return (time.process_time() - c0) * 1e3


def fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def table(rows: list[dict]) -> str:
    lines = ["| flight | method | n | search acc | topo acc | mean m | median m | % path | ms/frame | sub-maps | "
             "train ms median / max | CPU ms / sub-map | flight s / sub-map | trained in flight | model bytes |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['flight']} | {r['method']} | {r['n']} | {fmt(r['search'], '.2f')} | "
                     f"{fmt(r['topological'], '.2f')} | {r['mean']:.1f} | {r['median']:.1f} | "
                     f"{fmt(r['percent'], '.2f')} | "
                     f"{r['ms_frame']:.1f} | {r['submaps']} | {r['train_ms_median']:.0f} / {r['train_ms_max']:.0f} | "
                     f"{r['cpu_ms']:.0f} | "
                     f"{r['flight_s_median']:.1f} | {fmt(r['in_flight'], '.0%')} | {r['model_bytes']:,.0f} |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--methods", default=METHODS)
    p.add_argument("--flights", default=f"{DATA / 'brighton'},{DATA / 'seneca'}")
    p.add_argument("--set", action="append", default=[], help="config override PART.FIELD=VALUE")
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    overrides = dict(s.split("=", 1) for s in args.set)
    rows = []
    for flight in args.flights.split(","):
        for method in args.methods.split(","):
            rows.append(run(Path(flight), method, args.out, overrides))
            print(f"{Path(flight).name} {method} done", flush=True)
    text = table(rows)
    (args.out / "learnt.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
