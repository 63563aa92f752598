"""`liva-fsw sitl`: the tracking mission flown by the daemon with the REAL MAVLink thruster driver
(UDP, 50 Hz RC override to the simulated ArduSub board) and the REAL VN-100 driver (binary output
at 200 Hz over a pty), compared with the same mission in-process (`liva-fsw sim`).

Both the PID and the hybrid fly it.  The hybrid's F_hat (eq. 26) needs the command that really
went out (the MAVLink driver reports each transmitted override, the daemon records it) and, with
a 200 Hz IMU stamped at reception, the wider attitude window of the vehicle gains
(liva_fsw/data/gains/vehicle/); see docs/daemon.md "SITL".

Why they differ, and the bound: the in-process run has the paper's ideal timing (1 kHz sensors and
thrust without latency).  The SITL's thrust reaches the plant through the 50 Hz command path
(~10 ms of driver slot phase, UDP, the board's 50 Hz passthrough: ~25 ms from IMU frame to output
in the median, ~90 ms p99 on a loaded machine), attitude comes at 200 Hz through a pty, and five
threads of one process share the GIL in real time (late and skipped ticks).  The PID's IAE x, y, z
came out within ~1-10 % of the in-process run (12 s, seed 1); the bound (2x + 0.05 m*s) leaves room
for a busier CI machine while still catching a broken actuation path (no thrust, wrong channel
order or sign: the vehicle drifts off, the IAE grows by orders of magnitude or the tracking_error
failsafe aborts the mission).
No wall-clock threshold is asserted.
"""
import json
import os
import subprocess
import sys

import pytest

pytestmark = [pytest.mark.e2e, pytest.mark.realtime]

DURATION = 12.0


@pytest.fixture(scope="module", params=["pid", "hybrid"])
def flight(tmp_path_factory, request):
    d = tmp_path_factory.mktemp("sitl")
    log = d / "sitl.mcap"
    env = dict(os.environ, MAVLINK20="1")
    p = subprocess.run([sys.executable, "-m", "liva_fsw", "sitl", "--controller", request.param,
                        "--duration", str(DURATION), "--json",
                        "--quiet", "--compare", "--latency", "--log", str(log)],
                       capture_output=True, text=True, timeout=240, env=env, cwd=str(d))
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-4000:]
    f = _Flight((json.loads(p.stdout), p.stderr))
    f.log = log
    return f


class _Flight(tuple):
    """(the JSON summary, stderr), and ``.log``: the flight log the SITL wrote."""


@pytest.mark.subprocess
def test_sitl_completes_with_neutral_confirmed(flight):
    out, err = flight
    m = out["sitl"]
    assert m["exit_code"] == 0
    assert m["stop_reason"] == "mission complete", (m["failsafe_events"], err[-3000:])
    assert m["missions_completed"] == 1
    assert m["neutral_confirmed"] is True
    assert m["mission_s"] == pytest.approx(DURATION, abs=0.1)
    # the peers were really on the path: the board heard our overrides (none refused), the
    # VN-100 driver read binary frames at the configured rate and baud
    assert m["board"]["overrides_received"] > 10 * DURATION and m["board"]["rejected_overrides"] == 0
    assert m["drivers"]["thrusters"]["profile"] == "rc-override"
    att = m["drivers"]["attitude"]
    assert att["output"] == "binary" and att["baud"] == 921600
    assert att["frames_binary"] > 100 * DURATION
    assert "simulated ArduSub board: MAVLink 2 on UDP 127.0.0.1:" in err
    assert "VN-100: serial port /dev/" in err


@pytest.mark.subprocess
def test_sitl_tracks_like_the_inprocess_run(flight):
    out, _ = flight
    s, ip = out["sitl"]["iae"], out["inprocess"]["iae"]
    assert out["sitl"]["stop_reason"] == "mission complete", out["sitl"]["failsafe_events"]
    assert out["inprocess"]["status"] == "ok"
    for a in ("x", "y", "z"):
        assert s[a] <= 2.0 * ip[a] + 0.05, (a, s[a], ip[a])
        assert s[a] >= 0.3 * ip[a], (a, s[a], ip[a])     # the same flight, not an empty log


@pytest.mark.subprocess
def test_sitl_latency_probe_matched_commands(flight):
    out, _ = flight
    lat = out["latency"]
    assert lat["imu_frame_to_board_rx"]["n"] > 5 * DURATION
    # causality only (no timing threshold): a PWM reaches the board after the IMU frame it used
    assert lat["imu_frame_to_board_rx"]["median_ms"] > 0


