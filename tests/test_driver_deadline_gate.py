"""Driver worker threads keep off the GIL across the control loop's deadlines (issue 13): the
daemon hands its DeadlineGate to its drivers; the VN-100 reader and the MAVLink link's I/O
thread stamp what they read first and only then wait on the gate, so a held-back sample keeps
its reception time."""
from __future__ import annotations

import dataclasses
import os
import threading
import time

os.environ["MAVLINK20"] = "1"
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from liva_fsw.app.daemon.config import load_daemon_config  # noqa: E402
from liva_fsw.drivers.vn100 import Vn100  # noqa: E402
from liva_fsw.sim.vn100 import SimVn100  # noqa: E402
from polling import wait_until  # noqa: E402


class HoldingGate:
    """A gate that holds every worker HOLD_S (as a deadline guard would) and notes when."""

    HOLD_S = 0.004

    def __init__(self):
        self.calls = []                         # (thread name, monotonic time of the wait)
        self.lock = threading.Lock()

    def wait(self):
        with self.lock:
            self.calls.append((threading.current_thread().name, time.monotonic()))
        time.sleep(self.HOLD_S)


@pytest.mark.e2e
def test_the_vn100_reader_stamps_then_stands_aside():
    gate = HoldingGate()
    truth = lambda t: (np.radians([1.0, 2.0, 3.0]), np.zeros(3), np.array([0.0, 0.0, -9.8]))  # noqa: E731
    with SimVn100(truth=truth, output="binary", rate_hz=100, baud=921600, noise_euler_deg=0.0,
                  noise_rate=0.0, noise_accel=0.0) as dev:
        d = Vn100({"port": dev.port, "baud": 921600, "output": "binary", "rate_hz": 100})
        d.set_deadline_gate(gate)
        with d:
            assert wait_until(lambda: d.latest_with_count()[1] >= 20, timeout=10.0)
            s = d.latest()
            seen = time.monotonic()
    readers = [t for name, t in gate.calls if name.startswith("vn100:")]
    assert len(readers) >= 20                    # the reader waited on the gate before its frames
    # stamped at reception, then the hold: the wait that held this sample came just after its
    # stamp (stamped after the hold, it would be HOLD_S later than that wait)
    assert s.t <= seen
    assert any(0.0 <= c - s.t < HoldingGate.HOLD_S / 2 for c in readers)


def test_the_daemon_hands_its_gate_to_every_driver(tmp_path):
    from liva_fsw.app.daemon import Daemon
    from liva_fsw.sim.backend import SimBackend
    cfg = load_daemon_config(None)
    cfg = cfg.with_(telemetry=dataclasses.replace(cfg.telemetry, enabled=False),
                    log=dataclasses.replace(cfg.log, enabled=False))
    d = Daemon(cfg, backend=SimBackend(cfg), quiet=True)
    assert d.gate is not None
    assert all(drv.deadline_gate is d.gate for drv in (d.attitude, d.position, d.thrusters))
    off = Daemon(cfg.with_(gil_gate_us=0.0), backend=SimBackend(cfg), quiet=True)
    assert off.gate is None and all(drv.deadline_gate is None for drv in (off.attitude, off.position, off.thrusters))


@pytest.mark.e2e
def test_the_mavlink_io_thread_waits_on_the_gate_after_stamping(tmp_path):
    from liva_fsw.drivers.mavlink import MavlinkThrusters
    from liva_fsw.sim.ardusub import ArduSubBoard
    gate = HoldingGate()
    with ArduSubBoard.udp() as board:
        drv = MavlinkThrusters({"url": board.url, "params_file": str(tmp_path / "orig.json"),
                                "neutral_confirm_timeout_s": 3.0, "rate_hz": 50})
        drv.set_deadline_gate(gate)
        with drv:
            assert drv.link.deadline_gate is gate
            n0 = len(gate.calls)
            assert wait_until(lambda: len(gate.calls) > n0 + 10, timeout=10.0)     # the board's stream, parsed after the gate
            assert drv.link_ok()
    assert any(name.startswith("mavlink-io") for name, _ in gate.calls)
