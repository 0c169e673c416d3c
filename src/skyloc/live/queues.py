"""The live loop's queues: bounded, and when full they drop the oldest learning frame, never the newest.

Overload (`speed = "realtime"`): when the input queue is full the oldest learning frame in it is dropped, else
the oldest localisation frame; when the learning queue is full its oldest frame is dropped. Every drop is
counted. With `block` (`speed = "max"`) nothing is dropped: the producer waits.
"""

from __future__ import annotations

import collections
import threading
from dataclasses import dataclass
from typing import Any

from skyloc.io.source import LiveFrame
from skyloc.live.gps import Transition


@dataclass
class Queued:
    frame: LiveFrame
    good: bool  # GPS state at this frame
    transition: Transition | None
    read_at: float  # monotonic seconds when the reader got it
    aircraft: Any = None  # what the autopilot said then (`skyloc.live.hints.Reading`), for the frame's hint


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