def test_board_lost_mid_mission_failsafe_then_neutral_on_reconnect(tmp_path):
    """Issue 4's link-loss acceptance, through the daemon and the REAL MAVLink driver: the simulated
    board goes silent mid-mission; the daemon's lost-link failsafe fires within 1 s (daemon clock);
    when the board comes back, every override it receives carries neutral on the thruster
    channels, because nothing resumes thrust without a new command."""
    import threading
    import time

    from liva_fsw.app.sitl import Sitl
    from polling import wait_until
    s = Sitl(controller="pid", duration_s=60.0, quiet=True, log_path=str(tmp_path / "lost.mcap"))
    marks: dict = {}
    try:
        s.start_peers()
        d = s.make_daemon()

        def failsafes():
            return [e for e in d.events if e.get("kind") == "failsafe"]

        def operator():
            wait_until(lambda: d.t_mission_now >= 2.0, 60)     # 2 s into the mission (daemon clock)
            marks["t_silence"] = d.clock.now()
            s.board.silence(True)
            if wait_until(failsafes, 60):
                marks["failsafe"] = failsafes()[0]
            time.sleep(0.5)             # the board stays away a while after the failsafe (real time on purpose)
            marks["n_before_reconnect"] = len(s.board.override_log)
            s.board.silence(False)

        th = threading.Thread(target=operator, daemon=True)
        th.start()
        code = s.fly()
        th.join(10)
    finally:
        s.close()
    assert "failsafe" in marks, "no failsafe fired"
    fs = marks["failsafe"]
    assert "link" in fs["message"].lower(), fs["message"]
    assert fs["t"] - marks["t_silence"] <= 1.0, (fs["t"] - marks["t_silence"], fs["message"])
    after = list(s.board.override_log)[marks["n_before_reconnect"]:]
    assert len(after) > 5, "the board heard nothing after it came back"
    assert all(all(v == 1500 for v in fields[:6]) for _t, _sys, fields in after)
    assert d.missions_completed == 0 and code is not None


@pytest.mark.subprocess
@pytest.mark.parametrize("monitor", [True, False], ids=["monitor-link", "driver-link"])
def test_sitl_against_an_external_board(tmp_path, monitor):
    """`liva-fsw sitl --board URL`: the same flight against a board outside the process -- here
    the simulated board served on TCP like ArduSub SITL's SERIAL0 (twin: TCP server, a second
    link for the monitor, ArduSub 4.6's defaults), standing in for a real SITL or bench
    autopilot.  The plant flies on that board's SERVO_OUTPUT_RAW (a monitor link at up to 333 Hz,
    or the driver's own link); the board's original parameters come back when the flight ends."""
    from liva_fsw.sim.ardusub import ArduSubBoard
    with ArduSubBoard.tcp() as board:
        mon = board.add_tcp()
        args = [sys.executable, "-m", "liva_fsw", "sitl", "--board", board.url, "--controller", "pid",
                "--duration", "6", "--json", "--quiet", "--latency", "--log", str(tmp_path / "ext.mcap"),
                "--board-params-file", str(tmp_path / "orig.json")]
        if monitor:
            args += ["--monitor", mon.url]
        p = subprocess.run(args, capture_output=True, text=True, timeout=240, cwd=str(tmp_path),
                           env=dict(os.environ, MAVLINK20="1"))
        assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-4000:]
        out = json.loads(p.stdout)
        m = out["sitl"]
        assert m["stop_reason"] == "mission complete", m["failsafe_events"]
        assert m["neutral_confirmed"] is True
        assert m["board"]["external"] == board.url
        rep = m["board"]["monitor"]
        assert rep["shared_with_driver"] is (not monitor) and rep["reports"] > 6 * 40
        assert len(board.override_log) > 6 * 40 and board.rejected_overrides == 0
        assert board.param("SERVO1_FUNCTION") == 33            # restored (restore_on_close)
        assert out["latency"]["imu_frame_to_board_output_seen_by_monitor"]["n"] > 0
        assert all(0 < m["iae"][a] < 1.0 for a in ("x", "y", "z")), m["iae"]


@pytest.mark.subprocess
def test_sitl_log_has_the_daemons_channels_and_schemas(flight):
    """A SITL flight looks like a real one in Foxglove: its log has the daemon's channels with the
    same schemas (issue 14: the same view for simulations), and the mission's metrics."""
    from liva_fsw.app.log.reader import read_flight
    fl = read_flight(flight.log, scene=True)
    assert not fl.truncated and fl.format == "liva-typed-1"
    want = {"/liva/control": "liva_msgs/msg/ControlTick", "/liva/state": "liva_msgs/msg/VehicleState",
            "/liva/timing": "liva_msgs/msg/LoopTiming", "/liva/metrics": "liva_msgs/msg/FlightMetrics",
            "/liva/events": "foxglove.Log", "/tf": "foxglove.FrameTransforms",
            "/liva/scene/pool": "foxglove.SceneUpdate", "/liva/scene/reference_path": "foxglove.SceneUpdate",
            "/liva/scene/flown_path": "foxglove.SceneUpdate"}
    got = {t: c["schema"] for t, c in fl.channels.items()}
    assert {t: got.get(t) for t in want} == want
    # every tick of the loop is on /liva/control (whether the mission completed is the test above's)
    assert fl.channels["/liva/control"]["messages"] > 1000 and len(fl.control) == fl.channels["/liva/control"]["messages"]
    assert len(fl.metrics) > 0 and len(fl.state) > 0

