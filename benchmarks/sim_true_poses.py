#!/usr/bin/env python
"""How much of a simulated return's error is the learnt camera fit's? A sim map's fitted training poses against
the simulator's true ones, and the return evaluated on the map as learnt and with the true poses put in.

    benchmarks/sim_true_poses.py MAP SIM_DIR [--what all|angles|height] [--keep DIR]

MAP: a map learnt from SIM_DIR/out.csv (`bench_robustness.py --out W` keeps them: W/maps/callas-base-default and
W/sim/callas/base). Prints the fitted poses' mean and RMS attitude and height errors, then, per map, the return's
(SIM_DIR/back.csv) median / p90 error and its mean error vector in east/north and in the aircraft's axes (right,
forward). `--what`: put in the true attitudes and heights (`all`, with the true focal length), or one of them.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import shutil
import tempfile
from pathlib import Path

import numpy as np

from skyloc.evaluate import evaluate
from skyloc.flight import Anchor
from skyloc.io.sources import read_manifest
from skyloc.localiser import Localiser


def truth(sim: Path) -> dict[str, dict]:
    with (sim / "flight.csv").open(newline="") as f:
        return {Path(r["file"]).name: r for r in csv.DictReader(f)}


def true_poses(map_dir: Path, rows: dict[str, dict], out: Path, what: str) -> None:
    """Copy a map with its training frames' poses replaced by the true ones (the manifest's hashes updated)."""
    shutil.copytree(map_dir, out, ignore=shutil.ignore_patterns("index.npz", ".lock"))
    manifest = json.loads((out / "manifest.json").read_text())
    a = manifest["anchor"]
    anchor = Anchor(a["lat"], a["lon"], a["alt"])
    for s in manifest["submaps"]:
        path = out / s["file"]
        z = dict(np.load(path, allow_pickle=False))
        angles, centres = z["refine.pose_angles"].copy(), z["refine.pose_centres"].copy()
        for i, name in enumerate(s["frames"]):
            r = rows[name]
            if what in ("all", "angles"):
                angles[i] = np.radians([float(r["roll_deg"]), float(r["pitch_deg"]), float(r["yaw_deg"])])
            if what in ("all", "height"):
                centres[i] = anchor.to_enu(float(r["true_lat"]), float(r["true_lon"]), float(r["true_alt"]))
        z["refine.pose_angles"], z["refine.pose_centres"] = angles, centres
        if what in ("all", "height"):  # the simulator's ground plane: altitude 0 (`SimConfig.ground_alt`)
            z["refine.pose_ground_z"] = np.array([float(anchor.to_enu(a["lat"], a["lon"], 0.0)[2])])
        if what == "all":
            fov = float(next(iter(rows.values()))["fov_deg"])
            z["refine.pose_focal"] = np.full(len(angles), 0.5 / math.tan(math.radians(fov) / 2))
        np.savez(path, **z)
        s["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    (out / "manifest.json").write_text(json.dumps(manifest))


def fitted_errors(map_dir: Path, rows: dict[str, dict]) -> str:
    manifest = json.loads((map_dir / "manifest.json").read_text())
    errors = []
    for s in manifest["submaps"]:
        z = np.load(map_dir / s["file"], allow_pickle=False)
        ground = float(z["refine.pose_ground_z"][0])
        for i, name in enumerate(s["frames"]):
            r, fitted = rows[name], np.degrees(z["refine.pose_angles"][i])
            if not np.isfinite(fitted).all():
                continue
            true = [float(r["roll_deg"]), float(r["pitch_deg"]), float(r["yaw_deg"])]
            height = z["refine.pose_centres"][i, 2] - ground
            true_height = float(r["true_alt"])  # over the ground plane at altitude 0
            d = fitted - true
            d[2] = (d[2] + 180.0) % 360.0 - 180.0
            errors.append([*d, height - true_height])
    e = np.array(errors)
    mean, rms = e.mean(axis=0), np.sqrt(np.mean(e ** 2, axis=0))
    return (f"{len(e)} fitted frames: fitted − true roll {mean[0]:+.3f}° (RMS {rms[0]:.3f}), pitch {mean[1]:+.3f}° "
            f"({rms[1]:.3f}), yaw {mean[2]:+.3f}° ({rms[2]:.3f}), height {mean[3]:+.3f} m ({rms[3]:.3f})")


def errors(map_dir: Path, sim: Path, rows: dict[str, dict]) -> str:
    result = evaluate(Localiser(map_dir), read_manifest(sim / "back.csv"), progress=False)
    frames = [f for f in result["frames"] if f.get("refined")]
    d = np.array([np.subtract(f["estimate"][:2], f["truth"][:2]) for f in frames])
    yaw = np.radians([float(rows[f["file"]]["yaw_deg"]) for f in frames])
    c, s = np.cos(yaw), np.sin(yaw)
    body = np.column_stack([d[:, 0] * c - d[:, 1] * s, d[:, 0] * s + d[:, 1] * c])  # (right, forward)
    e = np.linalg.norm(d, axis=1)
    return (f"{len(frames)} frames: median {np.median(e):.2f} m, p90 {np.percentile(e, 90):.2f} m; mean error east "
            f"{d[:, 0].mean():+.3f} north {d[:, 1].mean():+.3f} m, right {body[:, 0].mean():+.3f} forward "
            f"{body[:, 1].mean():+.3f} m")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("map", type=Path)
    parser.add_argument("sim", type=Path)
    parser.add_argument("--what", choices=["all", "angles", "height"], default="all")
    args = parser.parse_args()
    rows = truth(args.sim)
    print("learnt map:", fitted_errors(args.map, rows))
    print("  return on the learnt poses:", errors(args.map, args.sim, rows))
    with tempfile.TemporaryDirectory() as tmp:
        true_poses(args.map, rows, Path(tmp) / "map", args.what)
        print(f"  return on the true poses ({args.what}):", errors(Path(tmp) / "map", args.sim, rows))


if __name__ == "__main__":
    main()
