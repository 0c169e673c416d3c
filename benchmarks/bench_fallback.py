"""Where the unregistered frames are placed, against what the search knows: is there a better fallback?

    python benchmarks/bench_fallback.py [--flights brighton-split,seneca-split,seneca-lines,brighton-line2]

Each flight's learnt part is learnt with the defaults but `estimator.fallback = "model"`, and its test part localised as `skyloc evaluate` does (the
manifest's altitude as a hint). For every frame no candidate registers: the error of today's fallback (the searched
sub-map's own model on the CNN feature), of the CNN's top candidate frame's tag, of the candidates' median, and of
the best of the candidates (which nothing can pick without a registration), and the fallback's `sigma_m` (metres); last, how far the candidates lie from their median, in
footprints (over `localiser.SPREAD_FOOTPRINTS` the default keeps the model's placement).
Flights: `<name>-split` (../shared/data/<name>/train.csv, test.csv) or a `bench_robustness.py` scenario.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import bench_robustness as robustness  # noqa: E402

from skyloc.confidence import candidate_places  # noqa: E402
from skyloc.config import Config  # noqa: E402
from skyloc.describe import make_describer  # noqa: E402
from skyloc.hint import Hint  # noqa: E402
from skyloc.io.sources import read_manifest  # noqa: E402
from skyloc.learner import learn  # noqa: E402
from skyloc.localiser import Localiser  # noqa: E402


def flights(name: str, work: Path):
    if name.endswith("-split"):
        folder = robustness.DATA / name[: -len("-split")]
        return read_manifest(folder / "train.csv"), read_manifest(folder / "test.csv")
    scenario = robustness.build(name, work)
    return scenario.train, scenario.test


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--flights", default="brighton-split,seneca-split,seneca-lines,brighton-line2")
    args = parser.parse_args()
    config = Config()
    config.estimator.fallback = "model"  # the placement compared with the candidates
    describer = make_describer(config.descriptor)
    print(f"{'flight':<16}{'frame':<34}{'fallback':>9}{'top':>7}{'median':>8}{'best':>7}{'sigma_m':>9}{'spread':>8}")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.flights.split(","):
            train, test = flights(name, Path(tmp))
            folder = Path(tmp) / f"map-{name.replace(':', '-')}"
            learn(train, folder, config, describer, progress=False)
            localiser = Localiser(folder, describer)
            anchor = localiser.manifest.anchor
            for frame in test.frames:
                estimate = localiser.localise_file(frame.path, Hint(frame.alt))
                if estimate.refined:
                    continue
                truth = anchor.to_enu(frame.lat, frame.lon, frame.alt)[:2]
                feature = describer.describe(describer.load(frame.path, config.estimator.refine_image_px)).feature
                points, footprint = candidate_places(localiser.verifier, localiser.verifier.candidates(feature))
                median = np.median(points, axis=0)
                gaps = np.linalg.norm(points - truth, axis=1)
                errors = (np.linalg.norm(estimate.enu[:2] - truth), gaps[0], np.linalg.norm(median - truth), gaps.min(),
                          estimate.sigma_m, np.median(np.linalg.norm(points - median, axis=1)) / footprint)
                print(f"{name:<16}{frame.path.name:<34}" + "".join(f"{e:{w}.1f}" for e, w in zip(errors, (9, 7, 8, 7, 9, 8))),
                      flush=True)


if __name__ == "__main__":
    main()
