"""The same view for the fast simulator: ``liva-fsw sim --log`` writes a run with the daemon's
channels and schemas, and its metrics are the simulator's."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from liva_fsw.app.log.reader import read_flight
from liva_fsw.app.log.simlog import write_sim_log
from liva_fsw.core.vehicle import load_vehicle
from liva_fsw.sim.runner import simulate


def test_sim_run_logs_the_daemon_channels_and_its_metrics(tmp_path):
    r = simulate("tracking", "hybrid", seed=1, duration_s=3.0)
    p = write_sim_log(r, tmp_path / "sim.mcap", load_vehicle())
    fl = read_flight(p)
    assert not fl.truncated and fl.format == "liva-typed-1"
    assert {"/liva/control", "/liva/state", "/liva/metrics", "/tf", "/liva/scene/pool",
            "/liva/scene/reference_path", "/liva/scene/flown_path", "/liva/events"} <= set(fl.channels)
    assert fl.channels["/liva/control"]["schema"] == "liva_msgs/msg/ControlTick"
    assert len(fl.control) == r.n + 1                 # every tick, and the one after the mission
    m = fl.metrics[fl.metrics["final"] == 1][-1]
    for j, axis in enumerate(("x", "y", "z", "phi", "theta", "psi")):
        assert m["iae"][j] == pytest.approx(r.metrics["iae"][axis], rel=1e-9)
        assert m["itae"][j] == pytest.approx(r.metrics["itae"][axis], rel=1e-9)
    assert m["isci"] == pytest.approx(r.metrics["isci"], rel=1e-9)
    assert m["ivci"] == pytest.approx(r.metrics["ivci"], rel=1e-9)


@pytest.mark.subprocess
def test_sim_cli_log_then_log_metrics(tmp_path):
    bin_ = str(Path(sys.executable).with_name("liva-fsw"))
    p = tmp_path / "run.mcap"
    a = subprocess.run([bin_, "sim", "--controller", "pid", "--duration", "2", "--json", "--quiet", "--log", str(p)],
                       capture_output=True, text=True, timeout=300)
    assert a.returncode == 0, a.stderr
    b = subprocess.run([bin_, "log", "metrics", str(p), "--json"], capture_output=True, text=True, timeout=120)
    assert b.returncode == 0, b.stderr
    sim, log = json.loads(a.stdout)["tracking"]["pid"], json.loads(b.stdout)
    assert log["iae"] == pytest.approx(sim["iae"], rel=1e-9) and log["controller"] == "pid"
