"""Per-stage cost of localising one frame, against the backbone's bare forward pass measured in the same run.

    .venv/bin/python benchmarks/bench_pipeline.py [--data ../shared/data/seneca] [--repeat 3] [--profile] [--enough N]
        [--method xfeat]

Learns the flight's train.csv into a temporary map (timing each sub-map from close to models on disk), then
localises every test.csv frame `--repeat` times with each sub-map search, timing each stage separately, the
stages interleaved so that both searches and the bare forward pass see the same machine load. Prints ms/frame
per stage, the backbone's bare forward time, the ratio of everything else to it (target ≤ 0.20), the sub-map
training times (target ≤ 100 ms) and the map's bytes per sub-map; then verification + refinement at the
default settings (also hinted by each frame's altitude, as `evaluate` and `fly` hint it), a faster preset and ORB
alone against the backbone forward timed on the same frames (target ≤ 1.0×), a whole frame's cost (target ≤ 3×), the
default's verification in CPU time beside the forward's (every thread of the process: the forward runs on several,
registration on one) and what the runtime's threads burn idle after a forward pass, and the CNN candidate search on
a synthetic map of 1,000 sub-maps (target < 1 ms a query). Absolute times are noisy: read the ratios.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from skyloc import mapstore
from skyloc.config import Config
from skyloc.configure import load_config
from skyloc.descriptor import colour_histogram
from skyloc.io.sources import read_manifest
from skyloc.learner import learn
from skyloc.localiser import Localiser
from skyloc.registration.features import XFeatFeatures
from skyloc.search.keyframe import Recogniser
from skyloc.search.verify import Verifier
from skyloc.submap import keyframe_indices

FAST = Path(__file__).resolve().parents[1] / "configs/fast.toml"  # the faster preset, timed beside the default
ORB = Path(__file__).resolve().parents[1] / "configs/orb.toml"  # ORB alone (no learned fallback, no scale search)
SCALE = (1000, 5)  # the synthetic map: sub-maps × frames each (3 keyframes each, at every learnt rotation)
HINTED = "default, hinted by the frame's altitude"
IDLE_S = 0.05  # the wait after a forward pass over which the runtime's idle threads' CPU is measured
STAGES = ("load", "resize+preprocess", "forward", "histogram", "search", "estimate")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared/data/seneca")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--profile", action="store_true", help="also print where the default's verification spends "
                        "its time (cProfile, the functions of most own time)")
    parser.add_argument("--enough", type=int, help="also time the default with this verify_enough (a before/after)")
    parser.add_argument("--method", help="also time the defaults with this refine_method (e.g. xfeat) on a map learnt "
                        "with it, and its features' own cost per frame (detection and matching)")
    args = parser.parse_args()
    profile = cProfile.Profile() if args.profile else None
    own = Own()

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

        refining = {"default": Config(), "fast": load_config(FAST), "orb": load_config(ORB)}  # one map (default)
        if args.method:  # its own map: the training frames' keypoints are the method's
            refining[args.method] = Config()
            refining[args.method].estimator.refine_method = args.method
            learn(read_manifest(args.data / "train.csv"), Path(tmp) / args.method, refining[args.method],
                  progress=False)
        if args.enough is not None:
            refining[f"default, verify_enough {args.enough}"] = Config()
            refining[f"default, verify_enough {args.enough}"].estimator.verify_enough = args.enough
        refiner, size = localisers["cnn"], backbone.input_size
        verifiers = {}
        for name, config in refining.items():  # built as Localiser builds its own
            assert config.estimator.refine_features == refining["default"].estimator.refine_features, \
                "presets share the map"
            verifiers[name] = Verifier.from_config(config.estimator)
            source = Path(tmp) / args.method if name == args.method else refiner.map_dir
            for r in mapstore.read_manifest(source).submaps:  # whole sub-maps: the localiser holds only its search's
                verifiers[name].add_submap(mapstore.load_submap(source, r))
        refine_ms: dict[str, list[float]] = {"forward": [], **{name: [] for name in refining}, HINTED: []}
        cpu_ms: dict[str, list[float]] = {"forward": [], "default": []}  # process CPU time, every thread
        anchor = refiner.manifest.anchor
        for _ in range(args.repeat):
            for frame in frames:
                image = describer.load(frame.path, refining["default"].estimator.refine_image_px)
                c0, t0 = time.process_time(), time.perf_counter()
                feature = backbone.forward_batch(backbone.preprocess([cv2.resize(image, (size, size),
                                                                                 interpolation=cv2.INTER_AREA)]))[0]
                refine_ms["forward"].append((time.perf_counter() - t0) * 1e3)
                cpu_ms["forward"].append((time.process_time() - c0) * 1e3)
                names = list(verifiers)
                shift = (frames.index(frame) + _) % len(names)  # the order rotates: the first timed after the
                for name in names[shift:] + names[:shift]:  # forward pass pays for its cold caches (up to 1.3x)
                    verifier = verifiers[name]
                    if profile and name == "default":
                        profile.enable()
                    own.active = name == args.method
                    c0, t0 = time.process_time(), time.perf_counter()
                    verifier.verify(None, feature, image)  # as Localiser: the query detected as needed
                    refine_ms[name].append((time.perf_counter() - t0) * 1e3)
                    if name == "default":
                        cpu_ms[name].append((time.process_time() - c0) * 1e3)
                    own.active = False
                    if profile and name == "default":
                        profile.disable()
                t0 = time.perf_counter()  # the default with the frame's altitude (evaluate's hint; fly's from MAVLink)
                v = verifiers["default"]
                v.verify(None, feature, image, frame.alt - anchor.alt)
                refine_ms[HINTED].append((time.perf_counter() - t0) * 1e3)
        refine_bytes = bytes_per
        idle_cpu = idle_burn(backbone, image)
        scale = candidate_search_at_scale(backbone.dim)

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
    r = {k: float(np.median(v)) for k, v in refine_ms.items()}
    print(f"\nverification + refinement (frames decoded at ≥ {refining['default'].estimator.refine_image_px} px), "
          f"same frames, same run: backbone forward {r['forward']:.2f} ms (medians; means in brackets)")
    for name, config in refining.items():
        e = config.estimator
        print(f"  {name} ({e.refine_method}, {e.refine_matching} matching, query {e.refine_query_features or e.refine_features}"
              f" / training {e.refine_features} keypoints, k = {e.verify_k}, stop at {e.verify_enough or '-'} inliers):"
              f" {r[name]:.2f} ms = {r[name] / r['forward']:.2f} × forward "
              f"[{np.mean(refine_ms[name]) / np.mean(refine_ms['forward']):.2f} ×] (target ≤ 1.0)")
    print(f"  {HINTED}: {r[HINTED]:.2f} ms = {r[HINTED] / r['forward']:.2f} × forward "
          f"[{np.mean(refine_ms[HINTED]) / np.mean(refine_ms['forward']):.2f} ×]")
    cnn = {k: float(np.median(v)) for k, v in stages["cnn"].items()}  # the default search's stages but the forward
    whole = 1 + sum(v for k, v in cnn.items() if k not in ("forward", "load")) / cnn["forward"]
    for name in ("default", HINTED, "orb", *(n for n in refining if n.startswith("default, verify_enough")),
                 *([args.method] if args.method else [])):
        print(f"  a whole frame, {name}: {whole + r[name] / r['forward']:.2f} × forward (medians; target ≤ 3)")
    c = {k: float(np.median(v)) for k, v in cpu_ms.items()}
    print(f"  in CPU time (the process's, every thread; medians): forward {c['forward']:.2f} ms (on "
          f"{c['forward'] / r['forward']:.1f} cores), default verification {c['default']:.2f} ms = "
          f"{c['default'] / c['forward']:.2f} × the forward's CPU time (wall: {r['default'] / r['forward']:.2f} ×); "
          f"the process's CPU in the {IDLE_S * 1e3:.0f} ms after a forward pass, idle: {idle_cpu:.2f} ms")
    print(f"  map bytes per sub-map with keypoints: {refine_bytes:.0f}")
    if args.method:
        n, f = len(refine_ms[args.method]), r["forward"]
        print(f"  {args.method}'s own cost per frame (means over {n} verifications): " + ", ".join(
            f"{k} {c / n:.2f} calls, {t * 1e3 / n:.1f} ms = {t * 1e3 / n / f:.2f} × forward"
            for k, (c, t) in own.calls.items()))
    if profile:
        print("\nthe default's verification, by own time (cProfile):")
        pstats.Stats(profile).sort_stats("tottime").print_stats(8)
    print(f"\nCNN candidate search on a synthetic map of {SCALE[0]} sub-maps × {SCALE[1]} frames "
          f"({scale['keyframes']} keyframe vectors at every learnt rotation): plain search {scale['search']:.3f} ms, "
          f"verification candidates {scale['candidates']:.3f} ms per query (target < 1 ms); the exact scan "
          f"{scale['exact scan']:.3f} ms; the search names the exact scan's sub-map for {scale['agree']:.1%} "
          f"of queries")


def idle_burn(backbone, image: np.ndarray, runs: int = 10) -> float:
    """Median CPU time (ms, every thread) the process spends in the IDLE_S seconds after a forward pass while its own
    thread sleeps: what the runtime's threads burn spinning, which the frame's registration, next, would lack."""
    x = backbone.preprocess([cv2.resize(image, (backbone.input_size,) * 2, interpolation=cv2.INTER_AREA)])
    burnt = []
    for _ in range(runs):
        backbone.forward_batch(x)
        c0 = time.process_time()
        time.sleep(IDLE_S)
        burnt.append((time.process_time() - c0) * 1e3)
    return float(np.median(burnt))


class Own:
    """Times the learned features' own detection and matching (`XFeatFeatures`) while `active`."""

    def __init__(self) -> None:
        self.active = False
        self.calls = {"detect": [0, 0.0], "match": [0, 0.0]}
        for name in self.calls:
            setattr(XFeatFeatures, name, self._timed(name, getattr(XFeatFeatures, name)))

    def _timed(self, name: str, method):
        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return method(*args, **kwargs)
            finally:
                if self.active:
                    self.calls[name][0] += 1
                    self.calls[name][1] += time.perf_counter() - t0
        return timed


