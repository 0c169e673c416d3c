"""A small out-and-back flight for the live tests: east with GPS, back west 5 m to the side (view turned)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from skyloc.config import Config

from conftest import write_line_flight


def out_and_back(folder: Path, length: int = 40, step: float = 10.0) -> Path:
    """flight.csv: `length` frames east then `length` west, a second apart (10 m/s); the turn at t = length s."""
    out = write_line_flight(folder, [step * i for i in range(length)], "out.csv")
    back = write_line_flight(folder, [step * (length - 1 - i) - step / 2 for i in range(length)], "back.csv",
                             westward=True, north=5)
    rows = []
    for path in (out, back):
        with open(path, newline="") as f:
            rows += list(csv.DictReader(f))
    path = folder / "flight.csv"
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["file", "lat", "lon", "alt", "time"])
        w.writeheader()
        for i, r in enumerate(rows):
            w.writerow({**r, "time": f"{1000 + i}"})
    return path


def nearest_training_m(step: float = 10.0) -> float:
    """How far each frame of `out_and_back`'s way home is from the nearest frame learnt on the way out (5 m aside,
    half a step along): what answering the nearest training frame's position scores; 7.1 m at 10 m steps."""
    return math.hypot(5.0, step / 2)


def small_config() -> Config:
    c = Config()
    c.search.method = "cnn"
    c.submap.length_m = 60.0
    return c
