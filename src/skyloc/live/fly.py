"""The live loop: one source of frames; learn while GPS is good, localise on vision while it is lost.

`_Flight` only wires the parts, each its own module, data flowing one way:
- the reader thread (here) paces the source, decides the GPS state of each frame (`skyloc.live.gps`: loss and
  regain) and queues it (`skyloc.live.queues`: bounded, dropping the oldest learning frame when overloaded);
- the main thread (here) takes frames in order: a frame with good GPS is written out (its position is the
  GPS's), puts the sequence filter on its fix and goes to the learning worker (`skyloc.live.learning`); a frame
  without is localised at once (`skyloc.live.localise`, through `skyloc.search.sequence`) and written out; each
  closed sub-map the worker hands back joins the `Localiser` between two frames. Localisation never waits for
  training (with `speed = "max"` it does, to replay as if the computer kept up). When GPS is lost the open
  sub-map is closed at once, so the ground just flown is usable.
- the outputs: positions.csv and track.geojson a row per frame (`skyloc.live.outputs`); after each frame the
  filter's state goes to the stream and on to the autopilot routes (`skyloc.live.routes`).

Restart after a crash: the map holds every sub-map that had closed (`mapstore` writes atomically), and the
rows already in positions.csv are not redone (frames learnt into a sub-map, frames left out of a closed one as
too close, and localised frames, are skipped; learning frames of the sub-map that was still open are learnt again).

What the main thread spends besides localising is timed and kept small: a sub-map joining the localiser
(`Localiser.add_submap`, incremental) and the GeoJSON's rebuilding (`outputs.Written`).
"""

from __future__ import annotations

import array
import contextlib
import copy
import gc
import math
import queue
import sys
import threading
import time as clock
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import threadpoolctl

from skyloc import mapstore
from skyloc.config import Config
from skyloc.describe import Describer
from skyloc.errors import SkylocError
from skyloc.estimators import make_estimator
from skyloc.flight import Anchor
from skyloc.io.source import Source, paced, with_gps_loss
from skyloc.live.gps import GpsConfig, GpsState
from skyloc.live.hints import HintConfig, Hints
from skyloc.live.learning import CLOSE, LearningWorker
from skyloc.live.localise import localise
from skyloc.live.mavlink import MavlinkConfig
from skyloc.live.outputs import Written
from skyloc.live.queues import FrameQueue, Queued
from skyloc.live.report import FlyReport
from skyloc.live.routes import Autopilot, open_autopilot
from skyloc.live.stream import Snapshot
from skyloc.localiser import Localiser
from skyloc.search.sequence import FilterConfig, SequenceFilter


