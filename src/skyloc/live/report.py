"""What a flight did: counts, drops, transitions, latencies and errors (`FlyReport`), and its summary."""

from __future__ import annotations

import array
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from skyloc.live.gps import Transition
from skyloc.live.stream import NavFix


@dataclass
class FlyReport:
    out: Path
    frames: int = 0
    learnt: int = 0  # frames learnt (added to a sub-map by the learning thread)
    too_close: int = 0  # learning frames not learnt: nearer the last learnt one than submap.min_spacing_m
    learn_cpu_s: float = 0.0  # CPU time of the learning thread
    localised: int = 0
    registered: int = 0  # of which placed by registration (the rest by the plain search and its estimator)
    no_map: int = 0  # frames without GPS before any sub-map existed
    resumed: int = 0  # frames already done by an earlier run
    unreadable: list[tuple[str, str]] = field(default_factory=list)
    drops: dict[str, int] = field(default_factory=lambda: {"learn": 0, "localise": 0})
    new_submaps: int = 0
    refits: int = 0  # cells: sub-maps refitted on a revisit and taken in again
    submaps: int = 0
    transitions: list[Transition] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)  # per localised frame: read → position written
    learn_lag_s: list[float] = field(default_factory=list)  # per new sub-map: its last frame read → in the localiser
    stage_ms: dict[str, array.array] = field(default_factory=dict)  # per localised frame (8 bytes each): wait (in
    # the input queue), load, describe, search, refine, estimate, filter, write; per event: add_submap, geojson
    errors_m: list[float] = field(default_factory=list)  # filtered, where truth is known
    raw_errors_m: list[float] = field(default_factory=list)  # frame by frame
    outside_map: int = 0
    streamed: int = 0  # fixes streamed to the autopilot routes (each route sends its messages per fix)
    claimed: int = 0  # of which claimed a fix
    restarts: int = 0  # sequence-filter restarts (the track jumped)
    message_latency_ms: list[float] = field(default_factory=list)  # per localised frame: read → first message out
    hints: dict[str, int] = field(default_factory=dict)  # localised frames by where their hint's altitude and
    # heading came from ("altitude GLOBAL_POSITION_INT", "altitude held", "heading track", "heading none", ...)
    wall_s: float = 0.0

    def status(self, elapsed_s: float, submaps: int, gps_good: bool, learning: int, drops: int,
               fix: NavFix | None) -> str:
        """The one-line live status: frames, sub-maps, the GPS state, the learning queue, drops, the last 20
        frames' latency and what the autopilot is told (`fix`: None without a stream)."""
        ms = np.mean(self.latency_ms[-20:]) if self.latency_ms else math.nan
        sent = "" if fix is None else \
            f", autopilot: {'fix' if fix.claimed else 'NO FIX (' + fix.reason + ')'} ±{fix.sigma_h:.0f} m"
        gps = "good" if gps_good else "LOST"
        return (f"fly {elapsed_s:6.1f} s: {self.frames} frames, {submaps} sub-maps, GPS {gps}, "
                f"learning queue {learning}, drops {drops}, {ms:.0f} ms/frame{sent}   ")

    def summary(self) -> str:
        lines = [f"{self.frames} frames in {self.wall_s:.1f} s ({self.frames / max(self.wall_s, 1e-9):.1f} frames/s): "
                 f"{self.learnt} learnt ({self.too_close} too close to learn), {self.localised} localised "
                 f"({self.registered} registered), "
                 f"{self.no_map} without GPS before any sub-map, {self.resumed} done by an earlier run; "
                 f"{self.new_submaps} new sub-maps, {self.refits} refitted ({self.submaps} in the map); "
                 f"drops: {self.drops['learn']} learning, {self.drops['localise']} localisation"]
        if self.latency_ms:
            lines.append(f"localisation latency p50 {np.percentile(self.latency_ms, 50):.1f} ms, "
                         f"p99 {np.percentile(self.latency_ms, 99):.1f} ms")
        if self.message_latency_ms:
            lines.append(f"frame to message latency p50 {np.percentile(self.message_latency_ms, 50):.1f} ms, "
                         f"p99 {np.percentile(self.message_latency_ms, 99):.1f} ms; {self.streamed} fixes streamed, "
                         f"{self.claimed} claimed")
        if self.hints:
            lines.append("hints: " + ", ".join(f"{k} {v}" for k, v in sorted(self.hints.items())))
        for t in self.transitions:
            lines.append(f"GPS {'regained' if t.good else 'lost'} at {t.time:.2f} s: {t.reason}")
        if self.errors_m:
            for name, e in (("filtered", self.errors_m), ("frame by frame", self.raw_errors_m)):
                lines.append(f"error {name}: mean {np.mean(e):.1f} m, median {np.median(e):.1f} m, "
                             f"p90 {np.percentile(e, 90):.1f} m (n = {len(e)})")
        if self.outside_map:
            lines.append(f"{self.outside_map} frames flagged outside the map")
        return "\n".join(lines)
