"""The live loop: one source of frames; learn while GPS is good, localise on vision while it is lost.

Three threads, data flowing one way:
- the reader paces the source, decides the GPS state of each frame (`skyloc.live.gps`) and queues it;
- the main thread takes frames in order: a frame with good GPS is written out (its position is the GPS's),
  puts the sequence filter on its fix and goes to the learning queue; a frame without is localised at once
  (through `skyloc.search.sequence`), written out and sent to the autopilot. (Localising two frames at once on
  two threads was measured no faster: OpenCV already spreads registration over both cores.)
- the learning worker describes learning frames and closes sub-maps (`Learner`); each closed sub-map is handed
  back to the main thread, which adds it to its `Localiser` between two frames (in cells, a refitted cell's
  sub-map replaces the one held). Localisation never waits for training. When GPS is lost the open sub-map
  (in cells: every cell with frames pending) is closed at once, so the ground just flown is usable.

Overload (`speed = "realtime"`): both queues are bounded. When the input queue is full the oldest learning frame
in it is dropped, else the oldest localisation frame, never the newest; when the learning queue is full its
oldest frame is dropped. Every drop is counted. With `speed = "max"` nothing is dropped: the reader waits.

Learning frames nearer the last learnt one than `submap.min_spacing_m` are written out (their position is the
GPS's) but not learnt, and counted (`FlyReport.too_close`): at video rates most frames are near-duplicates.

Restart after a crash: the map holds every sub-map that had closed (`mapstore` writes atomically), and the
rows already in positions.csv are not redone (frames learnt into a sub-map, frames left out of a closed one as
too close, and localised frames, are skipped; learning frames of the sub-map that was still open are learnt again).

What the main thread spends besides localising is timed and kept small: a sub-map joining the localiser
(`Localiser.add_submap`, incremental) and the GeoJSON, rebuilt from a few bytes a frame (`outputs.Track`) at most
every `geojson_every_s` and rarely enough that it takes at most `geojson_share` of the time (its file is written
and fsynced in a thread).
"""

from __future__ import annotations

import array
import collections
import contextlib
import gc
import math
import os
import queue
import sys
import threading
import time as clock
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import threadpoolctl

from skyloc import mapstore
from skyloc.config import Config
from skyloc.describe import Describer
from skyloc.errors import SkylocError
from skyloc.estimators import make_estimator
from skyloc.flight import Anchor, Frame
from skyloc.io.source import LiveFrame, Source, paced, with_gps_loss
from skyloc.learner import Learner
from skyloc.live.gps import GpsConfig, GpsState, Transition
from skyloc.live.mavlink import MavlinkConfig, MavlinkOut, Position
from skyloc.live.outputs import PositionsCsv, Track, write_geojson
from skyloc.localiser import Localiser
from skyloc.search.sequence import FilterConfig, SequenceFilter

_CLOSE = "close"  # learning-queue marker: GPS was lost, close the open sub-map now


LEARN_NICE = 5  # the learning thread runs this much nicer than the rest


