"""The local features' own cost against the backbone's forward pass, measured interleaved in one run.

    .venv/bin/python benchmarks/bench_features.py [--repeat 10]

On a Seneca frame decoded at 512 px (as registration decodes it): the backbone's bare forward pass (224 px,
onnxruntime), ORB detection (1000 keypoints), XFeat detection (1000 keypoints) through onnxruntime and through
torch, XFeat matching of 500 query against 1000 training descriptors by mutual nearest neighbours and by LighterGlue
(`refine_matching = "lighterglue"`, torch), and ORB's (skyloc's: faiss where installed; and OpenCV's brute force).
Prints medians and ratios to the forward.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import cv2
import numpy as np

from skyloc.backbones import make_backbone
from skyloc.registration import features, lighterglue, register

DATA = Path(os.environ.get("SKYLOC_DATA") or Path(__file__).resolve().parents[2] / "shared/data")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeat", type=int, default=10)
    args = p.parse_args()
    path, following = sorted((DATA / "seneca" / "images").glob("*.jpg"))[:2]
    image, after = (read(p) for p in (path, following))
    grey = register.Registrar().grey(image)
    backbone = make_backbone(threads=2)
    thumb = cv2.resize(image, (224, 224), interpolation=cv2.INTER_AREA)
    onnx, torch_ = features.XFeatFeatures("onnx", 2), features.XFeatFeatures("torch", 2)
    orb = features.get("orb")
    xy, d = onnx.detect(grey, 1000)
    size = (grey.shape[1], grey.shape[0])
    _, o = orb.detect(grey, 1000)
    steps = {"forward": lambda: backbone.describe(thumb), "orb detect": lambda: orb.detect(grey, 1000),
             "xfeat detect (onnx)": lambda: onnx.detect(grey, 1000),
             "xfeat match 500 × 1000": lambda: onnx.match(d[:500], d, "nearest"),
             "orb match 500 × 1000": lambda: orb.match(o[:500], o, "nearest"),  # faiss where installed
             "orb match (OpenCV)": lambda: cv2.BFMatcher(cv2.NORM_HAMMING).match(o[:500], o)}
    times: dict[str, list[float]] = {}
    # torch's XFeat (and LighterGlue, torch too) timed after the others: its OpenMP threads keep spinning after each
    # call and slowed what ran beside them (ORB's faiss matching 0.8 → 6.9 ms)
    xy1, d1 = onnx.detect(register.Registrar().grey(after), 1000)  # the next frame: a pair that overlaps
    pair = {"xfeat mutual, next frame": lambda: onnx.match(d[:500], d1, "nearest"),
            "lighterglue, next frame": lambda: lighterglue.match(xy[:500], d[:500], size, xy1, d1, size)}
    for group in (steps, pair, {"xfeat detect (torch)": lambda: torch_.detect(grey, 1000)}):
        for step in group.values():
            step()
        times.update({k: [] for k in group})
        for _ in range(args.repeat):
            for name, step in group.items():
                t0 = time.perf_counter()
                step()
                times[name].append((time.perf_counter() - t0) * 1e3)
    forward = float(np.median(times["forward"]))
    print(f"{path.name} at {grey.shape[1]}×{grey.shape[0]}, {args.repeat} repeats, interleaved:")
    for name, t in times.items():
        print(f"  {name:24s} {np.median(t):8.1f} ms = {np.median(t) / forward:5.2f} × forward")


def read(path: Path) -> np.ndarray:
    """A frame as registration decodes it: RGB at 512 px wide."""
    image = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    return cv2.resize(image, (512, round(512 * image.shape[0] / image.shape[1])), interpolation=cv2.INTER_AREA)


if __name__ == "__main__":
    main()
