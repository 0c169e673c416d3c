"""Frame by frame: do two runs give the same estimates? For a change meant to alter the cost, not the results.

    .venv/bin/python benchmarks/compare_frames.py A.json B.json

A and B: `bench_robustness.py --json` files (every scenario and configuration in A is looked up in B) or `skyloc
evaluate --json` files. Compares every field of every frame but the timings (positions, `sigma_m` and its terms,
flags, inliers, headings), exactly: prints each frame that differs with the fields that do, a count per run, and
exits 1 if any frame differs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def untimed(x):
    """x without its timings ("ms" and "ms_*" keys), at every depth."""
    if isinstance(x, dict):
        return {k: untimed(v) for k, v in x.items() if not k.startswith("ms")}
    if isinstance(x, list):
        return [untimed(v) for v in x]
    return x


def runs(results: dict) -> dict[str, list[dict]]:
    """Each run's frames: an evaluate file is one run, a robustness file one per scenario and configuration."""
    if "frames" in results:
        return {"evaluate": results["frames"]}
    return {name: run["result"]["frames"] for name, run in results.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("a", type=Path)
    parser.add_argument("b", type=Path)
    args = parser.parse_args()
    a, b = (runs(json.loads(p.read_text())) for p in (args.a, args.b))
    differ = total = 0
    for name, frames in a.items():
        other = b.get(name)
        if other is None or len(other) != len(frames):
            print(f"{name}: {len(frames)} frames in {args.a.name}, {'none' if other is None else len(other)} in "
                  f"{args.b.name}")
            differ += len(frames)
            continue
        moved = 0
        for x, y in zip(frames, other):
            x, y = untimed(x), untimed(y)
            if x != y:
                moved += 1
                fields = {k: (x.get(k), y.get(k)) for k in sorted(set(x) | set(y)) if x.get(k) != y.get(k)}
                print(f"  {name} {x.get('file')}: {fields}")
        print(f"{name}: {len(frames)} frames, {moved} differ")
        differ, total = differ + moved, total + len(frames)
    print(f"all: {total} frames compared, {differ} differ")
    sys.exit(1 if differ else 0)


if __name__ == "__main__":
    main()
