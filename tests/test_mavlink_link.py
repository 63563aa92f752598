"""The MAVLink driver on the paths a real ArduSub took it down (issue 12), against the simulated
board over TCP (like SITL's SERIAL0), UDP and a pty.

Each test says which twin behaviour it relies on.  No wall-clock thresholds: a hang is detected
by a thread that does not finish within a generous bound (the old driver blocked for minutes),
time limits are read from the driver's own stamps, rates are counted per board heartbeat.
"""
import logging
import os
import socket
import threading
import time

os.environ["MAVLINK20"] = "1"
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from liva_fsw.core.ports import DriverError  # noqa: E402
from liva_fsw.drivers.mavlink import MavlinkAttitude, MavlinkThrusters  # noqa: E402
from liva_fsw.sim.ardusub import ArduSubBoard  # noqa: E402
from polling import drive, wait_until  # noqa: E402

pytestmark = pytest.mark.e2e

SERVO_OUTPUT_RAW = 36


def opts(board, tmp_path, **kw):
    o = {"url": board.url, "params_file": str(tmp_path / "orig.json"), "neutral_confirm_timeout_s": 3.0}
    o.update(kw)
    return o


def heartbeats_since(board, t):
    return sum(1 for th, _ in board.heartbeat_log if th > t)


@pytest.mark.parametrize("kind", ["tcp", "udp", "pty"])
def test_drive_and_neutral_over_every_transport(kind, tmp_path):
    """Twin: the same board on TCP (SITL's SERIAL0), UDP and a pty at 115200 baud."""
    with getattr(ArduSubBoard, kind)() as board:
        with MavlinkThrusters(opts(board, tmp_path, rate_hz=100)) as drv:
            assert drive(drv, np.full(6, 1620.0), lambda: np.all(board.outputs[:6] == 1620))
            assert drv.link_ok() and not drv.output_mismatch()
            assert drv.stats()["transport"] == {"tcp": "tcp", "udp": "udp", "pty": "serial"}[kind]
        assert np.all(board.outputs[:6] == 1500)


class _Blackhole:
    """A listening socket whose accept queue is full: a connect to it neither succeeds nor fails
    for about two minutes (the SYNs are dropped), so any blocking reconnect hangs."""

    def __init__(self, port):
        self.ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.ls.bind(("127.0.0.1", port))
        self.ls.listen(0)
        self.fill = []
        for _ in range(4):                       # fill the queue; further SYNs are dropped
            c = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            c.setblocking(False)
            c.connect_ex(("127.0.0.1", port))
            self.fill.append(c)

    def close(self):
        for c in self.fill:
            c.close()
        self.ls.close()


def test_tcp_loss_never_blocks_command_and_is_reported_in_time(tmp_path, capfd):
    """Twin: a TCP board that goes away (reboot: the connection is reset and the port stops
    listening).  While the port swallows connection attempts (a blocking reconnect would hang),
    command() keeps returning at once, the loss is reported within link_timeout_s by the
    driver's own stamps, no connection attempt is made off the driver's I/O thread, nothing is
    printed, and once the board is back the streams are asked for again at once."""
    attempts = []
    real_connect, real_connect_ex = socket.socket.connect, socket.socket.connect_ex

    def rec(fn):
        def wrapper(self, addr, *a):
            if isinstance(addr, tuple) and addr[1] == port:
                attempts.append((threading.current_thread().name, time.monotonic()))
            return fn(self, addr, *a)
        return wrapper
    events = []
    with ArduSubBoard.tcp() as board:
        port = board.transport.port
        drv = MavlinkThrusters(opts(board, tmp_path, link_timeout_s=0.5), on_link_change=events.append)
        drv.open()
        try:
            assert drive(drv, np.full(6, 1650.0), lambda: np.all(board.outputs[:6] == 1650))
            last_rx = drv.stats()["last_rx_t"]
            board.reboot(600.0)                  # gone: connection reset, the port refuses
            hole = _Blackhole(port)              # ... and now swallows connection attempts
            socket.socket.connect, socket.socket.connect_ex = rec(real_connect), rec(real_connect_ex)
            try:
                calls = {"n": 0}

                def control_loop():              # the daemon's control thread at ~1 kHz
                    t_end = time.monotonic() + 3.0
                    while time.monotonic() < t_end:
                        drv.command(np.full(6, 1650.0))
                        calls["n"] += 1
                        time.sleep(0.001)
                th = threading.Thread(target=control_loop, daemon=True)
                th.start()
                th.join(60.0)                    # the old driver sat in pymavlink's reconnect here
                assert not th.is_alive(), "command() blocked on the lost TCP link"
                assert calls["n"] > 100
                assert wait_until(lambda: False in events)
                assert drv.link_lost_t - last_rx <= 0.5 + 0.3, drv.link_lost_t - last_rx
                assert drv.holding_neutral
                assert attempts and all(name.startswith("mavlink-io") for name, _ in attempts), attempts
            finally:
                hole.close()
            n_req = len(board.interval_requests)
            board._reboot_until = board.clock()  # the board is back
            assert wait_until(lambda: drv.link_ok() and events[-1] is True, 10.0), (events, drv.stats())
            t_boot = board.boot_t
            req = [t for t, _, mid, _ in board.interval_requests[n_req:] if mid == SERVO_OUTPUT_RAW]
            assert req, "SERVO_OUTPUT_RAW was not asked for again"
            # asked for before the board's second heartbeat since it came back (not after a back-off)
            assert heartbeats_since(board, t_boot) - heartbeats_since(board, req[0]) <= 1
            assert wait_until(drv.resume)
            assert drive(drv, np.full(6, 1640.0), lambda: np.all(board.outputs[:6] == 1640))
        finally:
            socket.socket.connect, socket.socket.connect_ex = real_connect, real_connect_ex
            drv.close()
    out = capfd.readouterr()
    assert out.out == "", out.out                 # pymavlink printed "EOF on TCP socket", "sleeping"...


