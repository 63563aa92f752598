"""The daemon with a real MAVLink device (issue 12): simulated attitude and position, the real
``mavlink`` thruster driver against the simulated ArduSub board over TCP (like SITL's SERIAL0).

* A fast (simulated) clock cannot drive a real device: refused at ``--check`` and at start,
  before anything opens (it used to pass --check, then print "did not confirm neutral" and
  "neutral PWM confirmed" together).
* Clocks never step backwards under a driver: the realtime world's clock kept running while the
  drivers opened (seconds: the first open of a board reads its parameter list, ~3.4 s on the
  twin as on SITL) and was then re-anchored back to 0, which left the driver's next send slot
  seconds in the future and aborted the mission ("board output differs from every recent
  command") 0.2 s in.
"""
import os
import threading
import time

os.environ["MAVLINK20"] = "1"
import pytest  # noqa: E402

from liva_fsw.app.cli import main  # noqa: E402
from liva_fsw.core.vehicle import load_vehicle  # noqa: E402
from liva_fsw.sim.ardusub import ArduSubBoard  # noqa: E402
from liva_fsw.sim.world import SimWorld  # noqa: E402

CONFIG = """
[daemon]
vehicle_id = "t"
control_rate_hz = 200.0
esc_rate_hz = 50.0
controller = "pid"
neutral_confirm_timeout_s = 3.0

[mission]
trajectory = "r1"
duration_s = {duration}

[drivers.attitude]
name = "sim"
options = {{ rate_hz = 200.0, latency_s = 0.002 }}

[drivers.position]
name = "sim"
options = {{ rate_hz = 200.0, latency_s = 0.0 }}

[drivers.thrusters]
name = "mavlink"
options = {{ url = "{url}", params_file = "{params}" }}

[sim]
clock = "{clock}"
auto_arm = true
exit_when_done = true

[telemetry]
enabled = false

[log]
enabled = false
"""


def write_config(tmp_path, board, clock, duration=2.0):
    f = tmp_path / f"daemon-{clock}.toml"
    f.write_text(CONFIG.format(url=board.url, params=tmp_path / "orig.json", clock=clock, duration=duration))
    return str(f)


def test_world_clock_never_steps_back_when_started_after_a_slow_open():
    """sim/world.py: the realtime clock runs from construction; start_realtime() (after the
    drivers opened) brings the physics up to it instead of stepping it back."""
    w = SimWorld(load_vehicle(None), clock="realtime")
    w.advance_to(0.0)
    t_open = w.now()
    time.sleep(1.0)                          # what a driver's open() takes meanwhile
    before = w.now()
    w.start_realtime()
    after = w.now()
    assert after >= before > t_open + 0.9
    assert w.t >= before                     # the physics state starts at the clock


@pytest.mark.e2e
def test_fast_clock_with_a_real_device_is_refused_at_check_and_at_start(tmp_path, capsys):
    with ArduSubBoard.tcp() as board:
        cfg = write_config(tmp_path, board, "fast")
        assert main(["run", "--config", cfg, "--check"]) == 2
        err = capsys.readouterr().err
        assert "sim.clock" in err and "drivers.thrusters = 'mavlink'" in err and "--realtime" in err
        assert main(["run", "--config", cfg, "--quiet"]) == 2
        err = capsys.readouterr().err
        assert "sim.clock" in err
        assert "neutral" not in err                 # never two verdicts: nothing was opened
        assert board.rx_counts == {}                # the driver never talked to the board
        rt = write_config(tmp_path, board, "realtime")
        assert main(["run", "--config", rt, "--check"]) == 0


@pytest.mark.e2e
@pytest.mark.realtime
def test_realtime_mission_with_a_slow_opening_real_board_completes(tmp_path, capsys):
    """The issue's run: --realtime, simulated attitude and position, the mavlink driver on a
    board that takes seconds to open.  The mission completes; the driver's clock never went back."""
    from liva_fsw.app.daemon import Daemon, run_daemon
    from liva_fsw.app.daemon.config import load_daemon_config
    from liva_fsw.sim.backend import SimBackend
    with ArduSubBoard.tcp() as board:
        cfg = load_daemon_config(write_config(tmp_path, board, "realtime", duration=2.0))
        backend = SimBackend(cfg)
        d = Daemon(cfg, backend=backend, quiet=True)
        samples, stop = [], threading.Event()

        def sample():                            # the driver's clock, all through start-up and flight
            while not stop.is_set():
                samples.append(d.thrusters.clock())
                time.sleep(0.002)
        th = threading.Thread(target=sample, daemon=True)
        th.start()
        try:
            code = run_daemon(d)
        finally:
            stop.set()
            th.join(2)
        assert d.thrusters.stats()["open_s"] > 1.0        # the board took its time (list, probe)
        steps = [b - a for a, b in zip(samples, samples[1:])]
        assert min(steps) >= 0.0, min(steps)             # never backwards
        assert d.thrusters.stats()["clock_steps_back"] == 0
        fs = [e["message"] for e in d.events if e.get("kind") == "failsafe"]
        assert code == 0 and d.stop_reason == "mission complete", (d.stop_reason, fs)
        assert d.missions_completed == 1 and d.neutral_confirmed
