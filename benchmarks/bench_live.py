"""`skyloc fly` on a long simulated flight at 10 frames/s: learning on the way out, localising on the way home.

    nice .venv/bin/python benchmarks/bench_live.py [--speed-mps 6] [--fps 10] [--size 256x192] [--out DIR]
                                                   [--min-spacing M] [--no-autopilot] [--accel A] [--no-hints]

Simulates (`skyloc.sim.simulate`) an out-and-back flight over the demo world (`skyloc.sim.world`) at `--fps`,
slow enough to last at least 10 minutes, then replays it through `fly` at the recorded pace with GPS cut at
the turn. Prints sustained frames/s, p50/p99 localisation latency (frame read → position written, queueing
included), learning lag (a sub-map's last frame read → the sub-map trained and searchable), drops, and the
process's resident memory sampled through the flight (it must stop growing once the map is learnt) and what the
localiser holds of the map, the map's size per minute of learning, the learning thread's CPU, where each
localised frame's time went (median and p99 per stage, and the stages of the frames beyond the p99), the main
thread's other work (sub-maps joining, GeoJSON), then the ratio of the live p50 latency to a bare
`Localiser.localise_file` on the same frames measured in the same run (the live loop's overhead: the pacing, the
queues, the filter, the CSV). With the autopilot routes on (default: GPS_INPUT + VISION_POSITION_ESTIMATE over
MAVLink and NMEA, each to a UDP port on 127.0.0.1 that a thread drains), the frame → first message latency
(frame read → the first streamed fix after its position went out) p50/p99 and the fixes streamed per second.
`--min-spacing 0` learns every frame (the papers'). Targets on 2 cores: 10 frames/s sustained, no localisation frame
dropped, p99 latency under 100 ms.
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from skyloc import mapstore
from skyloc.config import Config
from skyloc.io.source import ManifestSource
from skyloc.live.fly import FlyOptions, fly
from skyloc.live.hints import HintConfig
from skyloc.live.mavlink import MavlinkConfig
from skyloc.localiser import Localiser
from skyloc.sim.simulate import SimConfig, simulate
from skyloc.sim.world import ensure_world


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--speed-mps", type=float, default=6.0, help="flight speed (default 6: ~11 min)")
    parser.add_argument("--fps", type=float, default=10.0)
    parser.add_argument("--size", default="256x192", help="frame size WxH (default 256x192)")
    parser.add_argument("--replay", choices=["realtime", "max"], default="realtime")
    parser.add_argument("--out", type=Path, help="keep the flight, map and outputs here (default: a temp folder)")
    parser.add_argument("--min-spacing", type=float, help="submap.min_spacing_m (default: the config's)")
    parser.add_argument("--no-autopilot", action="store_true", help="no MAVLink / NMEA streaming")
    parser.add_argument("--accel", type=float, help="the sequence filter's accel_mps2 (default: FilterConfig's)")
    parser.add_argument("--no-hints", action="store_true", help="localise without altitude / heading hints")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))

    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        t0 = time.perf_counter()
        sim = simulate(ensure_world(), root / "flight", SimConfig(
            trajectory="out-and-back", altitude_m=80.0, lateral_offset_m=15.0, speed_mps=args.speed_mps,
            frame_rate_hz=args.fps, image_size=(width, height), brightness_std=4.0, contrast_std=0.03, seed=1),
            progress=False)
        with open(sim.csv, newline="") as f:
            rows = list(csv.DictReader(f))
        times = [float(r["time"]) for r in rows]
        turn = next(float(r["time"]) for r in rows if r["leg"] == "back") - times[0]
        minutes = (times[-1] - times[0]) / 60
        print(f"simulated {len(rows)} frames ({minutes:.1f} min at {args.fps:g} frames/s, {width}x{height}) "
              f"in {time.perf_counter() - t0:.0f} s; GPS lost at the turn, {turn:.0f} s in")

        samples: list[tuple[float, float]] = []
        stop = threading.Event()

        def sample() -> None:
            start = time.monotonic()
            while not stop.wait(5.0):
                samples.append((time.monotonic() - start, rss_mb()))

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        map_dir, out = root / "live.map", root / "live"
        config = Config()
        if args.min_spacing is not None:
            config.submap.min_spacing_m = args.min_spacing
        sinks = [] if args.no_autopilot else [UdpSink(), UdpSink()]
        mavlink = (MavlinkConfig(f"udpout:127.0.0.1:{sinks[0].port}", extnav="vision", max_coast_s=1e9)
                   if sinks else None)
        options = FlyOptions(speed=args.replay, gps_loss=(turn, None), status=False, mavlink=mavlink,
                             nmea=f"udp:127.0.0.1:{sinks[1].port}" if sinks else None,
                             hints=HintConfig(enabled=not args.no_hints))
        if args.accel is not None:
            options.filter.accel_mps2 = args.accel
        print(f"sequence filter accel_mps2 {options.filter.accel_mps2:g}, hints {'off' if args.no_hints else 'on'}")
        report = fly(ManifestSource(sim.csv), map_dir, out, config, options)
        stop.set()
        sampler.join()
        for sink in sinks:
            sink.close()
        if sinks:
            message = np.array(report.message_latency_ms)
            print(f"autopilot routes: {report.streamed} fixes streamed = {report.streamed / report.wall_s:.2f}/s "
                  f"({report.claimed} claimed), {sinks[0].datagrams} MAVLink and {sinks[1].datagrams} NMEA datagrams; "
                  f"frame → message latency p50 {np.percentile(message, 50):.1f} ms, "
                  f"p99 {np.percentile(message, 99):.1f} ms (n = {len(message)})")

        latency, lag = np.array(report.latency_ms), np.array(report.learn_lag_s)
        print(f"fly ({args.replay}): {report.frames} frames in {report.wall_s:.0f} s = "
              f"{report.frames / report.wall_s:.2f} frames/s sustained ({args.fps:g} offered); "
              f"{report.learnt} learnt, {report.too_close} not learnt (within {config.submap.min_spacing_m:g} m of "
              f"the last learnt), {report.localised} localised, {report.no_map} before any sub-map")
        print(f"drops: {report.drops['learn']} learning frames, {report.drops['localise']} localisation frames")
        print(f"localisation latency: p50 {np.percentile(latency, 50):.1f} ms, "
              f"p99 {np.percentile(latency, 99):.1f} ms, "
              f"max {latency.max():.1f} ms")
        print(f"learning lag (sub-map's last frame → searchable), {len(lag)} sub-maps: "
              f"p50 {np.percentile(lag, 50) * 1e3:.0f} ms, max {lag.max() * 1e3:.0f} ms")
        print(f"error on the way home: filtered mean {np.mean(report.errors_m):.1f} m / median "
              f"{np.median(report.errors_m):.1f} m / p90 {np.percentile(report.errors_m, 90):.1f} m; frame by frame "
              f"mean {np.mean(report.raw_errors_m):.1f} m / median {np.median(report.raw_errors_m):.1f} m / p90 "
              f"{np.percentile(report.raw_errors_m, 90):.1f} m")
        print("hints: " + (", ".join(f"{k} {v}" for k, v in sorted(report.hints.items())) or "none"))
        quarters = [samples[int(q * (len(samples) - 1))] for q in (0.0, 0.25, 0.5, 0.75, 1.0)] if samples else []
        map_mb = mapstore.map_bytes(map_dir) / 1e6
        print("resident memory (s: MB): " + ", ".join(f"{t:.0f}: {m:.0f}" for t, m in quarters)
              + f"; peak {max(m for _, m in samples):.0f} MB; map on disk {map_mb:.1f} MB "
              f"= {map_mb / (turn / 60):.1f} MB per minute learnt")
        offered = report.learnt + report.too_close
        print(f"learning thread CPU {report.learn_cpu_s:.0f} s = {report.learn_cpu_s / max(offered, 1) * 1e3:.1f} ms "
              f"per learning frame offered ({report.learn_cpu_s / (turn / 60):.1f} s per minute learnt)")
        stage_table(report.stage_ms, latency)

        back = [r for r in rows if r["leg"] == "back"][::max(1, len(rows) // 400)][:200]
        t1 = time.perf_counter()
        localiser = Localiser(map_dir)
        print(f"opening the map: {time.perf_counter() - t1:.2f} s; the localiser holds {held_mb(localiser):.0f} MB "
              f"of map arrays (features, keypoints, their normalised copies)")
        bare = []
        for r in back:
            t1 = time.perf_counter()
            localiser.localise_file(sim.csv.parent / r["file"])
            bare.append((time.perf_counter() - t1) * 1e3)
        print(f"baseline, bare Localiser.localise_file on {len(bare)} return frames: p50 {np.median(bare):.1f} ms; "
              f"live p50 / bare p50 = {np.percentile(latency, 50) / np.median(bare):.2f}")


class UdpSink:
    """A UDP port on 127.0.0.1 whose datagrams a thread counts and drops (the autopilot's end, not decoded)."""

    def __init__(self) -> None:
        import socket

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port, self.datagrams = self.sock.getsockname()[1], 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        while not self._stop.is_set():
            try:
                self.sock.recv(65536)
                self.datagrams += 1
            except OSError:
                continue

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.sock.close()


def stage_table(stage_ms: dict[str, Sequence[float]], latency: np.ndarray) -> None:
    """Median and p99 of each stage of a localised frame, the stages of the frames beyond the p99 latency, and the
    work that stalls the main thread (count, total, max; "gc": Python's collections of generations 1 and 2)."""
    per_frame = ("wait", "load", "describe", "search", "refine", "estimate", "filter", "write")
    slow = latency > np.percentile(latency, 99)
    cells = []
    for stage in per_frame:
        ms = np.array(stage_ms.get(stage, [np.nan]))
        tail = ms[slow[:len(ms)]] if len(ms) == len(latency) else ms[:0]
        cells.append(f"{stage} {np.median(ms):.1f}/{np.percentile(ms, 99):.1f}"
                     + (f" (tail {tail.mean():.0f})" if len(tail) else ""))
    print("per localised frame, ms median/p99 (mean over the frames beyond the p99 latency): " + ", ".join(cells))
    for event in ("add_submap", "geojson", "gc"):
        ms = np.array(stage_ms.get(event, [0.0]))
        print(f"stops the main thread, {event}: {len(stage_ms.get(event, []))} times, total {ms.sum() / 1e3:.2f} s, "
              f"max {ms.max():.0f} ms")


def held_mb(localiser: Localiser) -> float:
    """Megabytes of the map's arrays a localiser holds (what its search needs of every sub-map, the keypoints of the
    sub-maps it has read since opening, the verifier's and the calibration's copies)."""
    held = sum(s.features.nbytes for s in localiser.submaps)
    held += sum(k.xy.nbytes + k.descriptors.nbytes for keypoints, _ in localiser._held._by_file.values()
                for k in keypoints or [])
    held += sum(f.features.nbytes for f in localiser.verifier.frames.values())
    return (held + localiser.own_matches.features.nbytes) / 1e6


if __name__ == "__main__":
    main()
