"""Is GPS good right now? Lost on no fix, a fix below 3-D, a stale fix, or a jump faster than the UAV flies.

A flight starts good. Regained only after `regain_fixes` good fixes in a row, each consistent (speed) with the
one before.
Every transition is kept with its time and reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pymap3d

from skyloc.io.source import Fix


@dataclass
class GpsConfig:
    timeout_s: float = 2.0  # a fix older than this (frame time − fix time) is stale
    max_speed_mps: float = 30.0  # a jump faster than this between fixes is implausible
    regain_fixes: int = 3  # good fixes in a row before GPS counts as regained
    min_fix_type: int = 3  # 3-D


@dataclass
class Transition:
    time: float
    good: bool
    reason: str


@dataclass
class GpsState:
    config: GpsConfig = field(default_factory=GpsConfig)
    good: bool = True  # until a first problem: a flight starts on GPS
    transitions: list[Transition] = field(default_factory=list)
    _last: Fix | None = None  # the last fix that passed the checks
    _streak: int = 0

    def update(self, time: float, fix: Fix | None) -> bool:
        """Feed the fix the UAV has at a frame's `time`; return whether GPS is good for this frame."""
        problem = self._problem(time, fix)
        if problem:
            self._streak = 0
            if self.good:
                self._switch(time, False, problem)
            return self.good
        self._last = fix
        self._streak += 1
        if not self.good and self._streak >= self.config.regain_fixes:
            self._switch(time, True, f"{self._streak} good fixes in a row")
        return self.good

    def _problem(self, time: float, fix: Fix | None) -> str:
        c = self.config
        if fix is None:
            return "no fix"
        if fix.fix_type < c.min_fix_type:
            return f"fix type {fix.fix_type} (below 3-D)"
        if time - fix.time > c.timeout_s:
            return f"stale fix ({time - fix.time:.1f} s old)"
        last = self._last
        if last is not None and fix.time > last.time:
            e, n, _ = pymap3d.geodetic2enu(fix.lat, fix.lon, last.alt, last.lat, last.lon, last.alt)
            speed = float(np.hypot(e, n)) / (fix.time - last.time)
            if speed > c.max_speed_mps:
                return f"jump ({speed:.0f} m/s > {c.max_speed_mps:.0f} m/s)"
        return ""

    def _switch(self, time: float, good: bool, reason: str) -> None:
        self.good = good
        self.transitions.append(Transition(time, good, reason))
