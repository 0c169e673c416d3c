"""The benchmark's tables (markdown for people, JSON for programs) and its summary figure."""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any

import numpy as np

from skyloc import strict_json
from skyloc.bench.metrics import SPEED_MPS
from skyloc.mapstore import atomic_write

FORMULAS = {
    "axis_pct": "100 * mean_i |estimate_i[a] - truth_i[a]| / L, a in x (east), y (north), z (up)",
    "total_pct": "100 * mean_i ||estimate_i - truth_i|| / L (3-D Euclidean)",
    "L": "length of the training path flown (m)",
    "submap_accuracy": "share of test frames whose searched sub-map holds the training frame nearest to them by GPS",
    "breaks": "test frames the method could not place (ORB: not relocalised); errors are over the other frames",
    "trains_in_flight": f"every sub-map's training time <= the time to fly it at {SPEED_MPS:g} m/s "
                        "(whole-map methods: the refit at the end <= the whole flight's time)",
    "model_bytes": "per-sub-map methods: mean bytes of one sub-map's model arrays; whole-map: the one model's",
    "pipeline": "papers: the method as published (their search, their estimator, no registration: Config.papers()); "
                "skyloc: ours over the estimator (the base configuration: search + verification + camera model)",
    "topological_accuracy": "classifiers: share of placed test frames whose class (the one the classifier chose) "
                            "is the class whose centre is nearest their GPS",
}


def _f(value: Any, spec: str = ".1f") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "**no**"
    return format(value, spec)


