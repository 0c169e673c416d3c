"""The frames that register nowhere: why, what the verifier's retries make of them, and where the rest are placed.

    python benchmarks/bench_fallback.py [--flights brighton-split,seneca-split,seneca-lines,brighton-line2]

Each flight's learnt part is learnt with the defaults but `estimator.fallback = "model"`, and its test part localised as
`skyloc evaluate` does (the manifest's altitude as a hint, and its `yaw_deg` heading where it has one), twice: without
the dense retry and its neighbours (`skyloc.search.verify`: the verifier before them) and with the defaults.

First table, every frame that registers nowhere without the retry: how far its nearest training frame is (`nearest`,
metres); over the training frames within one footprint of its truth, those the dense query (contrast stretched, a
training frame's keypoint count) registers to: the best CNN rank among all the map's frames of one of them (`rank`; the
verifier registers the best 8, the retries the best 24) and their most inliers (`dense`, 0: none registers), and the most
RANSAC inliers the query's own keypoints reach on those frames with what rejects them (`own`: `<15` too few inliers,
`scale` a scale outside 0.7–1.4; `ok` where one registers), the most RANSAC inliers XFeat reaches there (`xfeat`: a
training frame's keypoint count on both, the query turned every 15°, mutual matches, 3 px; XFeat needs 50, 12 where the
hints predict the turn and scale; `-` without `skyloc[learned]`); then its error without the retry and with the defaults
(`now`; `-` still unregistered), and where the defaults found the registration (`found`: `candidates`,
`neighbours`, `wider`).

Second table, every frame no candidate registers with the defaults: the error of the fallback before (the searched
sub-map's own model on the CNN feature), of the CNN's top candidate frame's tag, of the candidates' median (the
default, `estimator.fallback = "candidates"`), of the best of the candidates (which nothing can pick without a
registration), the default's `sigma_m` (metres), and how far the candidates lie from their median, in footprints (over
`fallback.SPREAD_FOOTPRINTS` the default keeps the model's placement).
Flights: `<name>-split` (../shared/data/<name>/train.csv, test.csv) or a `bench_robustness.py` scenario.
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import bench_robustness as robustness  # noqa: E402

from skyloc.confidence import candidate_places  # noqa: E402
from skyloc.config import Config  # noqa: E402
from skyloc.descriptor import normalise  # noqa: E402
from skyloc.describe import make_describer  # noqa: E402
from skyloc.hint import Hint  # noqa: E402
from skyloc.io.sources import read_manifest  # noqa: E402
from skyloc.learner import learn  # noqa: E402
from skyloc.localiser import Localiser  # noqa: E402
from skyloc.errors import SkylocError  # noqa: E402
from skyloc.registration import features, register  # noqa: E402
from skyloc.search import prepare, verify  # noqa: E402


def flights(name: str, work: Path):
    if name.endswith("-split"):
        folder = robustness.DATA / name[: -len("-split")]
        return read_manifest(folder / "train.csv"), read_manifest(folder / "test.csv")
    scenario = robustness.build(name, work)
    return scenario.train, scenario.test


def learnt(name: str, work: Path, config: Config, describer) -> tuple:
    """Flight `name`'s training and test parts, its training part learnt into a map under `work`, and that map's
    localiser."""
    train, test = flights(name, work)
    folder = work / f"map-{name.replace(':', '-')}"
    learn(train, folder, config, describer, progress=False)
    return train, test, Localiser(folder, describer)


def hints(flight) -> dict[str, tuple[float, float, float]]:
    """The flight's `yaw_deg`, `roll_deg` and `pitch_deg` columns (the simulator's), by resolved frame path, as
    `skyloc evaluate` hints them; empty where it has none."""
    with open(flight.source, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or "yaw_deg" not in rows[0]:
        return {}
    folder = Path(flight.source).parent
    return {str((folder / r["file"]).resolve()): tuple(float(r.get(k) or "nan") for k in ("yaw_deg", "roll_deg",
                                                                                        "pitch_deg")) for r in rows}


class Retries:
    """Switches the dense retry and the neighbours off and on, and records which candidate list registered."""

    def __init__(self) -> None:
        self.on, self.found = True, ""
        stages, neighbours, run = verify.Verifier._stages, verify.Verifier.neighbours, verify.Verifier._register
        verify.Verifier._stages = lambda v, *a, **k: [s for s in stages(v, *a, **k) if self.on or not s.dense]
        verify.Verifier.neighbours = lambda v, *a, **k: neighbours(v, *a, **k) if self.on else []

        def register_(v, candidates, query_for, registrar, second, placed, *a, **k):
            before = len(placed)
            run(v, candidates, query_for, registrar, second, placed, *a, **k)
            if len(placed) > before and not self.found:
                self.found = self.kind(v, placed[before][0])
        verify.Verifier._register = register_
        self.kind = lambda v, c: ""

    def expect(self, verifier: verify.Verifier, feature: np.ndarray) -> None:
        """Name the lists the next verification's candidates come from."""
        first = {(c.submap, c.frame) for c in verifier.candidates(feature)}
        beside = {(c.submap, c.frame) for c in neighbours_of(verifier, feature)}
        self.found = ""
        self.kind = lambda v, c: ("candidates" if (c.submap, c.frame) in first else
                                  "neighbours" if (c.submap, c.frame) in beside else "wider")


