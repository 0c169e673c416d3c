"""Does AR1*'s latent replay memory prevent forgetting? The replay classifier learnt mini-batch by mini-batch on a
learnt map's own features (one mini-batch per sub-map, as `learn` does), with the memory and without it.

    PYTHONPATH=src .venv/bin/python benchmarks/bench_forgetting.py MAP [--memory 1500] [--first 1]

Prints, after the last mini-batch, the accuracy on the training patterns of the first `first` mini-batches'
classes (and, for reference, right after they were learnt) and on every class, with and without replay.
MAP is any map learnt with the default descriptor (e.g. `skyloc learn ../shared/data/seneca/train.csv --map M`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from skyloc import mapstore
from skyloc.estimators import learnt_rows
from skyloc.estimators.replay import ReplayEstimator


def accuracy(estimator: ReplayEstimator, state: dict, batches: list) -> float:
    model = estimator.load(state)
    right = [np.mean(model.classify(f) == c) * len(c) for f, c in batches]
    return float(np.sum(right) / sum(len(c) for _, c in batches))


def run(submaps: list[mapstore.Submap], memory: int, first: int) -> dict[str, float]:
    estimator = ReplayEstimator(snapshots=False, memory=memory)
    state, labelled, learnt = None, [], None
    for i, s in enumerate(submaps):
        rows = learnt_rows(estimator, s.rotations)  # the samples the learner updated with
        features, positions = s.features[rows], s.positions[rows]
        state = estimator.update(state, features, positions)
        # the class of each pattern as the update assigned it: the class whose frames hold its position
        frame = np.argmin(np.linalg.norm(positions[:, None] - state["frame_positions"][None], axis=2), axis=1)
        labelled.append((features, state["frame_class"][frame]))
        if i == first - 1:
            learnt = accuracy(estimator, state, labelled[:first])
    return {"first, just learnt": learnt, "first, after the last": accuracy(estimator, state, labelled[:first]),
            "all, after the last": accuracy(estimator, state, labelled)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("map", type=Path)
    p.add_argument("--memory", type=int, default=1500)
    p.add_argument("--first", type=int, default=1, help="how many first mini-batches to score")
    args = p.parse_args()
    manifest = mapstore.read_manifest(args.map)
    submaps = [mapstore.load_submap(args.map, r) for r in manifest.submaps]
    print(f"{args.map}: {len(submaps)} mini-batches of 2 classes, "
          f"{sum(int(mapstore.fitted(s.rotations).sum()) for s in submaps)} patterns")
    for memory in (args.memory, 0):
        scores = run(submaps, memory, args.first)
        print(f"memory {memory:5d}: " + ", ".join(f"{k} {v:.2f}" for k, v in scores.items()))


if __name__ == "__main__":
    main()