@pytest.mark.parametrize("kind", ["tcp", "udp"])
def test_reboot_streams_asked_again_at_once_and_no_flapping_on_heartbeats(kind, tmp_path):
    """Twin: a reboot forgets the streams; ``ignore_message_intervals`` (a board that accepts the
    requests and streams nothing) leaves only the 1 Hz HEARTBEAT.  The driver reports the
    reboot once, judges the link by heartbeats until streams flow (no flapping), asks for the
    streams at once and keeps asking, and refuses to resume without a report of neutral."""
    events = []
    with getattr(ArduSubBoard, kind)() as board:
        with MavlinkThrusters(opts(board, tmp_path), on_link_change=events.append) as drv:
            assert drive(drv, np.full(6, 1700.0), lambda: board.clock() - board.boot_t > 1.5)
            board.ignore_message_intervals = True
            n_req = len(board.interval_requests)
            board.reboot(0.3)
            assert wait_until(lambda: False in events)
            assert wait_until(lambda: events[-1] is True, 10.0), events
            t_back = board.boot_t
            # four heartbeats with nothing else: the old driver flapped (lost 0.5 s after each one)
            assert wait_until(lambda: heartbeats_since(board, t_back) >= 4, 10.0)
            assert events == [False, True], events
            assert drv.link_ok() and drv.holding_neutral and not drv.resume()
            req = [t for t, _, mid, _ in board.interval_requests[n_req:] if mid == SERVO_OUTPUT_RAW]
            assert req and heartbeats_since(board, t_back) - heartbeats_since(board, req[0]) <= 1
            assert len(req) >= 2                       # and again while nothing flows
            board.ignore_message_intervals = False
            assert wait_until(drv.resume, 10.0)
            assert drive(drv, np.full(6, 1620.0), lambda: np.all(board.outputs[:6] == 1620))
            assert events == [False, True]


def test_tcp_network_drop_reconnects_and_keeps_neutral_until_resume(tmp_path):
    """Twin: the TCP connection is reset but the board stays up (its link keeps the streams)."""
    events = []
    with ArduSubBoard.tcp() as board:
        with MavlinkThrusters(opts(board, tmp_path), on_link_change=events.append) as drv:
            assert drive(drv, np.full(6, 1700.0), lambda: np.all(board.outputs[:6] == 1700))
            board.drop_connections()
            assert wait_until(lambda: events[:1] == [False])
            assert wait_until(lambda: events[-1] is True, 10.0)
            assert board.transport.accepts == 2 and drv.stats()["reconnects"] == 1
            n = len(board.override_log)
            assert drive(drv, np.full(6, 1700.0), lambda: len(board.override_log) > n + 10)
            assert all(f[:6] == (1500,) * 6 for _, _, f in list(board.override_log)[n:])
            assert wait_until(drv.resume)
            assert drive(drv, np.full(6, 1700.0), lambda: np.all(board.outputs[:6] == 1700))


