"""The localisation step: one frame without GPS through the sequence filter, timed stage by stage.

Any frame goes through without stopping the flight: one that does not register (NaN heading), one outside the
map (flagged, and no fix claimed by the stream), one whose estimate is not finite (the filter keeps its state:
the frame counts as rejected), and a filter restart (counted: the track jumped, ExtNav's reset_counter).
"""

from __future__ import annotations

import dataclasses
import math
import time as clock
from dataclasses import dataclass, field

import numpy as np

from skyloc.describe import Describer
from skyloc.errors import SkylocError
from skyloc.hint import Hint
from skyloc.io.source import LiveFrame
from skyloc.search.sequence import Filtered, SequenceFilter


@dataclass
class Localised:
    filtered: Filtered
    row: dict[str, object]  # the positions.csv fields of the estimate
    stage_ms: dict[str, float] = field(default_factory=dict)  # load, describe, search, refine, estimate, filter
    restarted: bool = False  # the filter restarted on this vision fix


def localise(filter: SequenceFilter, describer: Describer, frame: LiveFrame, longer_side: int,
             hint: Hint | None = None) -> Localised:
    """Localise `frame` with what the aircraft knows of it (`hint`); SkylocError when its image cannot be read."""
    t0 = clock.perf_counter()
    image = frame.image if frame.image is not None else describer.load(frame.path, longer_side)
    load_ms = (clock.perf_counter() - t0) * 1e3
    before = (filter.x, filter.P, filter.t, filter.t_accepted, filter.rejections)
    t1 = clock.perf_counter()
    result = filter.localise(image, frame.time, hint)
    raw = result.raw
    filter_ms = (clock.perf_counter() - t1) * 1e3 - raw.ms["total"]
    if not np.all(np.isfinite(filter.x)):  # a broken estimate must not poison the track: keep the state
        filter.x, filter.P, filter.t, filter.t_accepted, filter.rejections = before
        if filter.x is None:
            raise SkylocError(f"{frame.name}: no finite position")
        lat, lon, alt = filter.localiser.manifest.anchor.to_geodetic(filter.x[:3])
        estimate = dataclasses.replace(raw, enu=filter.x[:3].copy(), lat=float(lat), lon=float(lon),
                                       alt=float(alt), confidence=0.0)
        result = Filtered(estimate, raw, float(np.sqrt(filter.P[0, 0] + filter.P[1, 1])), True)
    restarted = (before[0] is not None and before[4] >= filter.config.reset_after - 1 and filter.rejections == 0
                 and not result.rejected and np.all(filter.x[3:] == 0.0))
    e = result.estimate
    row = dict(lat=e.lat, lon=e.lon, alt=e.alt, east=e.enu[0], north=e.enu[1], up=e.enu[2], submap=e.submap,
               confidence=round(e.confidence, 3) if math.isfinite(e.confidence) else 0.0,
               outside_map=e.outside_map, ms=round(load_ms + raw.ms["total"], 2))
    stages = {"load": load_ms, **{k: raw.ms[k] for k in ("describe", "search", "refine", "estimate")},
              "filter": filter_ms}
    return Localised(result, row, stages, bool(restarted))
