"""Which training frames register with no neighbour of their sub-map, and what they would register with instead?

    PYTHONPATH=src .venv/bin/python benchmarks/lone_frames.py TRAIN.csv [--config C]

Learns the flight (along the track) into a temporary map, recording each sub-map's frames, keypoints and
registrations as it closes. Then, per frame with no registration in its sub-map (the frames that get a level prior
pose or none, `registration.posefit.with_priors`), it registers the frame with every other frame of its sub-map
and of the sub-maps just before and after. It prints:
- the distance to the frames before it;
- each frame it registers with: `own`, `prev` or `next`, then its index, `*` where the learner tried it, the
  distance and the inliers;
- a tally.
docs/registration.md, "Eighth round: the frames left level".
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from skyloc import learner
from skyloc.configure import load_config
from skyloc.describe import make_describer
from skyloc.io.sources import read_manifest


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("train", type=Path)
    parser.add_argument("--config", type=Path)
    args = parser.parse_args()
    config = load_config(args.config)
    closed, registrars = [], []
    write, init = learner.Learner._write, learner.Learner.__init__

    def recording_write(self, group, cell=None):
        closed.append(([f.name for f in group.frames], np.array([f.enu for f in group.frames]),
                       [f.keypoints for f in group.frames], set(group.offsets)))
        return write(self, group, cell)

    def recording_init(self, *a, **k):
        init(self, *a, **k)
        registrars.append(self._registrar)

    learner.Learner._write, learner.Learner.__init__ = recording_write, recording_init
    with tempfile.TemporaryDirectory() as folder:
        learner.learn(read_manifest(args.train), Path(folder) / "map", config, make_describer(config.descriptor),
                      progress=False)
    registrar = registrars[0]
    found = {"own": 0, "prev": 0, "next": 0}
    lone, reached, before = 0, 0, []
    for g, (names, enu, keypoints, pairs) in enumerate(closed):
        for k in range(len(names)):
            if any(k in key for key in pairs):
                continue
            lone += 1
            hits = []
            for where, s in (("prev", g - 1), ("own", g), ("next", g + 1)):
                if not 0 <= s < len(closed):
                    continue
                kinds = set()
                for i in range(len(closed[s][0])):
                    if s == g and i == k:
                        continue
                    r = registrar.register(keypoints[k], closed[s][2][i])
                    if r is not None:
                        tried = "*" if s == g and abs(i - k) <= learner.REFINE_REACH else ""
                        distance = np.linalg.norm(closed[s][1][i, :2] - enu[k, :2])
                        hits.append(f"{where}{i}{tried}:{distance:.0f}m/{len(r.query_xy)}")
                        kinds.add(where)
                for where in kinds:
                    found[where] += 1
            reached += bool(hits)
            steps = [np.linalg.norm(enu[k, :2] - enu[k - i, :2]) for i in (1, 2) if k - i >= 0]
            if steps:
                before.append(steps[0])
            print(f"sub-map {g} frame {k} {names[k]}: before {', '.join(f'{s:.0f}' for s in steps) or '-'} m | "
                  + (" ".join(hits) or "none"))
    print(f"{lone} frames with no registration in their sub-map (of {sum(len(c[0]) for c in closed)}); the frame "
          f"before them a median {np.median(before):.0f} m away (min {np.min(before):.0f} m); register with a frame "
          f"of their own sub-map {found['own']}, of the one before {found['prev']}, after {found['next']}; "
          f"with none {lone - reached}")


if __name__ == "__main__":
    main()
