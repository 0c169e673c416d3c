"""Per-stage cost of localising one frame, against the backbone's bare forward pass measured in the same run.

    .venv/bin/python benchmarks/bench_pipeline.py [--data ../shared/data/seneca] [--repeat 3]

Learns the flight's train.csv into a temporary map (timing each sub-map from close to models on disk), then
localises every test.csv frame `--repeat` times with each sub-map search, timing each stage separately, the
stages interleaved so that both searches and the bare forward pass see the same machine load. Prints ms/frame
per stage, the backbone's bare forward time, the ratio of everything else to it (target ≤ 0.20), the sub-map
training times (target ≤ 100 ms) and the map's bytes per sub-map. Absolute times are noisy: read the ratios.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from skyloc import mapstore
from skyloc.config import Config
from skyloc.descriptor import colour_histogram
from skyloc.learner import learn
from skyloc.localiser import Localiser
from skyloc.io.sources import read_manifest

STAGES = ("load", "resize+preprocess", "forward", "histogram", "search", "estimate")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared/data/seneca")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        map_dir = Path(tmp) / "map"
        report = learn(read_manifest(args.data / "train.csv"), map_dir, Config(), progress=False)
        localisers = {s: Localiser(map_dir, search=s) for s in ("cnn", "histogram")}
        describer = localisers["cnn"].describer
        backbone = describer.backbone
        frames = read_manifest(args.data / "test.csv").frames
        stages = {s: {k: [] for k in STAGES} for s in localisers}
        for _ in range(args.repeat):
            for frame in frames:
                for search, localiser in localisers.items():
                    t0 = time.perf_counter()
                    image = describer.load(frame.path)
                    t1 = time.perf_counter()
                    size = backbone.input_size  # as Describer.describe: one squash, read by CNN and histogram
                    image = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
                    x = backbone.preprocess([image])
                    t2 = time.perf_counter()
                    feature = backbone.forward_batch(x)[0]
                    t3 = time.perf_counter()
                    hist = colour_histogram(image, describer.bins) if search == "histogram" else None
                    t4 = time.perf_counter()
                    match = localiser.recogniser.search(hist, feature)
                    t5 = time.perf_counter()
                    localiser.models[match.submap].predict(feature)
                    t6 = time.perf_counter()
                    for key, seconds in zip(STAGES, np.diff([t0, t1, t2, t3, t4, t5, t6])):
                        stages[search][key].append(seconds * 1e3)
        n_sub = len(report.new_submaps)
        bytes_per = mapstore.map_bytes(map_dir) / n_sub
        model_bytes = np.mean([sum(a.nbytes for a in mapstore.load_submap(map_dir, r).model.values())
                               for r in localisers["cnn"].manifest.submaps])

        refining = Config()  # the optional registration stage, on its own map
        refining.estimator.refine = True
        refine_report = learn(read_manifest(args.data / "train.csv"), Path(tmp) / "refine", refining, describer,
                              progress=False)
        refiner = Localiser(Path(tmp) / "refine", describer)
        refine_ms = [refiner.localise_file(f.path).ms for _ in range(args.repeat) for f in frames]
        refine_bytes = mapstore.map_bytes(Path(tmp) / "refine") / len(refine_report.new_submaps)

    print(f"data {args.data.name}: {len(frames)} test frames × {args.repeat}, backbone {backbone.name} "
          f"({getattr(backbone, 'runtime', '?')}), {n_sub} sub-maps")
    for search, times in stages.items():
        ms = {k: float(np.median(v)) for k, v in times.items()}
        forward = ms["forward"]
        rest = sum(v for k, v in ms.items() if k not in ("forward", "load"))
        print(f"\nsearch {search}: median ms/frame per stage: " + ", ".join(f"{k} {v:.2f}" for k, v in ms.items()))
        print(f"  backbone bare forward: {forward:.2f} ms")
        print(f"  everything but the backbone (decoded frame in memory): {rest:.2f} ms = {rest / forward:.2f} × forward"
              f" (target ≤ 0.20) → a frame costs {(forward + rest) / forward:.2f} × one forward pass")
        print(f"  … including JPEG decode from disk: {rest + ms['load']:.2f} ms = "
              f"{(rest + ms['load']) / forward:.2f} × forward")
    train = np.array(report.train_ms)
    print(f"\nsub-map close → SVRs trained and on disk: median {np.median(train):.1f} ms, max {train.max():.1f} ms "
          f"(target ≤ 100 ms)")
    print(f"map bytes per sub-map: {bytes_per:.0f} (all files), of which model arrays {model_bytes:.0f}")
    r = {k: float(np.median([m[k] for m in refine_ms])) for k in refine_ms[0]}
    print(f"\noptional refine (--refine, frames decoded at ≥ {refining.estimator.refine_image_px} px): "
          + ", ".join(f"{k} {v:.2f}" for k, v in r.items())
          + f" ms; registration = {r['refine'] / r['describe']:.2f} × describe; "
          f"sub-map close → on disk max {max(refine_report.train_ms):.1f} ms; {refine_bytes:.0f} bytes per sub-map")


if __name__ == "__main__":
    main()