def candidate_search_at_scale(dim: int, queries: int = 200) -> dict[str, float]:
    """Median time of the sub-map search and of the verifier's candidate frames over SCALE[0] synthetic sub-maps
    (features only; registration is per candidate and does not grow with the map), and how often the search
    (through its shortlist) names the sub-map an exact scan names. Features: a random direction per sub-map,
    its frames scattered round it (cosine ~0.6 to it), queries a frame's feature plus as much noise again."""
    rng = np.random.default_rng(0)
    n_sub, n_frames = SCALE
    config = Config()
    verifier = Verifier.from_config(config.estimator)
    recogniser = Recogniser("cnn")
    turns = len(config.descriptor.learn_rotations)
    keyframe_rows = [r * n_frames + k for r in range(turns)
                     for k in keyframe_indices(n_frames, config.submap.keyframes)]
    frames = []
    for s in range(n_sub):
        features = rng.standard_normal(dim) + 0.75 * rng.standard_normal((turns * n_frames, dim))
        features = features.astype(np.float32)
        frames.append(features)
        verifier.add(s, features[keyframe_rows], features, [], np.ones(n_frames, complex), np.zeros((n_frames, 3)))
        recogniser.add(s, features[keyframe_rows], features[keyframe_rows])
    times: dict[str, list[float]] = {"search": [], "candidates": []}
    same = []
    for _ in range(queries):
        q = frames[rng.integers(n_sub)][rng.integers(turns * n_frames)] + 0.75 * rng.standard_normal(dim)
        q = q.astype(np.float32)
        t0 = time.perf_counter()
        match = recogniser.search(None, q)
        t1 = time.perf_counter()
        verifier.candidates(q)
        t2 = time.perf_counter()
        times["search"].append((t1 - t0) * 1e3)
        times["candidates"].append((t2 - t1) * 1e3)
        t3 = time.perf_counter()
        exact = recogniser._owners[int(np.argmin(recogniser.distances(None, q)))]
        times.setdefault("exact scan", []).append((time.perf_counter() - t3) * 1e3)
        same.append(exact == match.submap)
    return {"keyframes": len(recogniser), "agree": float(np.mean(same)),
            **{k: float(np.median(v)) for k, v in times.items()}}

if __name__ == "__main__":
    main()
