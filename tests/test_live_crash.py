"""Crash safety: `fly` killed with SIGKILL at 20 random moments of a replay, restarted each time on the same map
and output folder. After every kill the map opens with every sub-map closed so far (hashes checked), the CSV
has only whole lines, and no file is half-written; the last restart finishes the flight with every frame
written once and every learning frame in exactly one sub-map."""

import csv
import json
import os
import signal
import time

import numpy as np
import pytest
from live_helpers import out_and_back, small_config

from skyloc import mapstore
from skyloc.io.source import ManifestSource
from skyloc.live.fly import FlyOptions, fly
from skyloc.live.gps import GpsConfig
from skyloc.live.outputs import COLUMNS
from skyloc.search.sequence import FilterConfig

KILLS = 20


PERIOD_S = 0.015  # the replay's frame period: 60 frames in 0.9 s


def run_child(flight, map_dir, out, describer, kill_after: float | None, cells: bool = False) -> int:
    """Fly in a forked child (no re-import: quick), at the recorded pace (a restart also replays the frames done
    before, quickly skipping them, so a kill at t lands at frame t / PERIOD_S), or at full speed when it is not
    killed; SIGKILL it `kill_after` s into the flight (counted in frames written, see `wait_for_rows`). Its exit
    status. With `cells`, sub-maps by place, and GPS lost half-way
    home: the way home until then revisits the cells of the way out, whose sub-maps are refitted."""
    pid = os.fork()
    if pid == 0:
        try:
            fast = FilterConfig(max_speed_mps=1e4)  # 10 m per 15 ms
            options = FlyOptions(speed="max" if kill_after is None else "realtime",
                                 gps_loss=(learnt_frames(cells) * PERIOD_S, None), gps=GpsConfig(max_speed_mps=1e4),
                                 filter=fast, status=False)
            config = small_config()
            if cells:
                config.submap.kind, config.submap.cell_m = "cells", 100.0
            fly(ManifestSource(flight), map_dir, out, config, options, describer)
            os._exit(0)
        except BaseException:
            os._exit(3)
    if kill_after is not None:
        status = wait_for_rows(out / "positions.csv", pid, int(kill_after // PERIOD_S))
        if status is not None:
            return status
        time.sleep(kill_after % PERIOD_S)  # somewhere within the frame
        os.kill(pid, signal.SIGKILL)
    return os.waitpid(pid, 0)[1]


def wait_for_rows(path, pid: int, rows: int, timeout_s: float = 120.0) -> int | None:
    """Until positions.csv holds `rows` frames (the moment `rows` × PERIOD_S into the flight, however loaded the
    machine is) or the timeout: None; the child's exit status when it finished first. The kill then lands at a
    point of the flight, not of the clock."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            return status
        if path.exists() and path.read_bytes().count(b"\n") - 1 >= rows:
            return None
        time.sleep(0.002)
    return None


def learnt_frames(cells: bool) -> int:
    """Frames flown with GPS: the way out (30 frames), and with cells half the way home too."""
    return 45 if cells else 30


def check_on_disk(map_dir, out, killed: bool = True) -> set[int]:
    """Everything on disk is whole; the ids of the sub-maps the map holds. After a kill positions.csv may end in
    a torn line: Linux copies a write page by page and a SIGKILL between two pages ends it short (a row that
    crosses a page boundary); the restart cuts it off (`PositionsCsv`). Every line before it is whole."""
    ids = set()
    if (map_dir / mapstore.MANIFEST).exists():
        manifest = mapstore.read_manifest(map_dir)
        for record in manifest.submaps:
            mapstore.load_submap(map_dir, record)  # checks the file against the manifest's SHA-256
            ids.add(record.id)
    path = out / "positions.csv"
    if path.exists():
        data = path.read_bytes()
        assert killed or data == b"" or data.endswith(b"\n"), "torn last line"
        data = data[:data.rfind(b"\n") + 1]
        lines = list(csv.reader(data.decode().splitlines()))
        assert lines[0] == COLUMNS and all(len(line) == len(COLUMNS) for line in lines)
        names = [line[1] for line in lines[1:]]
        assert len(names) == len(set(names)), "a frame written twice"
    if (out / "track.geojson").exists():
        assert json.loads((out / "track.geojson").read_text())["type"] == "FeatureCollection"
    return ids


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
@pytest.mark.parametrize("cells", [False, True], ids=["track", "cells"])
def test_sigkill_at_random_moments_then_resume(tmp_path, describer, cells):
    flight = out_and_back(tmp_path, length=30)
    text = flight.read_text().splitlines()
    flight.write_text("\n".join([text[0]] + [",".join(line.split(",")[:4] + [f"{i * PERIOD_S:.3f}"])
                                             for i, line in enumerate(text[1:])]) + "\n")
    full = 60 * PERIOD_S + 0.1  # the replay, and a little for the start
    map_dir, out = tmp_path / "map", tmp_path / "out"
    rng = np.random.default_rng(7)
    closed: set[int] = set()
    killed, grew = 0, 0
    for moment in np.sort(rng.uniform(0.0, full, KILLS)):  # each restart gets further: kills across the flight
        status = run_child(flight, map_dir, out, describer, float(moment), cells)
        assert status in (signal.SIGKILL, 0)  # killed, or it had already finished
        killed += status == signal.SIGKILL
        now = check_on_disk(map_dir, out)
        assert closed <= now, "a closed sub-map was lost"
        grew += len(now) > len(closed)
        closed = now
    assert killed >= KILLS // 2 and grew >= 1  # the kills landed mid-flight, between sub-maps being written
    assert run_child(flight, map_dir, out, describer, None, cells) == 0
    check_on_disk(map_dir, out, killed=False)
    assert not list(map_dir.rglob(".*.tmp")) and not list(out.glob(".*.tmp"))
    with open(out / "positions.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    # a frame a loaded machine dropped in one run (realtime) is written by a later one: not in order, but once
    learning = sorted([f"out_{i:04d}.jpg" for i in range(30)]
                      + [f"back_{i:04d}.jpg" for i in range(learnt_frames(cells) - 30)])
    assert sorted(r["file"] for r in rows if r["state"] == "learn") == learning
    assert sorted(r["file"] for r in rows) == sorted([f"out_{i:04d}.jpg" for i in range(30)]
                                                     + [f"back_{i:04d}.jpg" for i in range(30)])
    learnt = [name for s in mapstore.read_manifest(map_dir).submaps for name in s.frames]
    assert sorted(learnt) == learning  # each learning frame in one sub-map
    if cells:
        assert any(r.revision for r in mapstore.read_manifest(map_dir).submaps)  # the way home refitted cells


def test_a_torn_last_line_is_cut_off_when_positions_csv_is_reopened(tmp_path):
    from skyloc.live.outputs import PositionsCsv

    path = tmp_path / "positions.csv"
    first = PositionsCsv(path)
    first.write({"time": 1.0, "file": "a.jpg", "state": "learn"})
    first.close()
    whole = path.read_bytes()
    path.write_bytes(whole + b"2.0,b.jpg,loc")  # a kill between two pages of the second row's write
    again = PositionsCsv(path)
    assert [r["file"] for r in again.take_earlier()] == ["a.jpg"]
    again.write({"time": 2.0, "file": "b.jpg", "state": "localise"})
    again.close()
    assert path.read_bytes() == whole + b"2,b.jpg,localise" + b"," * (len(COLUMNS) - 3) + b"\r\n"
