"""The papers' metrics on a test flight with known GPS, as a table, JSON and a trajectory plot.

Definitions (the papers leave them open, these are ours):
- true sub-map of a test frame: the sub-map of the training frame nearest to it by GPS (horizontal distance: a
  return at another height is over the same ground);
  `submap_accuracy` = share of test frames whose searched sub-map is that one.
- error (`error_m`, the headline): horizontal distance in metres between estimate and GPS in the map's ENU frame
  (east, north): what a position fix is judged on, and what registration measures. The height is the
  estimator's or the camera pose's (`skyloc.localiser`), not registered: its error is `vertical_error_m`
  (|Δ up|), and the 3-D Euclidean one `error_3d_m`, each with the same statistics (mean, median, RMSE, p90, max).
- `percent_of_path` = mean 3-D error / length of the training path (sum of the map's flights) × 100: the
  papers' "total %", over x, y and z as theirs.
- `breaks`: test frames the estimator could not place (ORB not relocalised); errors are over the others.
- `submap_hit_m`: share of test frames whose chosen sub-map holds a training frame within `hit_m` (20 m) of the
  truth; unlike `submap_accuracy` it is not fooled by overlapping sub-maps (a survey's neighbouring lines).
- `heading_error_deg`: |estimated − true heading| (median, p90, n) per truth source (the simulator's `yaw_deg`,
  DJI's `GimbalYawDegree` / `FlightYawDegree`), over the frames that have a heading.
- `sigma_coverage`: share of frames whose horizontal error is within 1 and 2 × `sigma_m` (a calibrated 1-σ
  should give about 0.68 / 0.95; `docs/confidence.md`).
- `map_overlap` (per frame): share of the test frame's ground footprint that lies within the footprint of some
  training frame: the truth of "over ground the map holds". Footprints are discs of the frame's ground area
  (height over the map's fitted ground plane × the training camera's field of view and aspect), centred under
  the camera; the test frame's height is its GPS height over the ground of the training frame nearest to it.
  A frame with `map_overlap` < `outside.OVERLAP` is truly outside; `outside_map_truth` gives the precision and
  recall of the `outside_map` flag against it (NaN where undefined). None for maps without camera poses.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from skyloc.errors import MapError, SkylocError
from skyloc.flight import Flight, flight_enu
from skyloc.heading import heading_error, manifest_column, true_headings
from skyloc.hint import Hint
from skyloc.localiser import Localiser
from skyloc.search import outside

HIT_M = 20.0  # a chosen sub-map "hits" when it holds a training frame this close to the truth


def evaluate(localiser: Localiser, test: Flight, progress: bool = True, sequence: bool = False,
             hit_m: float = HIT_M, hints: bool = True) -> dict[str, Any]:
    """Localise every frame of a test flight and compare with its GPS; with `sequence`, through the sequence
    filter (`skyloc.search.sequence`: frames in order, a second apart where they have no time). With `hints`,
    each frame goes with what the aircraft would know (`skyloc.hint.Hint`): the manifest's altitude, and its
    heading and attitude where the manifest has `yaw_deg`, `roll_deg` and `pitch_deg` columns (frame by frame; the
    sequence filter takes none)."""
    if not test.frames:
        raise SkylocError(f"{test.source}: test flight has no frames")
    truth_all = flight_enu(test, localiser.manifest.anchor)
    every = localiser.every_submap()  # (a map opened by area holds only the sub-maps about the aircraft)
    train_positions = np.concatenate([s.positions for s in every])
    train_owner = np.concatenate([[s.id] * len(s.positions) for s in every])
    rows, skipped = [], list(test.skipped)
    headings = true_headings(test)
    attitude = [manifest_column(test, c) for c in ("roll_deg", "pitch_deg")]
    attitude = [np.full(len(test.frames), np.nan) if a is None else a for a in attitude]
    submap_positions = {s.id: s.track for s in every}
    track = None
    if sequence:
        from skyloc.search.sequence import SequenceFilter

        track = SequenceFilter(localiser)
    frames = tqdm(list(zip(test.frames, truth_all)), desc="localise", unit="frame", disable=not progress)
    for i, (frame, truth) in enumerate(frames):
        hint = Hint(frame.alt, float(headings["yaw_deg"][i]) if "yaw_deg" in headings else float("nan"),
                    roll_deg=float(attitude[0][i]), pitch_deg=float(attitude[1][i])) if hints else None
        try:
            estimate = localiser.localise_file(frame.path, hint) if track is None \
                else _filtered(localiser, track, frame, i)
        except MapError:
            raise  # the map is damaged: no later frame would do better
        except SkylocError as exc:
            skipped.append((frame.path.name, str(exc)))
            continue
        nearest = int(np.argmin(np.linalg.norm(train_positions[:, :2] - truth[:2], axis=1)))
        rows.append({"file": frame.path.name, "truth": truth.tolist(), "estimate": estimate.enu.tolist(),
                     "lat": estimate.lat, "lon": estimate.lon, "alt": estimate.alt,
                     "submap": estimate.submap, "true_submap": int(train_owner[nearest]), "refined": estimate.refined,
                     "score": estimate.score, "ms": estimate.ms, "confidence": estimate.confidence,
                     "outside_map": estimate.outside_map,
                     "hit": estimate.submap is not None and bool(
                         np.linalg.norm(submap_positions[estimate.submap][:, :2] - truth[:2], axis=1).min() <= hit_m),
                     "heading_deg": estimate.heading_deg, "inliers": estimate.inliers,
                     "class": getattr(estimate, "klass", None),
                     "sigma_m": float(getattr(estimate, "sigma_m", float("nan"))),
                     "evidence": dict(getattr(estimate, "evidence", {})),
                     "true_heading_deg": {k: float(v[i]) for k, v in headings.items()}})
    if not rows:
        name, why = skipped[-1]  # the last: a frame of the flight that could not be localised
        why = why if name in why else f"{name}: {why}"
        raise SkylocError(f"{test.source}: no test frame could be read (e.g. {why})")
    truth = np.array([r["truth"] for r in rows])
    estimate = np.array([r["estimate"] for r in rows])
    overlap = map_overlap(localiser, truth)
    for r, share in zip(rows, overlap if overlap is not None else [None] * len(rows)):
        r["map_overlap"] = share
    found = np.isfinite(estimate).all(1)  # estimators that can fail to place a frame (ORB) give NaN: a "break"
    truth, estimate = truth[found], estimate[found]
    figures = errors(estimate, truth)
    path_m = sum(f["path_length_m"] for f in localiser.manifest.flights)
    searched = [r["submap"] is not None for r in rows]
    ms = {k: float(np.mean([r["ms"][k] for r in rows]))
          for k in ("load", "describe", "search", "estimate", "refine", "total")}
    return {
        "n": len(rows),
        "skipped": [{"file": f, "reason": why} for f, why in skipped],
        "estimator": localiser.kind,
        "search": localiser.config.search.method if localiser.scope == "submap" else None,
        "submap_accuracy": float(np.mean([r["submap"] == r["true_submap"] for r in rows])) if all(searched) else None,
        "submap_hit_m": float(np.mean([r["hit"] for r in rows])) if all(searched) else None,
        "hit_m": hit_m,
        "heading_error_deg": _heading_errors(rows),
        **figures,
        "axis_mae_m": np.abs(estimate - truth).mean(0).tolist() if found.any() else [float("nan")] * 3,
        "breaks": int((~found).sum()),
        "refined_share": float(np.mean([r["refined"] for r in rows])) if localiser.refine else None,
        "path_length_m": path_m,
        "percent_of_path": float(figures["error_3d_m"]["mean"] / path_m * 100) if path_m > 0 else None,
        "ms_per_frame": ms,
        "n_submaps": len(every),
        "sequence": sequence,
        "hints": hints,
        "outside_map_share": float(np.mean([r["outside_map"] for r in rows])),
        "outside_map_truth": _outside_scores(rows) if overlap is not None else None,
        "sigma_coverage": _coverage(rows),
        "map": str(localiser.map_dir),
        "test_flight": str(test.source),
        "config": localiser.config.to_dict(),
        "frames": rows,
    }


def errors(estimate: np.ndarray, truth: np.ndarray) -> dict[str, dict[str, float]]:
    """`error_m` (horizontal), `vertical_error_m` and `error_3d_m` of placed frames (n, 3 ENU each; NaN when none)."""
    offset = np.asarray(estimate, float) - np.asarray(truth, float)
    if not len(offset):
        offset = np.full((1, 3), np.nan)
    return {key: _stats(value) for key, value in (("error_m", np.linalg.norm(offset[:, :2], axis=1)),
                                                   ("vertical_error_m", np.abs(offset[:, 2])),
                                                   ("error_3d_m", np.linalg.norm(offset, axis=1)))}


def _stats(error: np.ndarray) -> dict[str, float]:
    return {"mean": float(error.mean()), "median": float(np.median(error)), "rmse": float(np.sqrt(np.mean(error ** 2))),
            "p90": float(np.percentile(error, 90)), "max": float(error.max())}


def map_overlap(localiser: Localiser, truth: np.ndarray) -> list[float] | None:
    """Per test position (n, 3 ENU), the share of its footprint within some training frame's footprint (see the
    module docstring); None when the map's sub-maps have no camera poses (no fitted ground or focal length)."""
    footprints = localiser.footprints if localiser.tiles is None else outside.Footprints.of(localiser.every_submap())
    if footprints is None:
        return None
    return [footprints.overlap(t[:2], t[2]) for t in truth]