NEIGHBOURS = verify.Verifier.neighbours  # the real one (`Retries` wraps it)


def neighbours_of(verifier: verify.Verifier, feature: np.ndarray) -> list[verify.Candidate]:
    return NEIGHBOURS(verifier, verifier.candidates(feature), feature)


def own_rejection(registrar: register.Registrar, query: register.Keypoints, reference: register.Keypoints) -> tuple[int, str]:
    """The most RANSAC inliers of the query's own keypoints on a training frame and why the registration fails
    (`ok` where it does not)."""
    if registrar.register(query, reference) is not None:
        return 0, "ok"
    pa, pb = registrar._matches(query, reference, registrar.methods[0])
    if len(pa) < 4:
        return 0, f"<{register.MIN_INLIERS}"
    M, inliers = cv2.estimateAffinePartial2D(pa, pb, method=cv2.RANSAC, ransacReprojThreshold=3.0)
    if M is None:
        return 0, f"<{register.MIN_INLIERS}"
    n, scale = int(inliers.sum()), float(np.sqrt(abs(np.linalg.det(M[:2, :2]))))
    return n, f"<{register.MIN_INLIERS}" if n < register.MIN_INLIERS else "scale" if not (
        register.SCALE_RANGE[0] <= scale <= register.SCALE_RANGE[1]) else "other"


XFEAT_TURN_STEP_DEG = 15.0  # the query turned by every multiple of this (XFeat matches within about ±20°)


def xfeat_most(image: np.ndarray, near: list[np.ndarray], n: int) -> int | None:
    """The most RANSAC inliers (mutual XFeat matches, 3 px similarity) of the query, turned every XFEAT_TURN_STEP_DEG,
    on any of the training images `near`; None where XFeat is not installed."""
    if not near:
        return 0
    try:
        xfeat = features.get("xfeat")
        registrar = register.Registrar("xfeat", n)
        trained = [xfeat.detect(registrar.grey(t), n) for t in near]
    except SkylocError:
        return None
    grey = registrar.grey(image)
    h, w = grey.shape
    most = 0
    for turn in np.arange(0.0, 360.0, XFEAT_TURN_STEP_DEG):
        warp = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), -turn, 1.0)
        xy, descriptors = xfeat.detect(cv2.warpAffine(grey, warp, (w, h)), n)
        for train_xy, train_descriptors in trained:
            pairs = xfeat.match(descriptors, train_descriptors, "mutual")
            if len(pairs) < 4:
                continue
            M, inliers = cv2.estimateAffinePartial2D(xy[pairs[:, 0]], train_xy[pairs[:, 1]], method=cv2.RANSAC,
                                                     ransacReprojThreshold=3.0)
            most = max(most, 0 if M is None else int(inliers.sum()))
    return most


def ranked_frames(v: verify.Verifier, feature: np.ndarray, truth: np.ndarray) -> tuple[list, np.ndarray, np.ndarray]:
    """Every training frame of the verifier as (sub-map, index), its tag's distance from the truth (m) and the
    query's CNN rank of it (0: the most alike, at its best learnt rotation)."""
    frames = [(s, i) for s, f in v.frames.items() for i in range(len(f.track))]
    tags = np.array([v.frames[s].track[i, :2] for s, i in frames])
    q = normalise(feature)
    similarity = np.array([(v.frames[s].features[i::len(v.frames[s].track)] @ q).max() for s, i in frames])
    return frames, np.linalg.norm(tags - truth, axis=1), np.argsort(np.argsort(-similarity))


