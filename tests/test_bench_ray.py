"""`--ray ADDRESS`: the same runs (`benchmark`) and the same prior map (`prior`) on a Ray cluster (here a local one
the test starts) as in one process."""

import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import pytest

from skyloc import cli
from skyloc.bench import metrics
from skyloc.bench.benchmark import flight_pairs, run_benchmark
from skyloc.config import Config
from skyloc.errors import SkylocError
from skyloc.sim.prior import build_prior
from skyloc.sim.world import world_image

from conftest import write_line_flight
from test_prior import GSD, PRIOR, SIZE, _config, _write, sub_map_hashes

ray = pytest.importorskip("ray")
ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def local_ray():
    """A Ray head on this machine (2 CPUs), in its own process group, stopped by killing that group; one for the
    module's tests. Ray wants an authentication token: a fresh one, in a file of the test's own (not ~/.ray), for
    the head and this process."""
    with pytest.MonkeyPatch.context() as monkeypatch:
        yield from _local_ray(monkeypatch)


def _local_ray(monkeypatch):
    port = free_port()
    temp = tempfile.mkdtemp(prefix="ray-")
    token = Path(temp) / "auth_token"
    token.write_text(secrets.token_hex(32))
    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(token))
    extra = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]  # keeps a mutation's sitecustomize
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([*extra, str(ROOT / "src"), str(ROOT / "tests")])}
    head = subprocess.Popen([str(Path(sys.executable).with_name("ray")), "start", "--head", "--block",
                             f"--port={port}", "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats",
                             f"--temp-dir={temp}"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    address = f"127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1):
                    break
            except OSError:
                if head.poll() is not None or time.monotonic() > deadline:
                    pytest.fail("local Ray head did not start")
                time.sleep(0.5)
        yield address
    finally:
        if head.poll() is None:
            os.killpg(head.pid, signal.SIGTERM)
            try:  # a graceful stop takes Ray ~30 s on 2 cores; nothing of the test's head outlives its group
                head.wait(5)
            except subprocess.TimeoutExpired:
                os.killpg(head.pid, signal.SIGKILL)
                head.wait(10)


@pytest.mark.slow  # starting and stopping a Ray head takes ~1.5 min on 2 shared cores
def test_ray_gives_the_same_results_as_one_process(tmp_path, describer, local_ray):
    write_line_flight(tmp_path / "line", [10.0 * i for i in range(40)], "train.csv")
    write_line_flight(tmp_path / "line", [10.0 * i + 5 for i in range(0, 39, 4)], "test.csv")
    config = Config()
    config.submap.length_m = 95.0
    pairs, methods = flight_pairs([tmp_path / "line"]), ["svr/cnn", "svr/hierarchical", "nearest", "orb"]
    here = run_benchmark(pairs, methods, tmp_path / "here", config, describer=describer)
    there = run_benchmark(pairs, methods, tmp_path / "ray", config, ray_address=local_ray, describer=describer)
    assert all(r["status"] == "ok" for r in there.rows)
    assert [metrics.without_timings(r) for r in here.rows] == [metrics.without_timings(r) for r in there.rows]
    assert sorted(p.name for p in there.plots) == sorted(p.name for p in here.plots)


@pytest.mark.slow  # shares the Ray head above
def test_prior_on_ray_gives_the_same_map(tmp_path, describer, local_ray):
    raster = _write(tmp_path / "area.tif", world_image(SIZE, GSD, seed=3))
    build_prior(raster, tmp_path / "here.map", PRIOR, _config(), describer, progress=False)
    build_prior(raster, tmp_path / "ray.map", replace(PRIOR, ray=local_ray), _config(), describer, progress=False)
    assert len(sub_map_hashes(tmp_path / "here.map")) >= 4
    assert sub_map_hashes(tmp_path / "ray.map") == sub_map_hashes(tmp_path / "here.map")


def test_prior_on_an_unreachable_cluster_is_one_line_and_exit_2(tmp_path, capsys):
    raster = _write(tmp_path / "area.tif", world_image(SIZE, GSD, seed=3))
    assert cli.main(["prior", str(raster), "--map", str(tmp_path / "p.map"), "--altitude", "40", "--size", "192x144",
                     "--ray", f"127.0.0.1:{free_port()}", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot connect" in err[0]


def test_unreachable_cluster_is_a_clear_error(tmp_path, describer):
    write_line_flight(tmp_path / "line", [0.0, 10.0, 20.0], "train.csv")
    write_line_flight(tmp_path / "line", [5.0], "test.csv")
    with pytest.raises(SkylocError, match="cannot connect"):
        run_benchmark(flight_pairs([tmp_path / "line"]), ["nearest"], tmp_path / "o", ray_address=f"127.0.0.1:{free_port()}",
                      describer=describer)
