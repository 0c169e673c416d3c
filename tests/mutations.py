"""Break the method on purpose and list the real-data tests (`pytest -m slow`) that notice.

    PYTHONPATH=$PWD/src .venv/bin/python tests/mutations.py [BREAK ...]      # default: every break

Each break wraps one piece of the method: the position `Localiser.localise` returns, the sub-map search, or
the sub-maps' SVRs. The runner runs `pytest -m slow` once unbroken and once per break, with the break applied
in every Python process of the run (pytest itself and the `skyloc` commands the tests start) through a
`sitecustomize` put first on PYTHONPATH, and prints the tests that failed under each. A break that no test
catches is a hole in the suite.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Callable

import numpy as np

BREAKS = {
    "centre": "every estimate is the centre of the map's training track",
    "first": "every estimate is the map's first training frame",
    "swap": "east and north swapped",
    "offset": "every estimate 10 m east of the method's",
    "random-submap": "the sub-map search returns a random sub-map",
    "svr-nearest": "each SVR replaced by the position of its most similar training frame",
}
ENV = "SKYLOC_MUTATION"
TESTS = Path(__file__).resolve().parent
SITE = f"""import os, sys
if os.environ.get({ENV!r}, "none") != "none":
    sys.path.insert(0, {str(TESTS)!r})
    import mutations
    mutations.apply(os.environ[{ENV!r}])
"""


def _move_estimates(change: Callable) -> None:
    """Wrap Localiser.localise so that its ENU estimate goes through change(localiser, enu)."""
    from skyloc.localiser import Localiser

    real = Localiser.localise

    def localise(self, image):
        estimate = real(self, image)
        estimate.enu = np.asarray(change(self, estimate.enu.copy()), float)
        estimate.lat, estimate.lon, estimate.alt = map(float, self.manifest.anchor.to_geodetic(estimate.enu))
        return estimate

    Localiser.localise = localise


class _NearestFrame:
    """Stands in for a fitted SVR: the position of the most similar of its training frames (cosine)."""

    def __init__(self, features: np.ndarray, positions: np.ndarray) -> None:
        from skyloc.descriptor import normalise

        self.features, self.positions = normalise(features), np.asarray(positions, float)

    def predict(self, features: np.ndarray) -> np.ndarray:
        from skyloc.descriptor import normalise

        return self.positions[np.argmax(normalise(np.atleast_2d(features)) @ self.features.T, axis=1)]


def apply(name: str) -> None:
    """Break the method in this process (see BREAKS)."""
    if name == "centre":
        _move_estimates(lambda loc, enu: np.concatenate([s.track for s in loc.submaps]).mean(0))
    elif name == "first":
        _move_estimates(lambda loc, enu: loc.submaps[0].track[0])
    elif name == "swap":
        _move_estimates(lambda loc, enu: enu[[1, 0, 2]])
    elif name == "offset":
        _move_estimates(lambda loc, enu: enu + np.array([10.0, 0.0, 0.0]))
    elif name == "random-submap":
        from skyloc.search.keyframe import Match, Recogniser

        real_search, rng = Recogniser.search, np.random.default_rng(0)

        def search(self, histogram, feature):
            match = real_search(self, histogram, feature)
            return Match(int(rng.choice(sorted(set(self._owners)))), match.distance)

        Recogniser.search = search
    elif name == "svr-nearest":
        from skyloc.estimators import SvrModel
        from skyloc.localiser import Localiser

        real_init = Localiser.__init__

        def init(self, *args, **kwargs):
            real_init(self, *args, **kwargs)
            for s in self.submaps:
                if isinstance(self.models.get(s.id), SvrModel):
                    self.models[s.id] = _NearestFrame(s.features, s.positions)
            if isinstance(self.global_model, SvrModel):
                self.global_model = _NearestFrame(np.concatenate([s.features for s in self.submaps]),
                                                  np.concatenate([s.positions for s in self.submaps]))

        Localiser.__init__ = init
    else:
        raise ValueError(f"unknown break {name!r} (known: {', '.join(BREAKS)})")


def run_slow_tests(name: str, hook: Path, report: Path) -> tuple[list[str], int]:
    """Run `pytest -m slow` with one break applied everywhere; the failed tests and the number run."""
    path = os.pathsep.join(p for p in (str(hook), os.environ.get("PYTHONPATH", "")) if p)
    env = {**os.environ, ENV: name, "PYTHONPATH": path}
    subprocess.run([sys.executable, "-m", "pytest", "-q", "-m", "slow", "-p", "no:cacheprovider",
                    f"--junitxml={report}"], cwd=TESTS.parent, env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    cases = ET.parse(report).getroot().iter("testcase")
    failed, n = [], 0
    for case in cases:
        n += 1
        if case.find("failure") is not None or case.find("error") is not None:
            failed.append(f"{Path(case.get('classname', '').replace('.', '/')).name}::{case.get('name')}")
    return failed, n


def main(names: list[str]) -> int:
    unknown = [n for n in names if n not in BREAKS]
    if unknown:
        print(f"unknown break(s) {', '.join(unknown)}; known: {', '.join(BREAKS)}", file=sys.stderr)
        return 2
    holes = 0
    with tempfile.TemporaryDirectory() as tmp:
        hook = Path(tmp)
        (hook / "sitecustomize.py").write_text(SITE)
        baseline, n = run_slow_tests("none", hook, hook / "none.xml")
        print(f"unbroken: {n} slow tests, {len(baseline)} failed{': ' + ', '.join(baseline) if baseline else ''}",
              flush=True)
        for name in names or list(BREAKS):
            failed, _ = run_slow_tests(name, hook, hook / f"{name}.xml")
            caught = [t for t in failed if t not in baseline]
            holes += not caught
            print(f"\n{name} ({BREAKS[name]}): {len(caught)} of {n} failed" + "".join(f"\n  {t}" for t in caught),
                  flush=True)
    print(f"\n{holes} break(s) caught by no test" if holes else "\nevery break is caught")
    return 1 if holes else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