def test_open_probes_only_parameters_the_board_has_and_reads_the_list_once(tmp_path):
    """Twin: ArduSub 4.6.0-dev has no FS_GCS_TIMEOUT and 1363 parameters; it answers
    AUTOPILOT_VERSION.  The list is read at the first open and cached by firmware; FS_GCS_TIMEOUT
    is never asked for (the old driver asked 6 times, 3 s); a build that has it gets it set."""
    with ArduSubBoard.udp() as board:
        with MavlinkThrusters(opts(board, tmp_path)) as drv:
            assert drv.stats()["param_names"].startswith("read from the board")
        assert not any(name == "FS_GCS_TIMEOUT" for _, name in board.param_reads)
        assert len(board.param_lists) == 1
        with MavlinkThrusters(opts(board, tmp_path)) as drv:
            assert drv.stats()["param_names"].startswith("cached")
        assert len(board.param_lists) == 1           # not read again
        assert not any(name == "FS_GCS_TIMEOUT" for _, name in board.param_reads)
    with ArduSubBoard.udp(fs_gcs_timeout_param=True) as board:   # another firmware's parameter set
        with MavlinkThrusters(opts(board, tmp_path, fs_gcs_timeout_s=2.0)):
            assert board.param("FS_GCS_TIMEOUT") == 2.0


def test_slow_serial_line_probes_by_name_and_reports_no_outage_at_open(tmp_path):
    """Twin: the pty's UART rate (9600 baud: 960 bytes/s) and ArduSub's 1363 parameters.  Reading
    the list would take minutes on this line and (in the old code) filled it for 58 s of a 61 s
    open(), starving the streams so that the driver took two heartbeats without a stream message
    for a reboot and reported an outage.  Now the list is not read on a line this slow (the
    optional FS_GCS_TIMEOUT is probed by name and skipped), and open() reports no outage."""
    with ArduSubBoard.pty(baud=9600) as board:
        drv = MavlinkThrusters(opts(board, tmp_path, baud=9600, fs_pilot_input=0, link_timeout_s=1.0,
                                    neutral_confirm_timeout_s=5.0))
        drv.open()
        try:
            st = drv.stats()
            assert st["param_names"].startswith("the parameter list was not read"), st["param_names"]
            assert board.param_lists == []                 # never asked for the list
            assert any(name == "FS_GCS_TIMEOUT" for _, name in board.param_reads)   # probed by name
            assert board.param("SERVO1_FUNCTION") == 51 and drv.neutral_confirmed
            assert drv.link_losses == 0 and st["board_reboots"] == 0, st
        finally:
            drv.close()


def test_set_servo_on_motor_outputs_is_refused_at_open(tmp_path):
    """Twin: ArduSub's default SERVO1..6_FUNCTION (Motor1..6) refuse DO_SET_SERVO, and the
    disarmed Motor outputs sit at 1500 (which looked like a confirmed neutral)."""
    with ArduSubBoard.udp() as board:
        drv = MavlinkThrusters(opts(board, tmp_path, profile="set-servo", fs_pilot_input=0))
        with pytest.raises(DriverError, match=r"SERVO1_FUNCTION = 33 \(Motor1\)"):
            drv.open()
        assert not drv.is_open and drv.output() is None
        assert board.cmd_counts.get(183, 0) == 0       # no DO_SET_SERVO was sent to flood the board


def test_refused_set_servo_commands_are_rate_limited(tmp_path):
    """Twin: DO_SET_SERVO refused (result 4) on an output whose function became Motor3 behind the
    driver's back; each refusal floods every link with a STATUSTEXT.  The driver backs off to one
    update a second (old: 50 updates x 6 commands a second, ~2750 refusals in 9 s measured)."""
    params = {f"SERVO{n}_FUNCTION": 0 for n in range(1, 9)}
    with ArduSubBoard.udp(params=params) as board:
        with MavlinkThrusters(opts(board, tmp_path, profile="set-servo", servo_outputs=[3, 4, 5, 6, 7, 8],
                                   fs_pilot_input=0)) as drv:
            assert drive(drv, np.full(6, 1600.0), lambda: list(board.outputs[2:8]) == [1600] * 6)
            board.set_param("SERVO3_FUNCTION", 35)
            assert drive(drv, np.full(6, 1610.0), lambda: drv.stats()["ack_failures"] > 0)
            t0, n0 = board.clock(), board.cmd_counts.get(183, 0)
            assert drive(drv, np.full(6, 1610.0), lambda: heartbeats_since(board, t0) >= 4, 10.0)
            n = board.cmd_counts.get(183, 0) - n0
            assert n <= 6 * (4 + 2), n                # about one update (6 commands) per second
            assert drv.output_mismatch() or drv.stats()["ack_failures"] > 0
            board.set_param("SERVO3_FUNCTION", 0)
            assert drive(drv, np.full(6, 1620.0), lambda: list(board.outputs[2:8]) == [1620] * 6, 10.0)


