"""Frame by frame: the PnP's tilt against the map's, and the PnP against the similarity placement.

    .venv/bin/python benchmarks/tilt_shift.py [--rows thermal-m3t,seneca-split,…] [--config FILE] [--out DIR]
                                              [--level K] [--unroll-spread S] [--no-attitude] [--json J]

Rows: bench_robustness.py's scenarios (the real ones by default: thermal-m2ea, thermal-m3t, seneca-lines,
brighton-line2) and the splits (seneca-split, brighton-split: learn the folder's train.csv, localise its test.csv).
`--out` keeps the maps, so a rerun only localises. `--level K`: the queries localised with
`estimator.level_beyond_tilt = K` whatever the map says; `--unroll-spread S` with `estimator.unroll_spread_deg = S`.
`--no-attitude`: the queries' roll and pitch unknown (the
simulated rows give them, and a pose with a known attitude is never held level). `--unroll` (a diagnostic): every
sub-map's fitted poses with their mean roll taken off (`unrolled`).

Per registered frame it prints:
- the PnP's tilt (°, before `camera.plausible`);
- the tilt prior's σ (°, the sub-maps' `tilt_rms` as `locate` clips it);
- the best candidate's sub-map's fitted tilts (median, p90);
- the PnP's and the similarity placement's errors (m), their distance apart and the PnP's formal σ (m);
- the share of the image its matches span (their bounding box's area over the image's);
- its PnP inliers and registered candidates;
- the inliers' RMS (px) tilted and with the same matches held level, and the level pose's error;
- which placement the estimate took.

Only the error columns read the truth. Per row it prints the medians, how often the PnP beats the similarity
placement, and their mean errors along and across the test flight's overall direction. `--json` writes
bench_robustness.py's layout, which `paired_errors.py` reads. For docs/registration.md, "Eighth round: tilt for
shift".
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path

import numpy as np

import bench_robustness as rob
from skyloc.config import Config
from skyloc.configure import load_config
from skyloc.describe import make_describer
from skyloc.evaluate import evaluate
from skyloc.hint import Hint
from skyloc.io.sources import read_flight
from skyloc.learner import learn
from skyloc.localiser import Localiser
from skyloc.registration import camera, register
from skyloc.search import verify

REAL = ["thermal-m2ea", "thermal-m3t", "seneca-lines", "brighton-line2", "seneca-split", "brighton-split"]


def scenario(name: str, work: Path) -> rob.Scenario:
    if name.endswith("-split"):
        folder = rob.DATA / name[:-len("-split")]
        return rob.Scenario(read_flight(folder / "train.csv"), read_flight(folder / "test.csv"), name)
    return rob.build(name, work)


def tilt_deg(angles: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.cos(angles[..., 0]) * np.cos(angles[..., 1]), -1.0, 1.0)))


class Recorder:
    """Hooks on `Verifier.verify`, `register.fuse` and `camera.locate` that keep, per query file, what this reads."""

    def __init__(self) -> None:
        self.file = ""
        self.rows: dict[str, dict] = {}
        self.fused = None
        self.depth = 0
        self.raw: dict = {}

    def install(self) -> None:
        fuse, locate, run, localise_file = register.fuse, camera.locate, verify.Verifier.verify, \
            Localiser.localise_file
        rec = self

        def fuse_hook(placements):
            rec.fused = fuse(placements)
            return rec.fused

        def locate_hook(image_xy, ground, K, tilt_rms=float("nan"), *a, **k):
            rec.depth += 1
            try:
                pose = locate(image_xy, ground, K, tilt_rms, *a, **k)
            finally:
                rec.depth -= 1
            if rec.depth == 0:
                size = (2 * K[0, 2] + 1, 2 * K[1, 2] + 1)
                ok = np.isfinite(ground).all(axis=1)
                xy = np.asarray(image_xy, float)[ok]
                span = float(np.ptp(xy[:, 0]) * np.ptp(xy[:, 1]) / (size[0] * size[1])) if len(xy) else 0.0
                rec.raw = {"pose": pose, "tilt_rms": tilt_rms, "span": span, "matches": int(ok.sum())}
                if pose is not None:  # the same matches with roll and pitch held level
                    keep = camera.QUERY_TILT_RANGE_RAD
                    camera.QUERY_TILT_RANGE_RAD = (math.radians(0.01), math.radians(0.01))
                    rec.depth += 1
                    try:
                        rec.raw["level"] = locate(image_xy, ground, K, tilt_rms, *a, **k)
                    finally:
                        camera.QUERY_TILT_RANGE_RAD = keep
                        rec.depth -= 1
            return pose

        def verify_hook(self, *a, **k):
            rec.fused, rec.raw = None, {}
            v = run(self, *a, **k)
            if v is None or rec.fused is None:
                return v
            frames = self.frames[v.submap]
            tilts = tilt_deg(frames.poses.angles[np.isfinite(frames.poses.angles).all(axis=1)]) \
                if frames.poses is not None else np.array([np.nan])
            pose = rec.raw.get("pose")
            rec.rows[rec.file] = {
                "sim": rec.fused.en.tolist(), "pnp": None if pose is None else pose.centre[:2].tolist(),
                "tilt": float("nan") if pose is None else pose.tilt_deg,
                "dz": float("nan") if pose is None or frames.poses is None
                else float(pose.centre[2] - np.median(frames.poses.centres[:, 2])),
                "level_dz": float("nan") if rec.raw.get("level") is None or frames.poses is None
                else float(rec.raw["level"].centre[2] - np.median(frames.poses.centres[:, 2])),
                "pnp_sigma": float("nan") if pose is None else pose.sigma_en_m,
                "inliers": 0 if pose is None else pose.inliers, "rms": float("nan") if pose is None else pose.rms_px,
                "prior_deg": math.degrees(float(np.clip(rec.raw.get("tilt_rms", np.nan),
                                                        *camera.QUERY_TILT_RANGE_RAD))),
                "map_tilt_med": float(np.nanmedian(tilts)), "map_tilt_p90": float(np.nanpercentile(tilts, 90)),
                "map_tilt_max": float(np.nanmax(tilts)), "span": rec.raw.get("span", float("nan")),
                "level": None if rec.raw.get("level") is None else rec.raw["level"].centre[:2].tolist(),
                "level_rms": float("nan") if rec.raw.get("level") is None else rec.raw["level"].rms_px,
                "level_inl": 0 if rec.raw.get("level") is None else rec.raw["level"].inliers,
                "used": "pnp" if v.pose is not None else "sim", "en": v.en.tolist(), "registered": v.registered}
            return v

        def file_hook(self, path, *a, **k):
            rec.file = Path(path).name
            return localise_file(self, path, *a, **k)

        register.fuse, camera.locate, verify.Verifier.verify = fuse_hook, locate_hook, verify_hook
        Localiser.localise_file = file_hook


_unpack = camera.unpack


def unrolled(arrays: dict) -> camera.Poses | None:
    """A sub-map's poses with the fitted frames' mean roll taken off each: a roll common to a straight line flown one
    way moves every ground point across the line alike, which that line's GPS baselines cannot see."""
    poses = _unpack(arrays)
    if poses is not None and np.isfinite(poses.tilt_rms):
        known = np.isfinite(poses.angles).all(axis=1)
        poses.angles = poses.angles.copy()
        poses.angles[known, 0] -= poses.angles[known, 0].mean()
    return poses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", default=",".join(REAL))
    parser.add_argument("--config", help="TOML file (default: the defaults)")
    parser.add_argument("--out", type=Path, help="keep maps here")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--no-attitude", action="store_true",
                        help="queries without the manifest's roll and pitch (the simulated flights give them)")
    parser.add_argument("--unroll", action="store_true",
                        help="every sub-map's fitted poses with their mean roll removed (a diagnostic)")
    parser.add_argument("--unroll-spread", type=float,
                        help="estimator.unroll_spread_deg for the queries (default: the map's)")
    parser.add_argument("--level", type=float, help="estimator.level_beyond_tilt for the queries (default: the map's)")
    args = parser.parse_args()
    config = load_config(args.config) if args.config else Config()
    describer = make_describer(config.descriptor)
    rec = Recorder()
    rec.install()
    if args.unroll:
        camera.unpack = unrolled
    if args.unroll_spread is not None:  # on the verifier (`Verifier.verify` applies it)
        from_config = verify.Verifier.from_config.__func__
        verify.Verifier.from_config = classmethod(
            lambda cls, *a, **k: setattr(v := from_config(cls, *a, **k), "unroll_spread_deg", args.unroll_spread) or v)
    if args.no_attitude:
        Hint.attitude_rad = property(lambda self: (float("nan"), float("nan")))
    every: dict[str, list[dict]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = args.out or Path(tmp)
        for name in args.rows.split(","):
            s = scenario(name, work)
            folder = work / "maps" / f"{s.train_key}-{Path(args.config).stem if args.config else 'default'}"
            if not (folder / "manifest.json").is_file():
                learn(s.train, folder, config, describer, progress=False)
            rec.rows = {}
            localiser = Localiser(folder, describer)
            if args.level is not None:
                localiser.verifier.level_beyond_tilt = args.level
            r = evaluate(localiser, s.test, progress=False)
            frames = []
            print(f"\n{name}")
            for k, fs in sorted(localiser.verifier.frames.items()):  # the sub-maps' fitted rolls (°), mean ± spread
                if fs.poses is not None and np.isfinite(fs.poses.tilt_rms):
                    roll = np.degrees(fs.poses.angles[np.isfinite(fs.poses.angles).all(axis=1), 0])
                    print(f"sub-map {k}: {len(roll)} fitted frames, roll {roll.mean():+.1f} ± {roll.std():.1f}°")
            print(f"{'file':<22}{'tilt':>6}{'prior':>6}{'mapmed':>7}{'map90':>6}{'e_pnp':>7}{'e_sim':>7}{'gap':>6}"
                  f"{'σpnp':>6}{'span':>6}{'inl':>5}{'cand':>5}{'rms':>6}{'rmsL':>6}{'e_lvl':>6} used")
            for f in r["frames"]:
                row = rec.rows.get(f["file"])
                if row is None:
                    continue
                truth = np.array(f["truth"][:2])
                row["file"] = f["file"]
                row["e_sim"] = float(np.linalg.norm(np.array(row["sim"]) - truth))
                off = {k: float("nan") if row[k] is None else float(np.linalg.norm(np.subtract(row[k], truth)))
                       for k in ("pnp", "level")}
                row["e_pnp"], row["e_lvl"] = off["pnp"], off["level"]
                row["gap"] = float("nan") if row["pnp"] is None \
                    else float(np.linalg.norm(np.subtract(row["pnp"], row["sim"])))
                row["e_est"] = float(np.linalg.norm(np.array(f["estimate"][:2]) - truth))
                frames.append(row)
                print(f"{f['file'][:21]:<22}{row['tilt']:>6.1f}{row['prior_deg']:>6.1f}{row['map_tilt_med']:>7.1f}"
                      f"{row['map_tilt_p90']:>6.1f}{row['e_pnp']:>7.1f}{row['e_sim']:>7.1f}{row['gap']:>6.1f}"
                      f"{row['pnp_sigma']:>6.2f}{row['span']:>6.2f}{row['inliers']:>5}{row['registered']:>5}"
                      f"{row['rms']:>6.2f}{row['level_rms']:>6.2f}{row['e_lvl']:>6.1f} "
                      f"{row['used']}")
            e_p = np.array([x["e_pnp"] for x in frames])
            e_s = np.array([x["e_sim"] for x in frames])
            e = np.array([x["e_est"] for x in frames])
            both = np.isfinite(e_p)
            print(f"{name}: {len(frames)} frames; estimate median {np.median(e):.2f} mean {e.mean():.2f} m; "
                  f"PnP median {np.nanmedian(e_p):.2f}, similarity {np.median(e_s):.2f}; PnP better on "
                  f"{int(np.sum(e_p[both] < e_s[both]))} of {int(both.sum())}")
            truth = np.array([f["truth"][:2] for f in r["frames"] if f["file"] in rec.rows])
            if len(truth) > 1 and both.any():  # the mean error along and across the test flight's overall direction
                along = (truth[-1] - truth[0]) / np.linalg.norm(truth[-1] - truth[0])
                axes = np.array([along, [-along[1], along[0]]])
                pnp = np.array([x["pnp"] for x in frames if x["pnp"] is not None]) - truth[both]
                sim = np.array([x["sim"] for x in frames]) - truth
                print(f"{name}: mean error along / across the flight: PnP {np.mean(pnp @ axes.T, axis=0).round(1)} m, "
                      f"similarity {np.mean(sim @ axes.T, axis=0).round(1)} m (across: to the left)")
            every[name] = {"frames": frames, "result": {"frames": r["frames"]}}
    if args.json:  # bench_robustness.py's layout (name|config), which paired_errors.py reads, with the rows above
        args.json.write_text(json.dumps({f"{k}|default": v for k, v in every.items()}, indent=1, default=float))


if __name__ == "__main__":
    main()
