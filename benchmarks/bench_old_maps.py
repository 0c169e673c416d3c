"""Maps learnt by earlier skyloc, opened by this one: each still opens, and localises its flight's test frames.

    nice python benchmarks/bench_old_maps.py [--commits 74cb695,2ee4b95,5dbf920,7e0347e] [--data ../shared/data/brighton]

For every commit, its `src/` (`git archive`, nothing checked out) learns DATA/train.csv with that commit's defaults
into a map (its own process); this skyloc then evaluates the map on DATA/test.csv (`skyloc evaluate`), and so does
a map it learns itself. Printed per map: the format version and skyloc version its manifest records, and the
median / p90 error (m) and the share of frames registered, or the one-line error this skyloc gives. The default
commits span the map formats and the settings removed since: 74cb695 (format 1), 2ee4b95 (format 2), 5dbf920
(`confidence.registered_px`, `similarity_px`) and 7e0347e (`estimator.direction`).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
from io import BytesIO
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COMMITS = "74cb695,2ee4b95,5dbf920,7e0347e"


def skyloc(src: Path, *args: str) -> subprocess.CompletedProcess:
    """`python -m skyloc.cli ARGS` with the skyloc of `src` imported."""
    env = dict(os.environ, PYTHONPATH=str(src))
    return subprocess.run([sys.executable, "-m", "skyloc.cli", *args], capture_output=True, text=True, env=env)


def source_of(commit: str, into: Path) -> Path:
    """The commit's `src/` folder, unpacked under `into`."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", commit, "src"], capture_output=True, check=True)
    folder = into / commit
    with tarfile.open(fileobj=BytesIO(archive.stdout)) as tar:
        tar.extractall(folder, filter="data")
    return folder / "src"


def row(name: str, map_dir: Path, data: Path, work: Path) -> str:
    """One map's line: what its manifest records, and this skyloc's evaluation of it (or its error)."""
    manifest = json.loads((map_dir / "manifest.json").read_text())
    written = f"format {manifest.get('version')}, skyloc {manifest.get('skyloc_version', '-')}"
    out = work / f"{name}.json"
    run = skyloc(ROOT / "src", "evaluate", str(map_dir), str(data / "test.csv"), "--json", str(out), "--quiet")
    if run.returncode != 0:
        return f"{name:10s} {written:28s} exit {run.returncode}: {run.stderr.strip().splitlines()[-1][:160]}"
    r = json.loads(out.read_text())
    registered = "-" if r["refined_share"] is None else f"{r['refined_share']:.2f}"  # none: learnt without keypoints
    return f"{name:10s} {written:28s} {r['error_m']['median']:8.1f} {r['error_m']['p90']:8.1f} {registered:>10s}"



def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--commits", default=COMMITS)
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "brighton")
    args = parser.parse_args()
    print(f"{'map':10s} {'written':28s} {'median m':>8s} {'p90 m':>8s} {'registered':>10s}")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for name in [*args.commits.split(","), "this"]:
            src = ROOT / "src" if name == "this" else source_of(name, work)
            learnt = skyloc(src, "learn", str(args.data / "train.csv"), "--map", str(work / f"{name}-map"), "--quiet")
            if learnt.returncode != 0:
                print(f"{name:10s} learning failed: {learnt.stderr.strip().splitlines()[-1][:160]}")
                continue
            print(row(name, work / f"{name}-map", args.data, work), flush=True)


if __name__ == "__main__":
    main()
