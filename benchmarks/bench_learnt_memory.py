"""What the learner's tag check (`skyloc.registration.tagcheck`) holds and costs while a flight is learnt.

    nice python benchmarks/bench_learnt_memory.py [--flights seneca-split,seneca-lines,callas:base,MANIFEST.csv]

Each flight's learnt part is learnt with the defaults (the check on), as `bench_tagcheck.py` learns it. Printed per
flight:
frames learnt, sub-maps; the keypoints the check holds (MB) at the end and at most, and per frame remembered (kB: a
long `fly` holds that times its frames where nothing is let go); the sub-map files it read back; the check's time at
sub-map close (s, `TagCheck.flag`); and a digest of what it decided (every residual measured and every flag), which
is the same for two runs that decide the same. Run it with `PYTHONPATH` on two trees to compare them.

    nice python benchmarks/bench_learnt_memory.py --residuals 13000

The GPS tags' residuals across the track (`tag_noise_m`, computed once as a map opens,
`skyloc.confidence._tag_residuals`) on a track of that many frames (Seneca's GPS log, 167 fixes, laid end to end
with its tags' own noise): their time (best of 3) and the tag noise they give.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import bench_robustness as robustness  # noqa: E402
from bench_tagcheck import flight, run  # noqa: E402

from skyloc import learner  # noqa: E402
from skyloc.io.sources import read_manifest  # noqa: E402
from skyloc.registration import tagcheck  # noqa: E402


def held_bytes(obj, seen: set[int] | None = None) -> int:
    """Bytes of the numpy arrays reachable from `obj` (lists, tuples, dicts, objects' attributes), each buffer once."""
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    if isinstance(obj, np.ndarray):
        base = obj if obj.base is None else obj.base
        if id(base) in seen and base is not obj:
            return 0
        seen.add(id(base))
        return int(base.nbytes) if isinstance(base, np.ndarray) else int(obj.nbytes)
    if isinstance(obj, dict):
        return sum(held_bytes(v, seen) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(held_bytes(v, seen) for v in obj)
    if hasattr(obj, "__dict__") and not callable(obj):
        return sum(held_bytes(v, seen) for k, v in vars(obj).items() if k != "registrar")
    return 0


class Measured(learner.Learner):
    """The default learner, its tag check timed and weighed at every sub-map close."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.flag_s, self.peak, self.frames_kept, self.flags = 0.0, 0, 0, []
        check = self._tags
        flag, remember = check.flag, check.remember

        def timed_flag(*a, **k):
            t0 = time.perf_counter()
            out = flag(*a, **k)
            self.flag_s += time.perf_counter() - t0
            self.flags.append(np.asarray(out, bool))
            return out

        def weighed_remember(track, *a, **k):
            remember(track, *a, **k)
            self.frames_kept += len(track)
            self.peak = max(self.peak, held_bytes(check))

        check.flag, check.remember = timed_flag, weighed_remember


def residuals(frames: int) -> None:
    """Time the tag residuals on one long track (the frame-by-frame loop they replaced took 1,065 ms at 13,000
    frames, main 14f30de with this command) and the tag noise they give."""
    from skyloc import confidence
    from skyloc.flight import Anchor, flight_enu

    log = read_manifest(robustness.DATA / "seneca" / "gps.csv")
    first = log.frames[0]
    one = flight_enu(log, Anchor(first.lat, first.lon, first.alt))
    copies = -(-frames // len(one))
    track = np.concatenate([one + [0.0, 500.0 * c, 0.0] for c in range(copies)])[:frames]
    best = min(_timed(confidence._tag_residuals, track) for _ in range(3))
    r = confidence._tag_residuals(track)
    print(f"confidence._tag_residuals, {len(track)} frames: {best * 1e3:.1f} ms, {len(r)} residuals, "
          f"tag noise {confidence._noise([r]):.6f} m", flush=True)


def _timed(f, track: np.ndarray) -> float:
    t0 = time.perf_counter()
    f(track)
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--flights", default="seneca-split,seneca-lines,callas:base")
    parser.add_argument("--residuals", type=int, metavar="FRAMES", help="time the tag residuals on this many frames")
    args = parser.parse_args()
    if args.residuals:
        residuals(args.residuals)
        return
    print(f"{'flight':<16}{'frames':>7}{'subs':>5}{'end MB':>8}{'peak MB':>8}{'kB/frame':>9}{'reads':>6}{'flag s':>8}"
          f"  digest (cache {getattr(tagcheck, 'CACHED_SUBMAPS', 'none')} sub-maps)")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.flights.split(","):
            m = run(flight(name, Path(tmp)), Path(tmp) / f"map-{name.replace(':', '-')}", Measured)
            check = m._tags
            digest = hashlib.sha1(np.asarray(check.history, float).tobytes()
                                  + b"".join(f.tobytes() for f in m.flags)).hexdigest()[:12]
            end = held_bytes(check)
            print(f"{name:<16}{m.frames_kept:>7}{len(m.flags):>5}{end / 1e6:>8.1f}{m.peak / 1e6:>8.1f}"
                  f"{m.peak / max(m.frames_kept, 1) / 1e3:>9.1f}{getattr(check, 'reads', 0):>6}{m.flag_s:>8.2f}"
                  f"  {digest}",
                  flush=True)


if __name__ == "__main__":
    main()
