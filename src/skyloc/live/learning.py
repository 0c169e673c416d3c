"""The learning worker: a thread that describes learning frames and closes sub-maps (`Learner`).

It takes `(Queued, image)` items, or `CLOSE` (GPS was lost: close the open sub-map, in cells every cell with
frames pending, so the ground just flown is usable), from the learning queue; each closed sub-map record goes
to `closed` with the moment its last frame was read, for the main thread to add to its localiser. It runs
`LEARN_NICE` nicer than the rest (Linux: a thread has its own nice), so localising comes first. Learning frames
nearer the last learnt one than `submap.min_spacing_m` are not learnt, and counted by the learner.
"""

from __future__ import annotations

import contextlib
import os
import queue
import threading
import time as clock
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

from skyloc.config import Config
from skyloc.describe import Describer
from skyloc.errors import SkylocError
from skyloc.flight import Frame
from skyloc.learner import Learner
from skyloc.live.queues import FrameQueue

CLOSE = "close"  # learning-queue marker: GPS was lost, close the open sub-map now
LEARN_NICE = 5  # the learning thread runs this much nicer than the rest


class LearningWorker:
    def __init__(self, map_dir: Path, config: Config, describer: Describer, source, learning: FrameQueue,
                 closed: queue.Queue, longer_side: int, report, fail: Callable[[BaseException], None]) -> None:
        self.map_dir, self.config, self.describer, self.source = map_dir, config, describer, source
        self.learning, self.closed, self.longer_side = learning, closed, longer_side
        self.report, self.fail = report, fail
        self.learner: Learner | None = None
        self.last_learnt: tuple[float, float, float] | None = None  # resuming: where learning left off

    def run(self) -> None:
        handed = 0  # sub-maps handed to the main thread
        with contextlib.suppress(OSError, AttributeError):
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
            self.fail(exc)
            self.learning.close()  # nobody takes from it any more: never block on it

    def _learn_one(self, item) -> int:
        """Learn one frame (or close what is open); the number of sub-maps written and handed on."""
        if item == CLOSE:
            records = self.learner.close() if self.learner else []
            for record in records:
                self.closed.put((record, clock.monotonic()))
            return len(records)
        q, image = item
        fix = q.frame.fix
        frame = Frame(Path(q.frame.name), fix.lat, fix.lon, fix.alt, q.frame.time)
        if self.learner is None:
            self.learner = Learner(self.map_dir, self.config, self.describer, frame, self.source.altitude_datum)
            if self.last_learnt is not None:  # resuming: frames too close to the last learnt one stay unlearnt
                self.learner.last_learnt = self.learner.anchor.to_enu(*self.last_learnt)
        if not self.learner.wants(frame):  # counted by the learner
            return 0
        if image is None:
            try:
                image = self.describer.load(q.frame.path, self.longer_side)
            except SkylocError as exc:
                self.report.unreadable.append((q.frame.name, str(exc)))
                return 0
        record = self.learner.add(frame, image)
        self.report.learnt += 1
        if record:
            self.closed.put((record, q.read_at))
        return int(record is not None)
