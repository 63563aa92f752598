"""Link loss and SIGKILL: what the driver does, and what the (simulated ArduSub) board does.

The acceptance items of issue 4 at the driver level.  Time limits are checked on the driver's own
time stamps (``link_ok(now=...)``), never against the wall clock.
"""
import os
import select
import signal
import subprocess
import sys

os.environ["MAVLINK20"] = "1"
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from liva_fsw.drivers.mavlink import MavlinkThrusters  # noqa: E402
from liva_fsw.sim.ardusub import ArduSubBoard  # noqa: E402
from polling import drive, wait_until  # noqa: E402

pytestmark = pytest.mark.e2e

NEUTRAL = 1500


def board_ticks(board, n):
    """Wait for ``n`` more passes of the board's output task (every 400 Hz main-loop pass)."""
    t0 = board.apply_ticks
    assert wait_until(lambda: board.apply_ticks >= t0 + n, timeout=n * 0.05 + 5)


def test_link_loss_failsafe_and_neutral_first_on_reconnect(tmp_path):
    events = []
    with ArduSubBoard.udp() as board:
        drv = MavlinkThrusters({"url": board.url, "params_file": str(tmp_path / "o.json")},
                               on_link_change=events.append)
        with drv:
            assert drive(drv, np.full(6, 1700.0), lambda: np.all(board.outputs[:6] == 1700))
            assert drv.link_ok()
            board.silence(True)                                  # the cable is pulled mid-stream
            assert drive(drv, np.full(6, 1700.0), lambda: events == [False])   # the failsafe callback fires
            assert not drv.link_ok() and drv.holding_neutral
            assert not drv.resume()                               # refused while the link is down
            # within one second of the last message the driver heard, by its own time stamps:
            last_rx = drv.stats()["last_rx_t"]
            assert drv.link_ok(now=last_rx + 0.01)              # (the link was fine while messages came)
            assert not drv.link_ok(now=last_rx + 1.0)
            # the board keeps its last outputs while it hears nothing (ArduSub, no RC receiver)
            n_rx = len(board.override_log)
            board.silence(False)
            # the control loop keeps asking for thrust: only neutral may reach the board
            assert drive(drv, np.full(6, 1700.0), lambda: drv.link_ok() and events == [False, True])
            board_ticks(board, 240)                           # 0.6 s of output passes
            n_asked = len(board.override_log)
            assert drive(drv, np.full(6, 1700.0), lambda: len(board.override_log) >= n_asked + 10)
            after = list(board.override_log)[n_rx:]
            assert len(after) >= 10
            assert all(f[:6] == (NEUTRAL,) * 6 for _, _, f in after)
            assert np.all(board.outputs[:6] == NEUTRAL)
            assert drv.suppressed > 0 and drv.holding_neutral
            # only the daemon's explicit decision brings thrust back
            assert wait_until(drv.resume)
            assert drive(drv, np.full(6, 1700.0), lambda: np.all(board.outputs[:6] == 1700))


CHILD = r"""
import os, sys, time
os.environ["MAVLINK20"] = "1"
import numpy as np
from liva_fsw.drivers.mavlink import MavlinkThrusters
url, params_file, fs = sys.argv[1], sys.argv[2], int(sys.argv[3])
drv = MavlinkThrusters({"url": url, "params_file": params_file, "fs_pilot_input": fs, "link_timeout_s": 1.0,
                        "fs_pilot_timeout_s": 0.5})
drv.open()
said = False
while True:
    drv.command(np.full(6, 1650.0))
    out = drv.output()
    if not said and out is not None and np.all(out == 1650):
        print("DRIVING", flush=True)
        said = True
    time.sleep(0.005)
"""