def diagnose(localiser: Localiser, image: np.ndarray, feature: np.ndarray, truth: np.ndarray) -> tuple:
    """(nearest m, CNN rank and dense inliers of the best frame the dense query registers to within a footprint, the
    query's own most inliers there and what rejects them, and the footprint)."""
    v = localiser.verifier
    frames, gaps, rank = ranked_frames(v, feature, truth)
    _, footprint = candidate_places(v, [verify.Candidate(s, i, 0.0) for s, i in frames])
    dense = register.Registrar(v.registrar.method, v.dense_features, v.registrar.matching, v.registrar.model)
    query_dense = dense.detect(prepare.stretched(image), first_only=True)
    query_own = v.registrar.detect(image, first_only=True)
    best_rank, most, own = -1, 0, (0, "-")
    for k in np.flatnonzero(gaps <= footprint):
        s, i = frames[k]
        reference = v.frames[s].keypoints[i]
        r = v.registrar.register(query_dense, reference)
        if r is not None:
            best_rank, most = min(best_rank, rank[k]) if best_rank >= 0 else rank[k], max(most, r.inliers)
        n, why = own_rejection(v.registrar, query_own, reference)
        if why == "ok" or n > own[0] and own[1] != "ok":
            own = (n, why)
    return gaps.min(), best_rank, most, own, footprint


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--flights", default="brighton-split,seneca-split,seneca-lines,brighton-line2")
    args = parser.parse_args()
    config = Config()
    config.estimator.fallback = "model"  # the placement compared with the candidates
    describer = make_describer(config.descriptor)
    retries = Retries()
    diagnosed, fallen = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.flights.split(","):
            train, test, localiser = learnt(name, Path(tmp), config, describer)
            anchor, known = localiser.manifest.anchor, hints(test)
            localiser.config.estimator.fallback = "candidates"  # the default's, before and now
            for frame in test.frames:
                yaw, roll, pitch = known.get(str(frame.path.resolve()), (float("nan"),) * 3)
                hint = Hint(frame.alt, yaw, roll_deg=roll, pitch_deg=pitch)
                truth = anchor.to_enu(frame.lat, frame.lon, frame.alt)[:2]
                image = describer.load(frame.path, config.estimator.refine_image_px)
                feature = describer.describe(image).feature
                retries.on = False
                before = localiser.localise(image, hint=hint)
                retries.on = True
                retries.expect(localiser.verifier, feature)
                now = localiser.localise(image, hint=hint)
                if not before.refined:
                    nearest, rank, dense, own, footprint = diagnose(localiser, image, feature, truth)
                    near = [describer.load(f.path, config.estimator.refine_image_px) for f in train.frames
                            if np.linalg.norm(anchor.to_enu(f.lat, f.lon, f.alt)[:2] - truth) <= footprint]
                    learned = xfeat_most(image, near, config.estimator.refine_features)
                    diagnosed.append((name, frame.path.name, nearest, rank, dense, own, learned,
                                      np.linalg.norm(before.enu[:2] - truth),
                                      np.linalg.norm(now.enu[:2] - truth) if now.refined else None, retries.found))
                if now.refined:
                    continue
                localiser.config.estimator.fallback = "model"
                model = localiser.localise(image, hint=hint)
                localiser.config.estimator.fallback = "candidates"
                points, footprint = candidate_places(localiser.verifier, localiser.verifier.candidates(feature))
                median = np.median(points, axis=0)
                gaps = np.linalg.norm(points - truth, axis=1)
                fallen.append((name, frame.path.name, np.linalg.norm(model.enu[:2] - truth), gaps[0],
                               np.linalg.norm(median - truth), gaps.min(), now.sigma_m,
                               np.median(np.linalg.norm(points - median, axis=1)) / footprint))
                print(f"  {name} {frame.path.name}", flush=True)
    print(f"\nunregistered without the dense retry and the neighbours:\n{'flight':<18}{'frame':<16}{'nearest':>8}"
          f"{'rank':>6}{'dense':>7}{'own':>11}{'xfeat':>7}{'before':>8}{'now':>7}  found")
    for name, file, nearest, rank, dense, own, learned, before, now, found in diagnosed:
        print(f"{name:<18}{file:<16}{nearest:8.1f}{rank if rank >= 0 else '-':>6}{dense:7d}{f'{own[0]} {own[1]}':>11}"
              f"{'-' if learned is None else learned:>7}{before:8.1f}{'-' if now is None else f'{now:.1f}':>7}"
              f"  {found or '-'}")
    print(f"\nunregistered with the defaults:\n{'flight':<18}{'frame':<16}{'model':>7}{'top':>7}{'median':>8}{'best':>7}"
          f"{'sigma_m':>9}{'spread':>8}")
    for name, file, *errors in fallen:
        print(f"{name:<18}{file:<16}" + "".join(f"{e:{w}.1f}" for e, w in zip(errors, (7, 7, 8, 7, 9, 8))))


if __name__ == "__main__":
    main()
