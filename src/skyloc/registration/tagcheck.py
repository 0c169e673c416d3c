"""Wrong GPS tags inside a closing sub-map: told by its own registrations, and which frame is wrong by the earlier passes.

A frame whose tag is off (Seneca's IMG_0554, 25 m) corrupts its sub-map's fit, and every query placed on that sub-map
inherits it. Two pieces of evidence, both at hand when the sub-map closes (nothing retrained):

1. *Inside the sub-map* (`contradicted`): every one of the frame's registrations (two or more) contradicts its tag by
   more than `factorfit.GPS_MISFIT` of the baseline, with the factors its partners fit without it. In a chain of
   three where two tags are shifted alike this cannot say which tag is wrong (Seneca's right tag IMG_0553 misfits
   by 0.48 against 0.5).
2. *Against the map's earlier passes* (`TagCheck.residuals`): the frame registered to earlier sub-maps' frames
   flown the same way (heading within `SAME_DEG`: a camera–GPS lag, t15i's 10–12 m on Seneca, cancels) within half
   a footprint of its tag. The earlier frame's tag and factor place it; the residual is that less its own tag. The
   earlier passes **vouch** for a tag when one residual is within the median of the residuals seen so far in the
   flight (the tags' own disagreement between passes, measured as frames arrive: 10 m on Seneca, 1–3 m on the DJI
   and simulated flights). Seneca: IMG_0553 3.1 m (vouched), IMG_0554 25.4 m, IMG_0555 15.4 m.

A frame with both (1) and not vouched by (2), with residuals to judge by, is flagged: the learner drops its
registrations and leaves it unposed (it places no query). Without earlier frames flown the same way nothing is
flagged. `benchmarks/bench_tagcheck.py` prints (2)'s distribution per flight; docs/registration.md, "Wrong GPS tags".

Memory: the check registers a closing frame to earlier frames of the flight, so it needs their keypoints, but only
of the few earlier frames nearby. It keeps the keypoints of the `CACHED_SUBMAPS` sub-maps it used last (without
their upright descriptors, which a registration to them does not read) and reads the others back from their files
when needed (`remember`'s `reload`): the same keypoints, so the same residuals, at a bounded memory
(`benchmarks/bench_learnt_memory.py`).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import replace
from typing import Callable

import numpy as np

from skyloc.registration import factorfit, register

SAME_DEG = 45.0  # earlier frames flown within this of the frame's heading
NEAREST = 4  # at most this many earlier frames (the nearest) are registered per frame: a bounded cost at close
REACH_FOOTPRINTS = 0.5  # ... within this share of the footprint's width of its tag (enough ground in common)
MIN_HISTORY = 10  # residuals needed in the flight before the median vouches for anything
CACHED_SUBMAPS = 8  # earlier sub-maps whose keypoints stay in memory (those used last); others are read back


def misfits(track: np.ndarray, offsets: dict[tuple[int, int], complex], k: int) -> list[float]:
    """How far each of frame k's registrations in its sub-map (over baselines of at least
    `factorfit.PAIR_BASELINE_M`) contradicts its tag, as a share of the baseline, with the factors its partners fit
    without it."""
    ground = track[:, 0] + 1j * track[:, 1]
    partners = [i for (i, j) in offsets if j == k and i != k and abs(ground[k] - ground[i]) >= factorfit.PAIR_BASELINE_M]
    if len(partners) < 2:
        return []
    factors = factorfit.factors_from_pairs(track, {key: z for key, z in offsets.items() if k not in key})
    return [float(abs(factors[i] * offsets[i, k] - (ground[k] - ground[i])) / abs(ground[k] - ground[i]))
            for i in partners if np.isfinite(factors[i])]


def contradicted(track: np.ndarray, offsets: dict[tuple[int, int], complex], k: int) -> bool:
    """Whether every one of frame k's registrations in its sub-map (two or more) contradicts its tag by over
    `factorfit.GPS_MISFIT` of the baseline (`misfits`)."""
    m = misfits(track, offsets, k)
    return len(m) >= 2 and min(m) > factorfit.GPS_MISFIT


class TagCheck:
    """What a learner keeps of the frames it wrote this flight, to check the next sub-maps' tags against: every
    frame's tag, factor, footprint width and heading, and the keypoints of the `capacity` sub-maps used last (None:
    all), the others read back by their `reload` when needed (module docstring)."""

    def __init__(self, registrar: register.Registrar, capacity: int | None = CACHED_SUBMAPS) -> None:
        self.registrar = registrar
        self.capacity = capacity
        self.ground = np.zeros((0, 2))
        self.factors = np.zeros(0, complex)
        self.widths = np.zeros(0)  # each frame's footprint width (metres): |factor| × image width
        self.courses = np.zeros(0)
        self.history: list[float] = []  # every residual measured so far in the flight (metres)
        self.where = np.zeros((0, 2), int)  # per frame: its sub-map (an index into `_reload`), its index there
        self._reload: list[Callable[[], list[register.Keypoints]] | None] = []  # per sub-map remembered
        self._held: OrderedDict[int, list[register.Keypoints]] = OrderedDict()  # sub-map → keypoints, last used last
        self.reads = 0  # sub-maps read back
        self.found: list[tuple[int, int, register.Registration]] = []  # the last `flag`'s: (its frame, earlier, r)

    def keypoints(self, i: int) -> register.Keypoints:
        """Earlier frame i's keypoints (its sub-map's read back where they are not held)."""
        s, k = (int(v) for v in self.where[i])
        if s not in self._held:
            self._held[s] = [_for_check(kp) for kp in self._reload[s]()]
            self.reads += 1
        self._held.move_to_end(s)
        self._evict(s)
        return self._held[s][k]

    def _evict(self, using: int) -> None:
        """Forget the keypoints of the sub-maps used longest ago beyond `capacity` (never `using`'s, nor any that
        cannot be read back)."""
        while self.capacity is not None and len(self._held) > self.capacity:
            oldest = next((s for s in self._held if self._reload[s] is not None and s != using), None)
            if oldest is None:
                return
            del self._held[oldest]

    def residuals(self, enu: np.ndarray, keypoints: register.Keypoints, course: float,
                  found: list[tuple[int, register.Registration]] | None = None) -> list[float]:
        """The frame's residuals against earlier frames flown the same way nearby (metres); each registration
        behind one is appended to `found` as (earlier frame, registration)."""
        if not np.isfinite(course) or not len(self.ground):
            return []
        widths = self.widths[np.isfinite(self.widths)]
        reach = REACH_FOOTPRINTS * float(np.median(widths)) if len(widths) else 0.0
        gap = np.linalg.norm(self.ground - enu[:2], axis=1)
        turn = np.abs(np.angle(np.exp(1j * (self.courses - course))))
        near = np.flatnonzero((gap <= reach) & (turn <= np.radians(SAME_DEG)) & np.isfinite(self.factors))
        out = []
        for i in near[np.argsort(gap[near], kind="stable")][:NEAREST]:
            earlier = self.keypoints(i)
            r = self.registrar.register(keypoints, earlier)
            if r is None or r.inliers < 2 * register.MIN_INLIERS:
                continue
            offset = register.relation(r, keypoints, earlier)[0]  # the frame's centre in the earlier one
            if found is not None:
                found.append((int(i), r))
            out.append(float(abs(complex(*self.ground[i]) + self.factors[i] * offset - complex(*enu[:2]))))
        return out

    def flag(self, track: np.ndarray, offsets: dict[tuple[int, int], complex], keypoints: list[register.Keypoints],
             courses: np.ndarray) -> np.ndarray:
        """Which of a closing sub-map's frames have a wrong tag (module docstring); their residuals join the history."""
        bad = np.zeros(len(track), bool)
        vouch = float(np.median(self.history)) if len(self.history) >= MIN_HISTORY else float("nan")
        measured: list[float] = []
        self.found = []
        for k in range(len(track)):
            found: list[tuple[int, register.Registration]] = []
            residuals = self.residuals(track[k], keypoints[k], float(courses[k]), found)
            self.found += [(k, i, r) for i, r in found]
            measured += residuals
            bad[k] = bool(residuals) and np.isfinite(vouch) and min(residuals) > vouch and contradicted(track, offsets, k)
        self.history += measured
        return bad

    def remember(self, track: np.ndarray, keypoints: list[register.Keypoints], factors: np.ndarray,
                 courses: np.ndarray, reload: Callable[[], list[register.Keypoints]] | None = None) -> None:
        """Keep a written sub-map's frames (their tags, keypoints, fitted factors and headings); `reload` gives its
        keypoints again (from its file), so that they need not stay in memory (None: they do)."""
        s = len(self._reload)
        self._reload.append(reload)
        self._held[s] = [_for_check(k) for k in keypoints]
        self.where = np.vstack([self.where, np.column_stack([np.full(len(track), s), np.arange(len(track))])])
        self.ground = np.vstack([self.ground, track[:, :2]])
        self.factors = np.concatenate([self.factors, factors])
        self.widths = np.concatenate([self.widths, np.abs(factors) * np.array([k.size[0] for k in keypoints])])
        self.courses = np.concatenate([self.courses, courses])
        self._evict(s)


def _for_check(k: register.Keypoints) -> register.Keypoints:
    """Keypoints as a registration to them reads them: without the upright descriptors (a query's, not theirs)."""
    return k if getattr(k, "upright", None) is None else replace(k, upright=None)