def run_and_kill(board, tmp_path, fs_pilot_input):
    env = dict(os.environ, MAVLINK20="1")
    p = subprocess.Popen([sys.executable, "-c", CHILD, board.url, str(tmp_path / "o.json"), str(fs_pilot_input)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    try:
        r, _, _ = select.select([p.stdout], [], [], 60)
        assert r and p.stdout.readline().strip() == b"DRIVING", p.stderr.read().decode()
        assert np.all(board.outputs[:6] == 1650)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
        assert p.returncode == -signal.SIGKILL
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return board.override_log[-1][0]          # when the board last heard the companion


@pytest.mark.subprocess
def test_sigkill_without_pilot_failsafe_board_holds_thrust(tmp_path):
    # twin: SITL (no pilot-input failsafe) with FS_PILOT_INPUT = 0 -- a real board with it off holds too
    with ArduSubBoard.udp() as board:
        t_last = run_and_kill(board, tmp_path, fs_pilot_input=0)
        assert board.param("FS_PILOT_INPUT") == 0
        board_ticks(board, 800)                   # 2 s of board output passes (400 Hz) after the kill
        assert np.all(board.outputs[:6] == 1650)  # the hazard: thrust held indefinitely
        assert board.override_log[-1][0] == t_last
        # a restarted daemon begins with neutral before anything else
        n = len(board.override_log)
        drv = MavlinkThrusters({"url": board.url, "params_file": str(tmp_path / "o.json"), "fs_pilot_input": 0})
        drv.open()
        try:
            first = board.override_log[n][2]
            assert first[:6] == (NEUTRAL,) * 6
            assert np.all(board.outputs[:6] == NEUTRAL)
        finally:
            drv.close()


@pytest.mark.subprocess
def test_sigkill_with_pilot_failsafe_board_returns_to_neutral(tmp_path):
    # twin option: a real board's pilot-input failsafe (SITL compiles it out)
    with ArduSubBoard.udp(pilot_input_failsafe=True) as board:
        t_last = run_and_kill(board, tmp_path, fs_pilot_input=1)
        assert board.param("FS_PILOT_INPUT") == 1 and board.param("FS_PILOT_TIMEOUT") == pytest.approx(0.5)
        assert wait_until(lambda: np.all(board.outputs[:6] == NEUTRAL), 10)
        t_fs = [t for t, text in board.statustexts if text == "Lost manual control"][-1]
        assert t_fs - t_last >= 0.5                # not before FS_PILOT_TIMEOUT
        # the outputs went from 1650 to 1500 in one step, at the failsafe
        held = [t for t, o in board.output_log if o[:6] == (1650,) * 6]
        neutral = [t for t, o in board.output_log if o[:6] == (NEUTRAL,) * 6 and t > t_last]
        assert held and neutral and neutral[0] >= t_fs


@pytest.mark.subprocess
def test_sigkill_with_rc_receiver_holds_for_override_time_then_the_receiver(tmp_path):
    # twin: SITL (no pilot-input failsafe) with an RC receiver giving 1500 on every channel, as
    # ArduSub SITL's simulated receiver did when measured (issue 12): after the SIGKILL the last
    # override holds for RC_OVERRIDE_TIME (3.0 s, ArduSub's default), then the receiver's value
    with ArduSubBoard.udp(rc_receiver=lambda t: [NEUTRAL] * 16) as board:
        assert board.param("RC_OVERRIDE_TIME") == pytest.approx(3.0)
        t_last = run_and_kill(board, tmp_path, fs_pilot_input=0)
        assert wait_until(lambda: np.all(board.outputs[:6] == NEUTRAL), 15)
        log = list(board.output_log)
        back = [t for t, o in log if t > t_last and o[:6] == (NEUTRAL,) * 6][0]
        held = [t for t, o in log if t_last <= t < back and o[:6] != (1650,) * 6]
        assert not held                            # 1650 until the receiver took over, nothing between
        assert back - t_last >= 3.0                # on the board's own clock: not before RC_OVERRIDE_TIME
        assert not any(text == "Lost manual control" for _, text in board.statustexts)