def _table(header: list[str], lines: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return out + ["| " + " | ".join(cells) + " |" for cells in lines]


def search_table(rows: list[dict[str, Any]]) -> list[str]:
    """Sub-map search accuracy and ms per search, per pipeline from its first per-sub-map estimator (they share
    sub-maps)."""
    out: list[str] = []
    for pipeline in dict.fromkeys(r.get("pipeline", "skyloc") for r in rows):
        ok = [r for r in rows if r["status"] == "ok" and r.get("search") and r.get("pipeline", "skyloc") == pipeline]
        if not ok:
            continue
        first = ok[0]["estimator"]
        lines = [[r["search"], _f(r["submap_accuracy"], ".2f"), _f(r["search_ms"], ".2f"), _f(r["total_pct"], ".2f")]
                 for r in ok if r["estimator"] == first]
        out += [f"Sub-map search, {pipeline} pipeline (sub-maps of `{first}`; hierarchical = histogram shortlist → "
                "CNN, against each stage alone):", ""]
        out += _table(["search", "sub-map accuracy", "search ms", f"{first} total %"], lines) + [""]
    return out[:-1]


def accuracy_table(rows: list[dict[str, Any]]) -> list[str]:
    lines = []
    for r in rows:
        if r["status"] != "ok":
            lines.append([r["method"], r.get("pipeline", "skyloc")] + ["-"] * 11 + [r["status"]])
            continue
        e = r["error_m"]
        lines.append([r["method"], r.get("pipeline", "skyloc"), str(r["n"]), str(r["breaks"]), _f(r["submap_accuracy"], ".2f"),
                      _f(r["topological_accuracy"], ".2f"), " / ".join(_f(v) for v in r["axis_mae_m"]),
                      " / ".join(_f(v, ".2f") for v in r["axis_pct"]), _f(r["total_pct"], ".2f"),
                      _f(e["mean"]), _f(e["median"]), _f(e["p90"]), _f(e["rmse"]), "ok"])
    return _table(["method", "pipeline", "n", "breaks", "sub-map acc", "topo acc", "x / y / z m", "x / y / z %", "total %",
                   "mean m", "median m", "p90 m", "RMSE m", "status"], lines)


def cost_table(rows: list[dict[str, Any]]) -> list[str]:
    lines = [[r["method"], _f(r["feature_ms"]), _f(r["search_ms"], ".2f"), _f(r["total_ms"]), _f(r["fps"]),
              f"{_f(r['train_ms_mean'])} ({_f(r['train_ms_max'])})", _f(r["flight_ms_per_submap"], ".0f"),
              _f(r["trains_in_flight"]), _f(r["model_bytes"] / 1e3, ".1f"), r["scope"], str(r["n_submaps"])]
             for r in rows if r["status"] == "ok"]
    return _table(["method", "feature ms", "search ms", "total ms/frame", "fps", "train ms/sub-map mean (max)",
                   f"flight ms/sub-map at {SPEED_MPS:g} m/s", "trains in flight", "model kB", "scope", "sub-maps"],
                  lines)


def markdown(rows: list[dict[str, Any]], flights: list[dict[str, Any]]) -> str:
    out = ["# skyloc benchmark", "",
           "Percentage errors: per axis 100 · mean|â − a| / L, total 100 · mean‖p̂ − p‖ / L, L = training path "
           "length (m). Errors are over the frames placed; `breaks` counts the others. Train ms per sub-map is "
           "from its close to its models on disk; whole-map methods show their refit at the end of `learn`.", "",
           "Pipeline `papers`: the method as published (`papers:` names: their search, their estimator, no "
           "registration); `skyloc`: our pipeline (search + verification + camera model) over the estimator.", ""]
    for flight in flights:
        mine = [r for r in rows if r["flight"] == flight["name"]]
        first = next((r for r in mine if r["status"] == "ok"), None)
        where = "" if first is None else (f": {first['train_frames']} training frames over "
                                          f"{first['path_length_m']:.0f} m, {first['n']} test frames")
        out += [f"## {flight['name']}{where}", "", f"train `{flight['train']}`, test `{flight['test']}`", ""]
        search = search_table(mine)
        out += search + ([""] if search else [])
        out += accuracy_table(mine) + [""] + cost_table(mine) + [""]
    methods = list(dict.fromkeys(r["method"] for r in rows))
    if len(flights) > 1:
        by = {(r["flight"], r["method"]): r for r in rows}
        lines = [[m] + [_f(by[f["name"], m].get("total_pct"), ".2f") if (f["name"], m) in by else "-"
                        for f in flights] for m in methods]
        out += ["## Total % error, every flight", ""] + _table(["method"] + [f["name"] for f in flights], lines)
        out.append("")
    return "\n".join(out)


def summary_figure(rows: list[dict[str, Any]], flights: list[dict[str, Any]], out: Path) -> Path:
    """Per flight: mean error (m) and ms per frame of every method; failed methods are marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(dict.fromkeys(r["method"] for r in rows))
    by = {(r["flight"], r["method"]): r for r in rows}
    fig, axes = plt.subplots(2, len(flights), figsize=(max(6, 0.5 * len(methods)) * len(flights), 8), squeeze=False)
    y = np.arange(len(methods))
    for col, flight in enumerate(flights):
        for ax, metric, label in ((axes[0, col], "mean", "mean error (m)"), (axes[1, col], "total_ms", "ms / frame")):
            values = []
            for m in methods:
                r = by.get((flight["name"], m), {"status": "missing"})
                v = (r["error_m"]["mean"] if metric == "mean" else r["total_ms"]) if r["status"] == "ok" else None
                values.append(v if v is not None and math.isfinite(v) else np.nan)
            ax.barh(y, np.nan_to_num(values), color=["C0" if "/" in m else "C1" for m in methods])
            for i, v in enumerate(values):
                if not math.isfinite(v):
                    ax.text(0, i, " failed / no estimate", va="center", fontsize=7, color="red")
            ax.set_yticks(y, methods, fontsize=7)
            ax.invert_yaxis()
            ax.set_xlabel(label)
            ax.grid(axis="x", alpha=0.3)
        axes[0, col].set_title(flight["name"])
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=110)
    plt.close(fig)
    atomic_write(out, png.getvalue())
    return out


def write(out: Path, rows: list[dict[str, Any]], flights: list[dict[str, Any]], config: dict[str, Any]) -> dict[str, Path]:
    """benchmark.md, benchmark.json and summary.png in `out`."""
    out.mkdir(parents=True, exist_ok=True)
    md, js = out / "benchmark.md", out / "benchmark.json"
    atomic_write(md, markdown(rows, flights).encode())
    data = {"formulas": FORMULAS, "flights": flights, "config": config, "rows": rows}
    atomic_write(js, strict_json.dumps(data).encode())
    return {"markdown": md, "json": js, "figure": summary_figure(rows, flights, out / "summary.png")}