def _outside_scores(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Precision and recall of `outside_map` against the footprint truth (NaN where a denominator is 0)."""
    truth = np.array([r["map_overlap"] < outside.OVERLAP for r in rows])
    flag = np.array([bool(r["outside_map"]) for r in rows])
    hits = float((truth & flag).sum())
    return {"precision": float(hits / flag.sum()) if flag.any() else float("nan"),
            "recall": float(hits / truth.sum()) if truth.any() else float("nan"),
            "truly_outside": int(truth.sum()), "flagged": int(flag.sum()), "threshold": outside.OVERLAP}


def _coverage(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Share of placed frames whose horizontal error is within 1 σ and 2 σ (`sigma_m`), over frames with a σ."""
    error = np.array([np.linalg.norm(np.subtract(r["estimate"][:2], r["truth"][:2])) for r in rows])
    sigma = np.array([r["sigma_m"] for r in rows])
    ok = np.isfinite(error) & np.isfinite(sigma)
    if not ok.any():
        return {"1": float("nan"), "2": float("nan"), "n": 0}
    return {"1": float(np.mean(error[ok] <= sigma[ok])), "2": float(np.mean(error[ok] <= 2 * sigma[ok])),
            "n": int(ok.sum())}


def _filtered(localiser: Localiser, track, frame, index: int):
    """One frame through the sequence filter, timed like `localise_file`."""
    import time

    t0 = time.perf_counter()
    image = localiser.describer.load(frame.path, localiser.config.estimator.refine_image_px if localiser.refine else 0)
    load_ms = (time.perf_counter() - t0) * 1e3
    estimate = track.localise(image, frame.time if frame.time is not None else float(index)).estimate
    estimate.ms = {**estimate.ms, "load": load_ms, "total": estimate.ms["total"] + load_ms}
    return estimate


def _heading_errors(rows: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per truth source, the median and p90 heading error over the frames with an estimated heading."""
    out = {}
    for source in rows[0]["true_heading_deg"]:
        error = heading_error([r["heading_deg"] for r in rows], [r["true_heading_deg"][source] for r in rows])
        error = error[np.isfinite(error)]
        if len(error):
            out[source] = {"median": float(np.median(error)), "p90": float(np.percentile(error, 90)), "n": len(error)}
    return out


def method_name(results: dict[str, Any]) -> str:
    """How tables name a result: <estimator>/<search> for per-sub-map estimators (the SVRs are "svr-multiple",
    as in the papers), the bare name for whole-map ones, +refine when registering."""
    name = "svr-multiple" if results["estimator"] == "svr" else results["estimator"]
    if results["search"] is not None:
        name += f"/{results['search']}"
    name += "+refine" if results["refined_share"] is not None else ""
    return name + ("+sequence" if results.get("sequence") else "")


def format_table(results: list[tuple[str, dict[str, Any]]]) -> str:
    """One row per evaluated method: the figures a user compares first (errors horizontal, then the median
    vertical error `vert m`)."""
    header = (f"{'method':<26}{'n':>5}{'submap acc':>11}{'mean m':>9}{'median m':>9}{'rmse m':>9}{'p90 m':>8}"
              f"{'x/y/z mae m':>20}{'% path':>8}{'ms/frame':>10}{'hit 20m':>8}{'max m':>8}{'refined':>8}{'head °':>7}"
              f"{'vert m':>8}")
    lines = [header, "-" * len(header)]
    for name, r in results:
        acc = "-" if r["submap_accuracy"] is None else f"{r['submap_accuracy']:.2f}"
        pct = "-" if r["percent_of_path"] is None else f"{r['percent_of_path']:.2f}"
        e, axis = r["error_m"], "/".join(f"{v:.1f}" for v in r["axis_mae_m"])
        lines.append(f"{name:<26}{r['n']:>5}{acc:>11}{e['mean']:>9.1f}{e['median']:>9.1f}{e['rmse']:>9.1f}{e['p90']:>8.1f}"
                     f"{axis:>20}{pct:>8}{r['ms_per_frame']['total']:>10.1f}{_extra(r)}")
    return "\n".join(lines)


def _extra(r: dict[str, Any]) -> str:
    """The table's verification columns: sub-map hit share, max error, refined share, median heading error,
    median vertical error."""
    hit = "-" if r.get("submap_hit_m") is None else f"{r['submap_hit_m']:.2f}"
    refined = "-" if r["refined_share"] is None else f"{r['refined_share']:.2f}"
    heading = next(iter(r.get("heading_error_deg", {}).values()), None)
    heading = "-" if heading is None else f"{heading['median']:.1f}"
    vertical = r.get("vertical_error_m")
    vertical = "-" if vertical is None else f"{vertical['median']:.1f}"
    return f"{hit:>8}{r['error_m']['max']:>8.1f}{refined:>8}{heading:>7}{vertical:>8}"


def plot(localiser: Localiser, results: dict[str, Any], out: Path, title: str = "",
         lost_at: np.ndarray | None = None, tracks: dict[str, np.ndarray] | None = None) -> Path:
    """Training track coloured by sub-map, test truth vs estimate joined by error lines; optionally where GPS was
    lost and further estimated tracks (name → (n, ≥2) ENU, e.g. the live flight's filtered one)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth = np.array([r["truth"] for r in results["frames"]])
    estimate = np.array([r["estimate"] for r in results["frames"]])
    track = np.concatenate([s.track for s in localiser.submaps] + [truth])
    span = np.ptp(track[:, :2], axis=0) + 20.0
    fig, ax = plt.subplots(figsize=(10, float(np.clip(10 * span[1] / span[0], 4, 10)) + 1))
    cmap = plt.get_cmap("tab10")
    for s in localiser.submaps:
        p = s.track
        ax.plot(p[:, 0], p[:, 1], "-o", color=cmap(s.id % 10), ms=3, lw=1.5, alpha=0.8)
        ax.annotate(str(s.id), p[len(p) // 2, :2], fontsize=7, color=cmap(s.id % 10))
    for t, e in zip(truth, estimate):
        ax.plot([t[0], e[0]], [t[1], e[1]], "-", color="0.6", lw=0.6)
    ax.plot(truth[:, 0], truth[:, 1], "k^", ms=5, label="test GPS (truth)")
    ax.plot(estimate[:, 0], estimate[:, 1], "rx", ms=6, label="estimate")
    ax.plot([], [], "-o", color=cmap(0), label="training track (colour = sub-map)")
    for (name, points), colour in zip((tracks or {}).items(), ("tab:blue", "tab:purple", "tab:olive")):
        ax.plot(points[:, 0], points[:, 1], "-", color=colour, lw=1.5, label=name)
    if lost_at is not None:
        ax.plot(lost_at[0], lost_at[1], "*", color="orange", mec="k", ms=18, label="GPS lost", zorder=5)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlim(track[:, 0].min() - 10, track[:, 0].max() + 10)
    ax.set_ylim(track[:, 1].min() - 10, track[:, 1].max() + 10)
    e = results["error_m"]
    ax.set_title(title or f"{method_name(results)}: mean {e['mean']:.1f} m, "
                          f"median {e['median']:.1f} m, n = {results['n']}")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
