"""Where a map's sub-maps hold the same ground, how far apart do they place it, and what is that made of?

    PYTHONPATH=src .venv/bin/python benchmarks/submap_agreement.py MAP [MAP …]

Per map: its frames' poses (fitted, a level prior pose, none) and fitted tilts; then every registration between
training frames of two sub-maps whose tags lie within half a footprint (`error_breakdown.PASS_NEAR`): the median
distance between where each frame's own pose casts the shared inliers on the ground. Unlike error_breakdown.py's
`pass` (a PnP of one frame on the other's ground, against its tag) no query pose enters: it is the sub-maps' own
disagreement. Split by frames flown the same way (within 45°) or not (the tags' offset b then adds 2b), by both
frames fitted or one a level prior, and beside it the same with every frame levelled (roll = pitch = 0: what the
tags and the height alone say). docs/registration.md, "Eighth round: why the sub-maps disagree".
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from error_breakdown import PASS_NEAR, Passes  # noqa: E402

from skyloc import mapstore  # noqa: E402
from skyloc.config import Config  # noqa: E402
from skyloc.describe import make_describer  # noqa: E402
from skyloc.localiser import Localiser  # noqa: E402
from skyloc.registration import camera  # noqa: E402


def poses_summary(map_dir: Path) -> str:
    """How many frames are fitted, level priors (tilt exactly 0) or unposed, and the fitted tilts (degrees)."""
    tilts, level, none = [], 0, 0
    for record in mapstore.read_manifest(map_dir).submaps:
        poses = camera.unpack(mapstore.load_submap(map_dir, record).refine)
        for i in range(record.n_frames):
            if poses is None or not poses.known(i):
                none += 1
            elif not poses.angles[i, :2].any():
                level += 1
            else:
                tilts.append(np.degrees(np.hypot(*poses.angles[i, :2])))
    return (f"{len(tilts)} fitted (tilt median {np.median(tilts):.1f}°, p90 {np.percentile(tilts, 90):.1f}°, "
            f"max {np.max(tilts):.1f}°), {level} level prior poses, {none} unposed")


def disagreements(localiser: Localiser) -> dict[str, np.ndarray]:
    """Per pair of frames of two sub-maps that register: (fitted m, levelled m, one frame a level prior)."""
    passes = Passes(localiser)
    levelled = {}
    for f in passes.frames:
        if id(f[6]) not in levelled:
            flat = copy.deepcopy(f[6])
            flat.angles[:, :2] = np.where(np.isfinite(flat.angles[:, :2]), 0.0, np.nan)
            levelled[id(f[6])] = flat
    out: dict[str, list] = {"same way": [], "other way": []}
    done = set()
    for n, me in enumerate(passes.frames):
        for k in passes.tree.query_ball_point(passes.tags[n], PASS_NEAR * passes.width):
            other = passes.frames[k]
            if other[0] == me[0] or (k, n) in done:
                continue
            done.add((n, k))
            r = passes.registrar.register(me[2], other[2])
            if r is None:
                continue
            row = []
            for a, b in ((me[6], other[6]), (levelled[id(me[6])], levelled[id(other[6])])):
                ga = a.ground(me[1], r.query_xy, me[2].size)[:, :2]
                gb = b.ground(other[1], r.train_xy, other[2].size)[:, :2]
                row.append(float(np.median(np.linalg.norm(ga - gb, axis=1))))
            row.append(float(not me[6].angles[me[1], :2].any() or not other[6].angles[other[1], :2].any()))
            turn = abs(np.angle(np.exp(1j * np.radians(me[5] - other[5]))))
            out["same way" if turn < np.radians(45) else "other way"].append(row)
    return {key: np.array(rows).reshape(-1, 3) for key, rows in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("maps", type=Path, nargs="+")
    args = parser.parse_args()
    describer = make_describer(Config().descriptor)
    for map_dir in args.maps:
        print(f"{map_dir}: {poses_summary(map_dir)}")
        for key, a in disagreements(Localiser(map_dir, describer)).items():
            if not len(a):
                continue
            prior = a[:, 2] == 1
            both = f"{np.median(a[~prior, 0]):.1f}" if (~prior).any() else "-"
            one = f"{np.median(a[prior, 0]):.1f}" if prior.any() else "-"
            print(f"  {key}: {len(a)} pairs, median {np.median(a[:, 0]):.1f} m, p90 {np.percentile(a[:, 0], 90):.1f} m "
                  f"(levelled {np.median(a[:, 1]):.1f} / {np.percentile(a[:, 1], 90):.1f} m); both fitted "
                  f"{(~prior).sum()} pairs {both} m, one a level prior {prior.sum()} pairs {one} m")


if __name__ == "__main__":
    main()
