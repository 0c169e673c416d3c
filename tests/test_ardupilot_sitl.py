"""`fly --mavlink` against ArduPilot itself: its SITL (ArduCopter) on the far end, what is asserted is the
autopilot's own view (SYS_STATUS GPS health bit, GPS_RAW_INT / GPS2_RAW, EKF_STATUS_REPORT, STATUSTEXT).

Runs only with SKYLOC_SITL=/path/to/arducopter (and copter.parm beside it, or SKYLOC_SITL_PARM): CI cannot hold the
binary. The flight is simulated: a map learnt along a line of the synthetic ground (GPS good), then the UAV hovers
over the line's middle (ArduPilot's simulated vehicle sits there, at home), GPS lost for 30 s and regained. skyloc
loses its GPS in the replay (`--gps-loss`) when the harness sets SIM_GPS_DISABLE 1 on the autopilot.

Three setups, each one SITL boot (about a minute each):
- GPS2 + auto-switch (GPS1 the simulated receiver, skyloc GPS2 — `GPS_TYPE2 14` in this 4.0 build, `GPS2_TYPE`
  from 4.2 — and `GPS_AUTO_SWITCH 1`): pre-arm passes (arming in LOITER accepted), and with GPS1 without a fix the
  EKF keeps an absolute position through the loss (it flies on skyloc's GPS2) and after it;
- skyloc as the only GPS (`GPS_TYPE 14`, gps_id 0): healthy 3-D GPS ≥ 95 % of the loss, GPS_RAW_INT within
  skyloc's 2 σ of the truth ≥ 90 % of its samples;
- external navigation (`VISO_TYPE 1`, `EK2_GPS_TYPE 3`): the EKF says it uses external nav data.
"""

import math
import os
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ANCHOR, write_line_flight
from live_helpers import small_config

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from skyloc.io.source import ManifestSource  # noqa: E402
from skyloc.live.fly import FlyOptions, fly  # noqa: E402
from skyloc.live.gps import GpsConfig  # noqa: E402
from skyloc.live.mavlink import MavlinkConfig  # noqa: E402

SITL = os.environ.get("SKYLOC_SITL")
pytestmark = [pytest.mark.sitl, pytest.mark.skipif(not SITL, reason="needs SKYLOC_SITL=/path/to/arducopter "
                                                                     "(ArduPilot's SITL build; CI cannot hold it)")]
HOVER_X = 150.0  # metres east of the anchor: where the simulated vehicle is
GOOD_S, LOSS_S, AFTER_S = 12, 30, 12  # the hover: GPS good, lost, regained
GPS_HEALTH_BIT = 32  # MAV_SYS_STATUS_SENSOR_GPS


def port_free(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) != 0


