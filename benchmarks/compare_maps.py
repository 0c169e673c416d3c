"""Two maps compared array for array: whether a change (a module split, a speed-up) leaves the learnt map the same.

    python benchmarks/compare_maps.py MAP_A MAP_B

Every .npz file of the two map directories (sub-maps, index, `outside.npz`) must hold the same arrays, of the same
dtype and values (NaN equal to NaN), and the manifests must be equal once what differs between any two runs is left
out: timings (`train_ms`, a flight's `learnt_at`, a prior's `built_at`) and the skyloc version that wrote them. The
sub-map files' SHA-256 stay in: equal, the files are the same byte for byte. Prints one line saying so, or the first difference (exit code 1).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

LEFT_OUT = {"train_ms", "learnt_at", "built_at", "skyloc_version"}


def stripped(value):
    """A manifest without what differs between two runs of the same code."""
    if isinstance(value, dict):
        return {k: stripped(v) for k, v in value.items() if k not in LEFT_OUT}
    if isinstance(value, list):
        return [stripped(v) for v in value]
    return value


def difference(a: Path, b: Path) -> str | None:
    """The first difference between maps a and b, or None; and how much was compared, on stdout."""
    files = sorted(p.relative_to(a) for p in a.rglob("*.npz"))
    if files != sorted(p.relative_to(b) for p in b.rglob("*.npz")):
        return "the maps hold different .npz files"
    arrays = 0
    for name in files:
        with np.load(a / name) as x, np.load(b / name) as y:
            if sorted(x.files) != sorted(y.files):
                return f"{name}: different arrays ({sorted(set(x.files) ^ set(y.files))})"
            for k in x.files:
                same = x[k].dtype == y[k].dtype and x[k].shape == y[k].shape and np.array_equal(
                    x[k], y[k], equal_nan=x[k].dtype.kind in "fc")
                if not same:
                    return f"{name}: array {k} differs"
                arrays += 1
    manifests = [stripped(json.loads((m / "manifest.json").read_text())) for m in (a, b)]
    if manifests[0] != manifests[1]:
        return "the manifests differ (timings and the skyloc version left out)"
    print(f"identical: {len(files)} .npz files, {arrays} arrays; manifests equal but for timings and version")
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("a", type=Path)
    parser.add_argument("b", type=Path)
    args = parser.parse_args()
    found = difference(args.a, args.b)
    if found:
        print(f"different: {found}")
        sys.exit(1)


if __name__ == "__main__":
    main()
