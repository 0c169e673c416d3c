"""The papers' figures of one (flight, method) run, as one flat row.

Percentage errors (the papers leave them undefined; ours, also in the README), with L the length of the
training path (metres flown while learning) and the means over the test frames that were placed:
- per axis a ∈ {x, y, z}: 100 · mean |â − a| / L;
- total: 100 · mean ‖p̂ − p‖ / L (Euclidean, 3-D).
Dividing by the path flown, not by each axis's extent, keeps the figure finite for a level flight (z barely
varies) and makes the per-axis figures comparable with each other and with the total.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from skyloc import mapstore
from skyloc.estimators import make_estimator, replay
from skyloc.learner import LearnReport
from skyloc.localiser import Localiser

SPEED_MPS = 10.0  # the flight speed at which "trains within a sub-map's flight time" is judged (issue 6)


def _nbytes(arrays: dict[str, np.ndarray]) -> int:
    return int(sum(np.asarray(a).nbytes for a in arrays.values()))


def model_bytes(localiser: Localiser) -> float:
    """Per sub-map: the mean size of its model's arrays; whole-map estimators: the one model's."""
    if localiser.scope == "submap":
        return float(np.mean([_nbytes(mapstore.load_submap(localiser.map_dir, r).model)
                              for r in localiser.manifest.submaps]))
    return float(_nbytes(mapstore.load_global_model(localiser.map_dir, localiser.manifest)))


def training_in_flight(localiser: Localiser, learnt: LearnReport) -> dict[str, Any]:
    """Training ms per sub-map (or of the whole-map refit) against the time to fly it at SPEED_MPS."""
    records = localiser.manifest.submaps
    if make_estimator(localiser.config.estimator).scope != "map":  # trained at each sub-map close
        train = np.array([r.train_ms for r in records])
        budget = np.array([r.path_length_m / SPEED_MPS * 1e3 for r in records])
        multi = len(records) > 1  # the last sub-map closes at the end of the flight whatever its length
        fits = bool(np.all(train[:-1] <= budget[:-1])) if multi else bool(train[0] <= budget[0])
        return {"train_ms_mean": float(train.mean()), "train_ms_max": float(train.max()),
                "flight_ms_per_submap": float(np.median(budget)), "trains_in_flight": fits}
    budget = learnt.path_length_m / SPEED_MPS * 1e3
    ms = float(learnt.global_train_ms or 0.0)
    return {"train_ms_mean": ms, "train_ms_max": ms, "flight_ms_per_submap": budget, "trains_in_flight": ms <= budget}


def topological_accuracy(localiser: Localiser, results: dict[str, Any]) -> float | None:
    """Classifiers (AR1* replay: estimates with the `class` they chose): share of placed test frames whose class
    is the class of the training frame nearest their GPS; None for other estimators. Judged on the classifier's own
    class, not on the position (registration may have placed x and y)."""
    frames = [f for f in results["frames"] if f.get("class") is not None and np.isfinite(f["estimate"]).all()]
    if not frames or localiser.manifest.global_model is None:
        return None
    state = mapstore.load_global_model(localiser.map_dir, localiser.manifest)
    if "frame_class" not in state:
        return None
    return replay.topological_accuracy(state, np.array([f["truth"] for f in frames]),
                                       np.array([f["class"] for f in frames]))


def row(flight: str, method: str, results: dict[str, Any], localiser: Localiser, learnt: LearnReport,
        learn_s: float, pipeline: str = "skyloc") -> dict[str, Any]:
    """Everything the tables show of one run."""
    path_m = results["path_length_m"]
    axis = results["axis_mae_m"]
    ms = results["ms_per_frame"]
    return {
        "flight": flight, "method": method, "pipeline": pipeline, "status": "ok",
        "refine": localiser.refine, "placement": localiser.config.estimator.placement if localiser.refine else None,
        "estimator": results["estimator"], "search": results["search"], "scope": localiser.scope,
        "n": results["n"], "breaks": results.get("breaks", 0),
        "submap_accuracy": results["submap_accuracy"],
        "topological_accuracy": topological_accuracy(localiser, results),
        "axis_mae_m": axis,
        "axis_pct": [100.0 * a / path_m for a in axis] if path_m > 0 else [None] * 3,
        "total_pct": results["percent_of_path"],
        **{key: {k: results[key][k] for k in ("mean", "median", "p90", "rmse", "max")}  # horizontal; |Δ up|; 3-D
           for key in ("error_m", "vertical_error_m", "error_3d_m")},
        "feature_ms": ms["describe"], "search_ms": ms["search"], "estimate_ms": ms["estimate"],
        "total_ms": ms["total"], "fps": 1e3 / ms["total"] if ms["total"] > 0 else None,
        **training_in_flight(localiser, learnt),
        "model_bytes": model_bytes(localiser),
        "n_submaps": results["n_submaps"], "train_frames": learnt.frames_used, "path_length_m": path_m,
        "learn_s": learn_s,
    }


def failed(flight: str, method: str, why: str, pipeline: str = "skyloc") -> dict[str, Any]:
    """The row of a run that did not finish: the reason, and no figures."""
    return {"flight": flight, "method": method, "pipeline": pipeline, "status": f"failed: {why}"}


TIMINGS = ("feature_ms", "search_ms", "estimate_ms", "total_ms", "fps", "train_ms_mean", "train_ms_max",
           "trains_in_flight", "learn_s")


def without_timings(r: dict[str, Any]) -> dict[str, Any]:
    """A row less what depends on the machine's speed: what must be identical however the runs are spread."""
    return {k: v for k, v in r.items() if k not in TIMINGS}