@dataclass
class FlyOptions:
    speed: str = "max"  # "realtime" (the recording's pace, drops when overloaded) or "max"
    gps_loss: tuple[float, float | None] | None = None  # cut GPS from T0 to T1 seconds after the first frame
    gps: GpsConfig = field(default_factory=GpsConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    input_queue: int = 4
    learn_queue: int = 64
    mavlink: MavlinkConfig | None = None
    status: bool = True  # the one-line live status on stderr
    geojson_every_s: float = 2.0  # rewrite track.geojson at most this often,
    geojson_share: float = 0.02  # and no more often than keeps its rebuilding to this share of the time


@dataclass
class Queued:
    frame: LiveFrame
    good: bool  # GPS state at this frame
    transition: Transition | None
    read_at: float  # monotonic seconds when the reader got it


class FrameQueue:
    """Bounded FIFO with the overload policy: drop the oldest learning item, else the oldest item."""

    def __init__(self, size: int, block: bool) -> None:
        self.size, self.block = size, block
        self.items: collections.deque = collections.deque()
        self.cond = threading.Condition()
        self.closed = False
        self.drops = {"learn": 0, "localise": 0}
        self.unfinished = 0  # items put and neither dropped nor marked done

    def put(self, item: Any, learning: bool) -> None:
        with self.cond:
            while self.block and len(self.items) >= self.size and not self.closed:
                self.cond.wait(0.1)
            if len(self.items) >= self.size:
                victim = next((i for i, (_, was_learning) in enumerate(self.items) if was_learning), 0)
                self.drops["learn" if self.items[victim][1] else "localise"] += 1
                del self.items[victim]
                self.unfinished -= 1
            self.items.append((item, learning))
            self.unfinished += 1
            self.cond.notify_all()

    def get(self, timeout: float) -> tuple[Any, bool]:
        """(item, True), or (None, False) on timeout or once closed and empty."""
        with self.cond:
            if not self.items and not self.closed:
                self.cond.wait(timeout)
            if not self.items:
                return None, False
            item = self.items.popleft()[0]
            self.cond.notify_all()
            return item, True

    def done(self) -> None:
        """The consumer finished an item it got."""
        with self.cond:
            self.unfinished -= 1
            self.cond.notify_all()

    def wait_idle(self, failed) -> None:
        """Until every item put has been processed (or `failed()`)."""
        with self.cond:
            while self.unfinished > 0 and not failed():
                self.cond.wait(0.1)

    def close(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.notify_all()

    def __len__(self) -> int:
        return len(self.items)


@dataclass
class FlyReport:
    out: Path
    frames: int = 0
    learnt: int = 0  # frames learnt (added to a sub-map by the learning thread)
    too_close: int = 0  # learning frames not learnt: nearer the last learnt one than submap.min_spacing_m
    learn_cpu_s: float = 0.0  # CPU time of the learning thread
    localised: int = 0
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
    mavlink_sent: int = 0
    wall_s: float = 0.0

    def summary(self) -> str:
        lines = [f"{self.frames} frames in {self.wall_s:.1f} s ({self.frames / max(self.wall_s, 1e-9):.1f} frames/s): "
                 f"{self.learnt} learnt ({self.too_close} too close to learn), {self.localised} localised, "
                 f"{self.no_map} without GPS before any sub-map, {self.resumed} done by an earlier run; "
                 f"{self.new_submaps} new sub-maps, {self.refits} refitted ({self.submaps} in the map); "
                 f"drops: {self.drops['learn']} learning, {self.drops['localise']} localisation"]
        if self.latency_ms:
            lines.append(f"localisation latency p50 {np.percentile(self.latency_ms, 50):.1f} ms, "
                         f"p99 {np.percentile(self.latency_ms, 99):.1f} ms")
        for t in self.transitions:
            lines.append(f"GPS {'regained' if t.good else 'lost'} at {t.time:.2f} s: {t.reason}")
        if self.errors_m:
            for name, e in (("filtered", self.errors_m), ("frame by frame", self.raw_errors_m)):
                lines.append(f"error {name}: mean {np.mean(e):.1f} m, median {np.median(e):.1f} m, "
                             f"p90 {np.percentile(e, 90):.1f} m (n = {len(e)})")
        if self.outside_map:
            lines.append(f"{self.outside_map} frames flagged outside the map")
        return "\n".join(lines)


def fly(source: Source, map_dir: Path, out: Path, config: Config, options: FlyOptions | None = None,
        describer: Describer | None = None) -> FlyReport:
    """Fly `source` against the map in `map_dir` (created, or used and appended to), writing to `out`."""
    return _Flight(source, Path(map_dir), Path(out), config, options or FlyOptions(), describer).run()


class _Flight:
    def __init__(self, source: Source, map_dir: Path, out: Path, config: Config, options: FlyOptions,
                 describer: Describer | None) -> None:
        if options.speed not in ("realtime", "max"):
            raise SkylocError(f"speed must be realtime or max, not {options.speed!r}")
        self.source, self.map_dir, self.out, self.options = source, map_dir, out, options
        manifest = mapstore.read_manifest(map_dir) if (map_dir / mapstore.MANIFEST).exists() else None
        self.config = Config.from_dict(manifest.config, where=str(map_dir)) if manifest else config
        self.anchor: Anchor | None = manifest.anchor if manifest else None
        estimator = make_estimator(self.config.estimator)  # new sub-maps join the search as they close: one model each
        if not (estimator.scope == "submap" or (estimator.scope == "continual" and getattr(estimator, "snapshots", 0))):
            raise SkylocError(f"{map_dir}: fly learns estimators with a model per sub-map, not "
                              f"{self.config.estimator.kind!r}")
        # one single-threaded backbone each for localising and learning: on a companion computer's few cores,
        # runtimes spinning several threads per call lose more to contention than they gain (measured 2x slower)
        self.describer = describer or self._single_threaded(self.config)
        self.learn_describer = describer or self._single_threaded(self.config)
        self.localiser = Localiser(map_dir, self.describer) if manifest and manifest.submaps else None
        self.learnt_names = {n for r in manifest.submaps for n in r.frames} if manifest else set()
        self.filter = SequenceFilter(self.localiser, options.filter) if self.localiser else None
        self.longer_side = self.config.estimator.refine_image_px if self.config.estimator.refine else 0
        self.report = FlyReport(out)
        self.block = options.speed == "max"
        self.input = FrameQueue(options.input_queue, self.block)
        self.learning = FrameQueue(options.learn_queue, self.block)
        self.closed: queue.Queue = queue.Queue()
        self.failure: BaseException | None = None
        self.learner: Learner | None = None
        self.gps = GpsState(options.gps)

    @staticmethod
    def _single_threaded(config: Config) -> Describer:
        from skyloc.backbone import make_backbone

        d = config.descriptor
        backbone = make_backbone(d.backbone, Path(d.weights) if d.weights else None, d.runtime, d.input_size, threads=1)
        return Describer(backbone, tuple(d.histogram_bins))

    # --- threads ------------------------------------------------------------------------------

    def _read(self) -> None:
        try:
            frames = self.source.frames()
            if self.options.gps_loss is not None:
                frames = with_gps_loss(frames, *self.options.gps_loss)
            for frame in paced(frames, self.options.speed):
                before = len(self.gps.transitions)
                good = self.gps.update(frame.time, frame.fix)
                transition = self.gps.transitions[-1] if len(self.gps.transitions) > before else None
                self.input.put(Queued(frame, good, transition, clock.monotonic()), learning=good)
        except BaseException as exc:  # handed to the main thread
            self.failure = exc
        finally:
            self.input.close()

    def _learn(self) -> None:
        handed = 0  # sub-maps handed to the main thread
        with contextlib.suppress(OSError, AttributeError):  # Linux: a thread has its own nice; localising comes first
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), os.getpriority(os.PRIO_PROCESS, 0) + LEARN_NICE)
        try:
            while True:
                item, ok = self.learning.get(0.1)
                if not ok:
                    if self.learning.closed:
                        break
                    continue
                try:
                    handed += self._learn_one(item)
                finally:
                    self.learning.done()
            if self.learner is not None:
                self.report.too_close = self.learner.too_close
                self.learner.finish({"source": self.source.description, "frames": self.report.learnt,
                                     "too_close": self.learner.too_close,
                                     "path_length_m": round(self.learner.path_length_m, 3),
                                     "live": True,
                                     "learnt_at": datetime.now(timezone.utc).isoformat(timespec="seconds")})
                for record in self.learner.written[handed:]:
                    self.closed.put((record, clock.monotonic()))
            self.report.learn_cpu_s = clock.thread_time()
        except BaseException as exc:
            self.failure = exc
            self.learning.close()  # nobody takes from it any more: never block on it

    def _learn_one(self, item) -> int:
        """Learn one frame (or close what is open); the number of sub-maps written and handed on."""
        if item == _CLOSE:
            records = self.learner.close() if self.learner else []
            for record in records:
                self.closed.put((record, clock.monotonic()))
            return len(records)
        q, image = item
        fix = q.frame.fix
        frame = Frame(Path(q.frame.name), fix.lat, fix.lon, fix.alt, q.frame.time)
        if self.learner is None:
            self.learner = Learner(self.map_dir, self.config, self.learn_describer, frame, self.source.altitude_datum)
            if self.last_learnt is not None:  # resuming: frames too close to the last learnt one stay unlearnt
                self.learner.last_learnt = self.learner.anchor.to_enu(*self.last_learnt)
        if not self.learner.wants(frame):  # counted by the learner
            return 0
        if image is None:
            try:
                image = self.learn_describer.load(q.frame.path, self.longer_side)
            except SkylocError as exc:
                self.report.unreadable.append((q.frame.name, str(exc)))
                return 0
        record = self.learner.add(frame, image)
        self.report.learnt += 1
        if record:
            self.closed.put((record, q.read_at))
        return int(record is not None)

    # --- main thread --------------------------------------------------------------------------

    def run(self) -> FlyReport:
        self.out.mkdir(parents=True, exist_ok=True)
        self._gc_started = clock.perf_counter()
        # BLAS single-threaded too: a gemv over the map's features took 10 ms with threads spinning, 1.4 ms without
        gc.callbacks.append(self._gc_timer)
        try:
            return self._run()
        finally:
            gc.callbacks.remove(self._gc_timer)

    def _gc_timer(self, phase: str, info: dict) -> None:
        """Time Python's cyclic collections (they stop every thread): stage "gc" in the report."""
        if phase == "start":
            self._gc_started = clock.perf_counter()
        elif info.get("generation", 0) >= 1:  # the young generation's are too many and too quick to count
            self._stage("gc", self._gc_started)

    def _run(self) -> FlyReport:
        with mapstore.locked(self.map_dir), threadpoolctl.threadpool_limits(1):
            for folder in (self.map_dir, self.map_dir / "submaps", self.out):
                remove_temporaries(folder)
            self.csv = PositionsCsv(self.out / "positions.csv")
            self.track = Track()
            self.done: set[str] = set()
            # frames of this output learnt into the map up to this time: a learning frame done before it and not
            # in the map was left out as too close (not to be learnt again)
            self.learnt_until = -math.inf
            self.last_learnt: tuple[float, float, float] | None = None  # its position: where learning resumes
            for row in self.csv.take_earlier():
                self.track.add(row)
                self.done.add(row["file"])
                if row["state"] == "learn" and Path(row["file"]).name in self.learnt_names \
                        and float(row["time"]) > self.learnt_until:
                    self.learnt_until = float(row["time"])
                    self.last_learnt = (float(row["lat"]), float(row["lon"]), float(row["alt"]))
            self.mavlink = (MavlinkOut(self.options.mavlink, self.source.altitude_datum)
                            if self.options.mavlink else None)
            reader = threading.Thread(target=self._read, name="skyloc-reader", daemon=True)
            worker = threading.Thread(target=self._learn, name="skyloc-learner", daemon=True)
            start = clock.monotonic()
            self._last_status = self._last_geojson = 0.0
            self._geojson_every = self.options.geojson_every_s
            self._geojson: threading.Thread | None = None
            reader.start()
            worker.start()
            try:
                while True:
                    self._take_submaps()
                    q, ok = self.input.get(0.05)
                    if self.failure:
                        raise self.failure
                    if not ok:
                        if self.input.closed and not len(self.input):
                            break
                        continue
                    self._frame(q)
                    self._status(start)
                self.learning.close()
                while worker.is_alive():
                    worker.join(0.05)
                    self._take_submaps()
                if self.failure:
                    raise self.failure
                self._take_submaps()
            finally:
                self.learning.close()
                self.input.close()
                self.csv.close()
                if self.mavlink:
                    self.report.mavlink_sent = self.mavlink.sent
                    self.mavlink.close()
                if self._geojson:
                    self._geojson.join()
            write_geojson(self.out / "track.geojson", self.track.geojson())
        r = self.report
        r.wall_s = clock.monotonic() - start
        r.drops = {k: self.input.drops[k] + self.learning.drops[k] for k in ("learn", "localise")}
        r.transitions = self.gps.transitions
        r.submaps = len(self.localiser.submaps) if self.localiser else 0
        if self.options.status:
            print(file=sys.stderr)
        return r

    def _take_submaps(self) -> None:
        """Sub-maps the worker closed since the last frame join the localiser (main thread only)."""
        while True:
            try:
                record, last_read = self.closed.get_nowait()
            except queue.Empty:
                return
            if self.localiser is None:
                self.localiser = self._open_localiser()
                self.filter = SequenceFilter(self.localiser, self.options.filter)
            elif not self.localiser.holds(record):  # new, or a cell's sub-map refitted
                t0 = clock.perf_counter()
                try:
                    self.localiser.add_submap(record)
                except SkylocError:
                    if (self.map_dir / record.file).exists():
                        raise
                    continue  # refitted again since and its file replaced: the newer record follows in the queue
                self._stage("add_submap", t0)
            if record.revision:
                self.report.refits += 1
            else:
                self.report.new_submaps += 1
            self.report.learn_lag_s.append(clock.monotonic() - last_read)

    def _open_localiser(self) -> Localiser:
        """The map as it is now; read again when a cell's sub-map was refitted (its old file deleted) between
        reading the manifest and loading the files (the learner writes while this thread reads)."""
        for _ in range(2):
            with contextlib.suppress(SkylocError):
                return Localiser(self.map_dir, self.describer)
        return Localiser(self.map_dir, self.describer)

    def _frame(self, q: Queued) -> None:
        frame, r = q.frame, self.report
        r.frames += 1
        event = ""
        if q.transition:
            event = ("regained: " if q.transition.good else "lost: ") + q.transition.reason
            if not q.transition.good:
                self.learning.put(_CLOSE, learning=False)
        learnt = Path(frame.name).name in self.learnt_names  # a map records frames by file name
        if frame.name in self.done and (not q.good or learnt or frame.time <= self.learnt_until):
            r.resumed += 1
            return
        row: dict[str, object] = {"time": frame.time, "file": frame.name, "gps": event}
        truth = frame.truth
        if truth is not None:
            row.update(true_lat=truth.lat, true_lon=truth.lon, true_alt=truth.alt)
        if q.good:
            fix = frame.fix
            if self.anchor is None:
                self.anchor = Anchor(fix.lat, fix.lon, fix.alt)
            enu = self.anchor.to_enu(fix.lat, fix.lon, fix.alt)
            row.update(state="learn", lat=fix.lat, lon=fix.lon, alt=fix.alt, east=enu[0], north=enu[1], up=enu[2],
                       confidence=1.0, outside_map=False)
            if self.filter:
                self.filter.reset(enu, frame.time)
            if not learnt:
                self.learning.put((q, frame.image), learning=True)
            if frame.name not in self.done:
                self._write(row)
            return
        row["state"] = "localise"
        started = q.read_at  # realtime: the latency counts the wait in the input queue
        if self.block:  # "max": replay as if the computer kept up with learning (realtime never waits)
            self.learning.wait_idle(lambda: self.failure is not None)
            self._take_submaps()
            started = clock.monotonic()
        if self.localiser is None:
            r.no_map += 1
            self._write(row)
            return
        t0 = clock.perf_counter()
        wait_ms = (clock.monotonic() - started) * 1e3
        try:
            image = frame.image if frame.image is not None else self.describer.load(frame.path, self.longer_side)
        except SkylocError as exc:
            r.unreadable.append((frame.name, str(exc)))
            return
        load_ms = (clock.perf_counter() - t0) * 1e3
        t1 = clock.perf_counter()
        result = self.filter.localise(image, frame.time)
        raw = result.raw
        filter_ms = (clock.perf_counter() - t1) * 1e3 - raw.ms["total"]
        e = result.estimate
        row.update(lat=e.lat, lon=e.lon, alt=e.alt, east=e.enu[0], north=e.enu[1], up=e.enu[2], submap=e.submap,
                   confidence=round(e.confidence, 3), outside_map=e.outside_map,
                   ms=round(load_ms + raw.ms["total"], 2))
        if truth is not None:
            true_enu = self.localiser.manifest.anchor.to_enu(truth.lat, truth.lon, truth.alt)
            row["error_m"] = round(float(np.linalg.norm(e.enu - true_enu)), 3)
            r.errors_m.append(float(row["error_m"]))
            r.raw_errors_m.append(float(np.linalg.norm(raw.enu - true_enu)))
        r.localised += 1
        r.outside_map += e.outside_map
        t2 = clock.perf_counter()
        self._write(row)
        r.latency_ms.append((clock.monotonic() - started) * 1e3)
        for stage, ms in (("wait", wait_ms), ("load", load_ms), *((k, raw.ms[k]) for k in
                          ("describe", "search", "refine", "estimate")), ("filter", filter_ms)):
            r.stage_ms.setdefault(stage, array.array("d")).append(ms)
        self._stage("write", t2)
        if self.mavlink:
            when = frame.time if frame.time > 1e9 else datetime.now(timezone.utc).timestamp()
            sigma_v = self.options.filter.sigma_m / max(e.confidence, self.options.filter.min_confidence)
            self.mavlink.update(Position(when, e.lat, e.lon, e.alt, e.enu, result.sigma_m, sigma_v,
                                         getattr(e, "heading_deg", None)))

    def _write(self, row: dict[str, object]) -> None:
        self.csv.write(row)
        self.track.add(row)
        now = clock.monotonic()
        busy = self._geojson is not None and self._geojson.is_alive()
        if now - self._last_geojson >= self._geojson_every and not busy:
            t0 = clock.perf_counter()
            data = self.track.geojson()
            self._geojson = threading.Thread(target=write_geojson, args=(self.out / "track.geojson", data),
                                             name="skyloc-geojson", daemon=True)  # its fsync is not the frame's
            self._geojson.start()
            took = self._stage("geojson", t0)
            self._last_geojson = now
            self._geojson_every = max(self.options.geojson_every_s, took / 1e3 / self.options.geojson_share)

    def _stage(self, name: str, since: float) -> float:
        """Record the milliseconds of stage `name` since `since` (perf_counter) and return them."""
        ms = (clock.perf_counter() - since) * 1e3
        self.report.stage_ms.setdefault(name, array.array("d")).append(ms)
        return ms

    def _status(self, start: float) -> None:
        now = clock.monotonic()
        if not self.options.status or now - self._last_status < 0.5:
            return
        self._last_status = now
        r = self.report
        ms = np.mean(r.latency_ms[-20:]) if r.latency_ms else math.nan
        drops = sum(self.input.drops.values()) + sum(self.learning.drops.values())
        submaps = len(self.localiser.submaps) if self.localiser else 0
        gps = "good" if self.gps.good else "LOST"
        print(f"\rfly {now - start:6.1f} s: {r.frames} frames, {submaps} sub-maps, GPS {gps}, "
              f"learning queue {len(self.learning)}, drops {drops}, {ms:.0f} ms/frame   ", end="", file=sys.stderr)


def remove_temporaries(folder: Path) -> None:
    """Delete what a killed run left of `mapstore.atomic_write`'s temporary files (never the files themselves)."""
    if folder.is_dir():
        for path in folder.glob(".*.tmp"):
            path.unlink(missing_ok=True)


def parse_gps_loss(text: str) -> tuple[float, float | None]:
    """'T0' or 'T0:T1' (seconds from the start) → (T0, T1 or None)."""
    try:
        parts = [float(p) for p in text.split(":")]
    except ValueError:
        raise SkylocError(f"--gps-loss: expected T0 or T0:T1 in seconds, got {text!r}") from None
    if len(parts) == 1:
        return parts[0], None
    if len(parts) == 2 and parts[1] > parts[0]:
        return parts[0], parts[1]
    raise SkylocError(f"--gps-loss: expected T0 or T0:T1 with T1 > T0, got {text!r}")