@dataclass
class FlyOptions:
    speed: str = "max"  # "realtime" (the recording's pace, drops when overloaded) or "max"
    gps_loss: tuple[float, float | None] | None = None  # cut GPS from T0 to T1 seconds after the first frame
    gps: GpsConfig = field(default_factory=GpsConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    input_queue: int = 4
    learn_queue: int = 64
    mavlink: MavlinkConfig | None = None  # the autopilot link (url "" for none) and its routes, the stream's rules
    nmea: str | None = None  # NMEA out: tcp:HOST:PORT, udp:HOST:PORT or a serial DEVICE[,BAUD]
    hints: HintConfig = field(default_factory=HintConfig)  # each localised frame's altitude and heading
    status: bool = True  # the one-line live status on stderr
    radius_m: float | None = None  # open the map by area around the filter's position (None: the map's setting)
    geojson_every_s: float = 2.0  # rewrite track.geojson at most this often,
    geojson_share: float = 0.02  # and no more often than keeps its rebuilding to this share of the time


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
        learn_describer = describer or self._single_threaded(self.config)
        self.localiser = self._localiser() if manifest and manifest.submaps else None
        self.learnt_names = {n for r in manifest.submaps for n in r.frames} if manifest else set()
        # the filter follows GPS from the start (the stream predicts from it); it localises once a map exists
        self.filter = SequenceFilter(self.localiser, options.filter)
        self.longer_side = self.config.estimator.refine_image_px if self.config.estimator.refine else 0
        self.report = FlyReport(out)
        self.block = options.speed == "max"
        self.input = FrameQueue(options.input_queue, self.block)
        self.learning = FrameQueue(options.learn_queue, self.block)
        self.closed: queue.Queue = queue.Queue()
        self.failure: BaseException | None = None
        self.worker = LearningWorker(map_dir, self.config, learn_describer, source, self.learning, self.closed,
                                     self.longer_side, self.report, self._fail)
        self.gps = GpsState(options.gps)
        self.autopilot = Autopilot()
        self.hints = Hints(options.hints)

    @staticmethod
    def _single_threaded(config: Config) -> Describer:
        from skyloc.backbones import make_backbone

        d = config.descriptor
        backbone = make_backbone(d.backbone, Path(d.weights) if d.weights else None, d.runtime, d.input_size, threads=1)
        return Describer(backbone, tuple(d.histogram_bins))

    def _fail(self, exc: BaseException) -> None:
        self.failure = exc

    def _read(self) -> None:
        """The reader thread: pace the source, decide each frame's GPS state, queue it."""
        try:
            frames = self.source.frames()
            if self.options.gps_loss is not None:
                frames = with_gps_loss(frames, *self.options.gps_loss)
            for frame in paced(frames, self.options.speed):
                before = len(self.gps.transitions)
                good = self.gps.update(frame.time, frame.fix)
                transition = self.gps.transitions[-1] if len(self.gps.transitions) > before else None
                self.input.put(Queued(frame, good, transition, clock.monotonic(), self.hints.read()), learning=good)
        except BaseException as exc:  # handed to the main thread
            self.failure = exc
        finally:
            self.input.close()

    # --- main thread --------------------------------------------------------------------------

    def run(self) -> FlyReport:
        self.out.mkdir(parents=True, exist_ok=True)
        self._gc_started = clock.perf_counter()
        # what is loaded by now (the libraries, the backbone, the map) lives as long as the flight: frozen out of the
        # cyclic collector, whose full collections over it (~240,000 objects) stopped every thread for 150-250 ms
        gc.collect()
        gc.freeze()
        # BLAS single-threaded too: a gemv over the map's features took 10 ms with threads spinning, 1.4 ms without
        gc.callbacks.append(self._gc_timer)
        try:
            return self._run()
        finally:
            gc.unfreeze()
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
            self.written = Written(self.out, self.options.geojson_every_s, self.options.geojson_share)
            self.done: set[str] = set()
            # frames of this output learnt into the map up to this time: a learning frame done before it and not
            # in the map was left out as too close (not to be learnt again)
            self.learnt_until = -math.inf
            for row in self.written.csv.take_earlier():
                self.written.track.add(row)
                self.done.add(row["file"])
                if row["state"] == "learn" and Path(row["file"]).name in self.learnt_names \
                        and float(row["time"]) > self.learnt_until:
                    self.learnt_until = float(row["time"])
                    self.worker.last_learnt = (float(row["lat"]), float(row["lon"]), float(row["alt"]))
                if row["state"] == "learn":
                    self.hints.learn(float(row["alt"]))
            reader = threading.Thread(target=self._read, name="skyloc-reader", daemon=True)
            worker = threading.Thread(target=self.worker.run, name="skyloc-learner", daemon=True)
            start = clock.monotonic()
            self._last_status = 0.0
            try:
                self.autopilot = open_autopilot(self.options.mavlink, self.options.nmea, self.source, self.hints)
                reader.start()
                worker.start()
                while True:
                    self._take_submaps()
                    q, ok = self.input.get(0.05)
                    if self.failure:
                        raise self.failure
                    stream = self.autopilot.stream
                    if stream is not None and stream.failure:
                        raise stream.failure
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
                self.autopilot.close(self.report)
                self.written.close()
            self.written.write_track()
        r = self.report
        r.wall_s = clock.monotonic() - start
        r.drops = {k: self.input.drops[k] + self.learning.drops[k] for k in ("learn", "localise")}
        r.transitions = self.gps.transitions
        r.hints = dict(self.hints.used)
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
                self.filter.localiser = self.localiser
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
                return self._localiser()
        return self._localiser()

    def _localiser(self) -> Localiser:
        return Localiser(self.map_dir, self.describer, radius_m=self.options.radius_m)

    def _publish(self, source: str, read_at: float, **kwargs) -> None:
        """The filter after this frame, to the stream (the autopilot routes predict from it until the next)."""
        if self.autopilot.stream is None:
            return
        ready = self.filter.x is not None and self.anchor is not None
        self.autopilot.stream.update(Snapshot(copy.copy(self.filter) if ready else None, self.anchor,
                                    source if ready else "none", read_at, self.filter.t_accepted,
                                    resets=self.report.restarts, **kwargs))

    def _frame(self, q: Queued) -> None:
        frame, r = q.frame, self.report
        r.frames += 1
        event = ""
        if q.transition:
            event = ("regained: " if q.transition.good else "lost: ") + q.transition.reason
            if not q.transition.good:
                self.learning.put(CLOSE, learning=False)
        learnt = Path(frame.name).name in self.learnt_names  # a map records frames by file name
        if frame.name in self.done and (not q.good or learnt or frame.time <= self.learnt_until):
            r.resumed += 1
            return
        row: dict[str, object] = {"time": frame.time, "file": frame.name, "gps": event}
        truth = frame.truth
        if truth is not None:
            row.update(true_lat=truth.lat, true_lon=truth.lon, true_alt=truth.alt)
        if q.good:
            self._learn_frame(q, row, learnt)
        else:
            self._localise_frame(q, row)

    def _learn_frame(self, q: Queued, row: dict[str, object], learnt: bool) -> None:
        frame, fix = q.frame, q.frame.fix
        if self.anchor is None:
            self.anchor = Anchor(fix.lat, fix.lon, fix.alt)
        enu = self.anchor.to_enu(fix.lat, fix.lon, fix.alt)
        row.update(state="learn", lat=fix.lat, lon=fix.lon, alt=fix.alt, east=enu[0], north=enu[1], up=enu[2],
                   confidence=1.0, outside_map=False)
        self.filter.reset(enu, frame.time)
        self.hints.learn(fix.alt)
        self.hints.altitude.learn(fix.alt)
        self._publish("gps", q.read_at if not self.block else clock.monotonic())
        if not learnt:
            self.learning.put((q, frame.image), learning=True)
        if frame.name not in self.done:
            self._write(row)

    def _localise_frame(self, q: Queued, row: dict[str, object]) -> None:
        frame, r = q.frame, self.report
        row["state"] = "localise"
        started = q.read_at  # realtime: the latency counts the wait in the input queue
        if self.block:  # "max": replay as if the computer kept up with learning (realtime never waits)
            self.learning.wait_idle(lambda: self.failure is not None)
            self._take_submaps()
            started = clock.monotonic()
        if self.localiser is None:
            r.no_map += 1
            self._write(row)
            self._publish("none", started, reason="GPS lost before any sub-map was learnt")
            return
        wait_ms = (clock.monotonic() - started) * 1e3
        hint = self.hints.hint(frame, q.aircraft, self.filter.x[3:5] if self.filter.x is not None else None)
        try:
            done = localise(self.filter, self.describer, frame, self.longer_side, hint)
        except SkylocError as exc:
            r.unreadable.append((frame.name, str(exc)))
            self._publish("vision", started)  # coasting on what the filter had
            return
        e, raw = done.filtered.estimate, done.filtered.raw
        r.restarts += done.restarted
        row.update(done.row)
        if frame.truth is not None:
            truth = frame.truth
            true_enu = self.localiser.manifest.anchor.to_enu(truth.lat, truth.lon, truth.alt)
            row["error_m"] = round(float(np.linalg.norm(e.enu - true_enu)), 3)
            r.errors_m.append(float(row["error_m"]))
            r.raw_errors_m.append(float(np.linalg.norm(raw.enu - true_enu)))
        r.localised += 1
        r.registered += bool(raw.refined)
        r.outside_map += e.outside_map
        self._publish("vision", started, outside_map=bool(e.outside_map),
                      fix_sigma=float(getattr(raw, "sigma_m", math.nan)),
                      heading_deg=float(getattr(e, "heading_deg", math.nan)), vision=True)
        t2 = clock.perf_counter()
        self._write(row)
        r.latency_ms.append((clock.monotonic() - started) * 1e3)
        for stage, ms in (("wait", wait_ms), *done.stage_ms.items()):
            r.stage_ms.setdefault(stage, array.array("d")).append(ms)
        self._stage("write", t2)

    def _write(self, row: dict[str, object]) -> None:
        took = self.written.write(row)
        if took is not None:
            self.report.stage_ms.setdefault("geojson", array.array("d")).append(took)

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
        drops = sum(self.input.drops.values()) + sum(self.learning.drops.values())
        fix = self.autopilot.stream.navfix() if self.autopilot.stream is not None else None
        print("\r" + self.report.status(now - start, len(self.localiser.submaps) if self.localiser else 0,
                                        self.gps.good, len(self.learning), drops, fix), end="", file=sys.stderr)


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