def test_invalid_depth_is_said_once_with_its_value_and_counted(tmp_path, caplog):
    """Twin option depth_sensor=False: SCALED_PRESSURE2 press_abs -57617 hPa, as SITL without an
    external depth sensor reported; the old driver dropped every sample silently."""
    caplog.set_level(logging.INFO, "liva_fsw.drivers.mavlink")
    with ArduSubBoard.udp(depth_sensor=False) as board:
        with MavlinkAttitude({"url": board.url, "pressure_rate_hz": 20}) as att:
            assert wait_until(lambda: att.stats()["pressure_rejected"] >= 5)
            assert att.depth() is None
            st = att.stats()
            assert st["pressure_last_bad_hpa"] == pytest.approx(-57617.0) and st["pressure_samples"] == 0
    said = [r for r in caplog.records if "SCALED_PRESSURE2" in r.getMessage() and "-57617" in r.getMessage()]
    assert len(said) == 1 and said[0].levelno == logging.WARNING


def test_board_apply_rate_is_measured_not_assumed(tmp_path):
    """Twin: ArduSub 4.6 applies overrides every 400 Hz main-loop pass; ``apply_rate_hz=50``
    models a 50 Hz passthrough.  The driver measures it at open() and sends at what the board
    applies (the old one assumed 50 Hz whatever the board)."""
    with ArduSubBoard.udp() as board:
        with MavlinkThrusters(opts(board, tmp_path, rate_hz=200.0)) as drv:
            m = drv.stats()["board_rate"]
            assert m["keeps_up"] and drv.send_rate_hz == 200.0
            assert np.all(board.outputs[:6] == 1500)        # the probe stayed inside 2 us of neutral
            probe = [f[0] for _, _, f in board.override_log]
            assert max(abs(v - 1500) for v in probe) <= 2
    with ArduSubBoard.udp(apply_rate_hz=50) as board:
        with MavlinkThrusters(opts(board, tmp_path, rate_hz=200.0)) as drv:
            m = drv.stats()["board_rate"]
            assert not m["keeps_up"] and 30.0 <= drv.send_rate_hz <= 70.0, m
    with ArduSubBoard.udp() as board:                       # a per-board setting: no measurement
        with MavlinkThrusters(opts(board, tmp_path, rate_hz=200.0, board_rate_hz=80)) as drv:
            assert drv.send_rate_hz == 80.0 and drv.stats()["board_rate"] is None


def test_a_clock_stepping_back_does_not_starve_the_board(tmp_path):
    """A clock re-anchored backwards after open() (the daemon's world clock did: 5 s back)
    left the old driver's next send slot seconds in the future; the board got nothing."""
    offset = {"s": 0.0}

    def clock():
        return time.monotonic() + offset["s"]
    with ArduSubBoard.udp() as board:
        with MavlinkThrusters(opts(board, tmp_path, link_timeout_s=1.0), clock=clock) as drv:
            assert drive(drv, np.full(6, 1600.0), lambda: np.all(board.outputs[:6] == 1600))
            offset["s"] = -30.0
            assert drive(drv, np.full(6, 1650.0), lambda: np.all(board.outputs[:6] == 1650))
            assert drv.stats()["clock_steps_back"] >= 1


def test_unrequested_messages_and_a_second_gcs_do_not_disturb_the_driver(tmp_path):
    """Twin: STATUSTEXT bursts, PARAM_VALUE, TIMESYNC, GPS_GLOBAL_ORIGIN, HOME_POSITION at start
    and a monitor's heartbeats routed to the driver's link (a second GCS on the board)."""
    from pymavlink import mavutil
    with ArduSubBoard.tcp() as board:
        mon_link = board.add_tcp()
        mon = mavutil.mavlink_connection(mon_link.url, source_system=254, source_component=190)
        try:
            mon.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            with MavlinkThrusters(opts(board, tmp_path)) as drv:
                assert drv.link.target_system == 1
                for _ in range(3):
                    mon.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID,
                                           0, 0, 0)
                assert drive(drv, np.full(6, 1580.0), lambda: np.all(board.outputs[:6] == 1580))
                assert drv.link_losses == 0 and not drv.output_mismatch()
        finally:
            mon.close()
