"""Frame by frame: how much does a change move each frame's error, against how much chance moves it?

    .venv/bin/python benchmarks/paired_errors.py BASE CHANGED [--null NULL …]

Each argument is a `skyloc evaluate --json` file or a `bench_robustness.py --json` file, the latter optionally
with `:CONFIG` (the configuration's name in its table, `default` where omitted). Scenarios are paired by name, and
frames by file. Per scenario it prints the median errors, the mean paired change of the horizontal error (CHANGED −
BASE, m; negative: better) and its median, the frames better and worse by over 0.5 m, and the same for each NULL against BASE: runs
that differ from BASE only by chance (`benchmarks/orb_jitter.py`), so an effect can be told from noise. The last
row per scenario is the nulls' spread: the largest |mean| and |median change| and the most frames moved.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

MOVED_M = 0.5


def runs(spec: str) -> dict[str, dict[str, float]]:
    """Each scenario's {frame file: horizontal error m} from one file (and configuration)."""
    path, _, config = spec.partition(":")
    results = json.loads(Path(path).read_text())
    if "frames" in results:
        chosen = {"split": results["frames"]}
    else:
        config = config or "default"
        chosen = {name.split("|")[0]: run["result"]["frames"] for name, run in results.items()
                  if name.split("|")[1] == config}
    return {name: {f["file"]: float(np.hypot(*np.subtract(f["estimate"][:2], f["truth"][:2])))
                   for f in frames if f.get("estimate") is not None} for name, frames in chosen.items()}


def paired(base: dict[str, float], other: dict[str, float]) -> tuple[float, float, float, int, int, int]:
    """Median of other's errors, the mean and median change, frames better / worse by over MOVED_M, frames
    paired."""
    common = sorted(set(base) & set(other))
    d = np.array([other[f] - base[f] for f in common])
    return (float(np.median([other[f] for f in common])), float(d.mean()), float(np.median(d)),
            int(np.sum(d < -MOVED_M)), int(np.sum(d > MOVED_M)), len(common))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("base")
    parser.add_argument("changed")
    parser.add_argument("--null", action="append", default=[], help="a run differing from BASE by chance only")
    args = parser.parse_args()
    base, changed, nulls = runs(args.base), runs(args.changed), [runs(n) for n in args.null]
    print(f"{'scenario':<16} {'run':<8} {'n':>3} {'median':>7} {'→':>7} {'mean Δ':>7} {'med Δ':>7} {'better':>6} "
          f"{'worse':>6}")
    for name, errors in base.items():
        if name not in changed:
            continue
        b = float(np.median(list(errors.values())))
        rows = [("change", paired(errors, changed[name]))]
        rows += [(f"null{i}", paired(errors, n[name])) for i, n in enumerate(nulls) if name in n]
        for label, (m, d, md, better, worse, n) in rows:
            print(f"{name:<16} {label:<8} {n:>3} {b:>7.2f} {m:>7.2f} {d:>+7.2f} {md:>+7.2f} {better:>6} {worse:>6}")
        if len(rows) > 1:
            spread = [r[1] for r in rows[1:]]
            print(f"{name:<16} {'nulls':<8} {'':>3} {'':>7} {'':>7} {max(abs(r[1]) for r in spread):>7.2f} "
                  f"{max(abs(r[2]) for r in spread):>7.2f} {max(r[3] for r in spread):>6} {max(r[4] for r in spread):>6}"
                  f"   (largest of {len(spread)})")


if __name__ == "__main__":
    main()