class Sitl:
    """ArduCopter SITL in its own folder; an observer on serial 0 (TCP 5760) records its messages."""

    def __init__(self, folder: Path, params: dict[str, float], home) -> None:
        if not (port_free(5760) and port_free(5762)):
            pytest.skip("TCP 5760/5762 busy: another SITL is running")
        parm = Path(os.environ.get("SKYLOC_SITL_PARM", Path(SITL).parent / "copter.parm"))
        folder.mkdir(parents=True, exist_ok=True)
        shutil.copy(parm, folder / "copter.parm")
        (folder / "skyloc.parm").write_text("".join(f"{k} {v}\n" for k, v in params.items()))
        self.proc = subprocess.Popen([SITL, "--model", "+", "--speedup", "1", "--defaults",
                                      "copter.parm,skyloc.parm", "-I0", "--home", f"{home[0]},{home[1]},{home[2]},0"],
                                     cwd=folder, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for _ in range(100):
            if not port_free(5760):
                break
            time.sleep(0.1)
        self.conn = mavutil.mavlink_connection("tcp:127.0.0.1:5760", source_system=255, dialect="ardupilotmega")
        self.conn.wait_heartbeat(timeout=30)
        self.conn.mav.request_data_stream_send(1, 0, 0, 5, 1)  # every stream at 5 Hz
        self.conn.mav.command_long_send(1, 0, 511, 0, 124, 200_000, 0, 0, 0, 0, 0)  # GPS2_RAW at 5 Hz
        self.log: list[tuple[float, object]] = []
        self.texts: list[tuple[float, str]] = []
        self.acks: list[object] = []
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._record, daemon=True)
        self._thread.start()

    def _record(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.2)
            except Exception as exc:  # noqa: BLE001 (a message pymavlink cannot decode must not end the record)
                self.errors.append(repr(exc))
                continue
            if msg is None:
                continue
            now, kind = time.monotonic(), msg.get_type()
            if kind in ("SYS_STATUS", "GPS_RAW_INT", "GPS2_RAW", "EKF_STATUS_REPORT", "GLOBAL_POSITION_INT"):
                self.log.append((now, msg))
            elif kind == "STATUSTEXT":
                self.texts.append((now, msg.text))
            elif kind == "COMMAND_ACK":
                self.acks.append(msg)

    def set(self, name: str, value: float) -> None:
        self.conn.mav.param_set_send(1, 0, name.encode(), value, 9)

    def wait_text(self, text: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(text in t for _, t in self.texts):
                return True
            time.sleep(0.2)
        return False

    def wait_position(self, timeout: float) -> bool:
        """Until the EKF has an absolute horizontal position (EKF_POS_HORIZ_ABS): some 30 s after its origin."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(m.flags & 16 for _, m in self.of("EKF_STATUS_REPORT", time.monotonic() - 1.0)):
                return True
            time.sleep(0.5)
        return False

    def of(self, kind: str, since: float = -math.inf, until: float = math.inf) -> list[tuple[float, object]]:
        return [(t, m) for t, m in self.log if m.get_type() == kind and since <= t < until]

    def arm_in_loiter(self) -> tuple[bool, list[str]]:
        """LOITER needs a good position; arming is accepted when the pre-arm checks pass. Disarmed again."""
        self.conn.set_mode("LOITER")
        time.sleep(1.0)
        self.acks.clear()
        start = time.monotonic()
        self.conn.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)  # MAV_CMD_COMPONENT_ARM_DISARM
        while time.monotonic() - start < 5 and not any(a.command == 400 for a in self.acks):
            time.sleep(0.1)
        ok = any(a.command == 400 and a.result == 0 for a in self.acks)
        self.conn.mav.command_long_send(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)
        return ok, [t for when, t in self.texts if when >= start - 0.5]

    def alive(self) -> bool:
        """The vehicle process still runs (a NaN it traps, or any crash, ends it)."""
        return self.proc.poll() is None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.conn.close()
        self.proc.terminate()
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()


@pytest.fixture(scope="module")
def mapped(tmp_path_factory, describer_module):
    """A map learnt along 300 m of the synthetic ground, and a hover over its middle (jitter ± 0.3 m)."""
    folder = tmp_path_factory.mktemp("sitl")
    line = write_line_flight(folder, [10.0 * i for i in range(31)], "line.csv")
    fly(ManifestSource(line), folder / "map", folder / "learn", small_config(), FlyOptions(status=False),
        describer_module)
    rng = np.random.default_rng(5)
    xs = list(HOVER_X + rng.uniform(-0.3, 0.3, GOOD_S + LOSS_S + AFTER_S))  # SITL's vehicle is still
    hover = write_line_flight(folder, xs, "hover.csv")
    lines = hover.read_text().splitlines()
    hover.write_text("\n".join([lines[0]] + [",".join(r.split(",")[:4] + [f"{i:.1f}"])
                                             for i, r in enumerate(lines[1:])]) + "\n")
    truth = ANCHOR.to_geodetic(np.array([[x, 0.0, 0.0] for x in xs]))
    return folder, hover, truth


@pytest.fixture(scope="module")
def describer_module():
    from conftest import TinyBackbone

    from skyloc.describe import Describer

    return Describer(TinyBackbone())


def fly_with_loss(sitl: Sitl, folder: Path, hover: Path, describer, config: MavlinkConfig, out: str):
    """The hover replayed in real time; SIM_GPS_DISABLE over the same window as skyloc's --gps-loss."""
    start = time.monotonic()
    timers = [threading.Timer(GOOD_S, sitl.set, ("SIM_GPS_DISABLE", 1)),
              threading.Timer(GOOD_S + LOSS_S, sitl.set, ("SIM_GPS_DISABLE", 0))]
    for t in timers:
        t.start()
    options = FlyOptions(speed="realtime", gps_loss=(GOOD_S, GOOD_S + LOSS_S), gps=GpsConfig(regain_fixes=2),
                         mavlink=config, status=False)
    try:
        report = fly(ManifestSource(hover), folder / "map", folder / out, small_config(), options, describer)
    finally:
        for t in timers:
            t.cancel()
    return start, report


def within_2_sigma(samples, truth, start) -> float:
    """Share of a GPS message list within 2 σ (its h_acc, else HDOP × 3 m) of the hover's truth at that moment."""
    ok = []
    for t, m in samples:
        i = min(max(int(t - start), 0), len(truth) - 1)
        e, n, _ = ANCHOR.to_enu(m.lat / 1e7, m.lon / 1e7, ANCHOR.alt) - ANCHOR.to_enu(*truth[i][:2], ANCHOR.alt)
        sigma = m.h_acc / 1000 if getattr(m, "h_acc", 0) else m.eph / 100 * 3.0
        ok.append(math.hypot(e, n) <= 2 * sigma + 0.3)  # + the hover's jitter between frames
    return float(np.mean(ok)) if ok else 0.0


def home():
    lat, lon, _ = ANCHOR.to_geodetic(np.array([HOVER_X, 0.0, 0.0]))
    return float(lat), float(lon), ANCHOR.alt


def test_gps2_with_auto_switch_prearm_and_switch_both_ways(tmp_path, mapped, describer_module):
    folder, hover, truth = mapped
    sitl = Sitl(tmp_path / "sitl", {"GPS_TYPE": 1, "GPS_TYPE2": 14, "GPS_AUTO_SWITCH": 1, "SERIAL1_PROTOCOL": 2},
                home())
    try:
        assert sitl.wait_text("origin set", 60) and sitl.wait_position(90)
        config = MavlinkConfig("tcp:127.0.0.1:5762", gps_id=1)
        result: dict = {}
        flying = threading.Thread(target=lambda: result.update(zip(("start", "report"), fly_with_loss(
            sitl, folder, hover, describer_module, config, "gps2"))))
        flying.start()
        time.sleep(GOOD_S - 5)
        armed, texts = sitl.arm_in_loiter()  # skyloc configured as GPS2, GPS good: pre-arm must pass
        flying.join()
        start = result["start"]
        loss = sitl.of("SYS_STATUS", start + GOOD_S + 2, start + GOOD_S + LOSS_S)
        after = sitl.of("SYS_STATUS", start + GOOD_S + LOSS_S + 3, start + GOOD_S + LOSS_S + AFTER_S)
        gps1_lost = sitl.of("GPS_RAW_INT", start + GOOD_S + 2, start + GOOD_S + LOSS_S)
        healthy_loss = np.mean([m.onboard_control_sensors_health & GPS_HEALTH_BIT > 0 for _, m in loss])
        healthy_after = np.mean([m.onboard_control_sensors_health & GPS_HEALTH_BIT > 0 for _, m in after])
        # SYS_STATUS's GPS bit is the primary's timing health (copter: any status above NO_GPS), so the switch shows
        # in the EKF: with GPS1 without a fix it keeps an absolute position only by flying on skyloc's GPS2
        ekf_loss = sitl.of("EKF_STATUS_REPORT", start + GOOD_S + 2, start + GOOD_S + LOSS_S)
        ekf_after = sitl.of("EKF_STATUS_REPORT", start + GOOD_S + LOSS_S + 3, start + GOOD_S + LOSS_S + AFTER_S)
        abs_loss = np.mean([m.flags & 16 > 0 for _, m in ekf_loss])
        abs_after = np.mean([m.flags & 16 > 0 for _, m in ekf_after])
        print(f"\nGPS2 route: armed {armed} ({texts[-3:]}); GPS1 fix types in loss "
              f"{sorted({m.fix_type for _, m in gps1_lost})}; GPS healthy during loss {healthy_loss:.1%}, after "
              f"{healthy_after:.1%}; EKF absolute horizontal position during loss {abs_loss:.1%}, after "
              f"{abs_after:.1%}; {result['report'].summary()}")
        gps2 = [(m.fix_type, m.satellites_visible) for _, m in sitl.of("GPS2_RAW", start)]
        print("GPS2_RAW (fix type, satellites) from the start, every 4 s:", gps2[::20],
              "STATUSTEXT:", [(round(t - start), x) for t, x in sitl.texts if t > start])
        assert sitl.alive() and armed, texts
        assert gps1_lost and all(m.fix_type < 3 for _, m in gps1_lost)  # the receiver really was lost
        assert healthy_loss >= 0.95 and healthy_after >= 0.95
        assert abs_loss >= 0.95 and abs_after >= 0.95
    finally:
        sitl.close()


def test_only_gps_healthy_through_the_loss_and_within_2_sigma(tmp_path, mapped, describer_module):
    folder, hover, truth = mapped
    sitl = Sitl(tmp_path / "sitl", {"GPS_TYPE": 14, "SERIAL1_PROTOCOL": 2}, home())
    try:
        config = MavlinkConfig("tcp:127.0.0.1:5762", gps_id=0)
        start, report = fly_with_loss(sitl, folder, hover, describer_module, config, "only")
        loss = (start + GOOD_S + 2, start + GOOD_S + LOSS_S)
        status = sitl.of("SYS_STATUS", *loss)
        healthy = np.mean([m.onboard_control_sensors_health & GPS_HEALTH_BIT > 0 for _, m in status])
        raw = [(t, m) for t, m in sitl.of("GPS_RAW_INT", *loss)]
        fix3 = np.mean([m.fix_type >= 3 for _, m in raw])
        within = within_2_sigma(raw, truth, start)
        print(f"\nonly GPS: healthy during loss {healthy:.1%}, 3-D {fix3:.1%}, GPS_RAW_INT within 2σ {within:.1%} "
              f"(n {len(raw)}); {report.summary()}")
        assert sitl.alive() and healthy >= 0.95 and fix3 >= 0.95 and within >= 0.9
    finally:
        sitl.close()


def test_extnav_used_by_the_ekf_while_gps_is_lost(tmp_path, mapped, describer_module):
    folder, hover, truth = mapped
    sitl = Sitl(tmp_path / "sitl", {"GPS_TYPE": 1, "VISO_TYPE": 1, "EK2_GPS_TYPE": 3, "SERIAL1_PROTOCOL": 2},
                home())
    try:
        config = MavlinkConfig("tcp:127.0.0.1:5762", gps_input=False, extnav="vision")
        start, report = fly_with_loss(sitl, folder, hover, describer_module, config, "extnav")
        texts = [t for _, t in sitl.texts]
        ekf = sitl.of("EKF_STATUS_REPORT", start + GOOD_S + 2, start + GOOD_S + LOSS_S)
        horiz_abs = np.mean([m.flags & 16 > 0 for _, m in ekf]) if ekf else 0.0  # EKF_POS_HORIZ_ABS
        print(f"\nExtNav: {[t for t in texts if 'EKF' in t or 'nav' in t][-6:]}; horizontal position absolute "
              f"{horiz_abs:.1%} of the loss")
        assert sitl.alive() and any("external nav" in t for t in texts)
        assert horiz_abs >= 0.95
    finally:
        sitl.close()
