"""MavlinkThrusters / MavlinkAttitude against the simulated ArduSub board over real UDP."""
import json
import logging
import os
import subprocess
import sys
import time

os.environ["MAVLINK20"] = "1"
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from liva_fsw.core.config import ConfigError  # noqa: E402
from liva_fsw.core import registry  # noqa: E402
from liva_fsw.core.ports import DriverError  # noqa: E402
from liva_fsw.drivers.mavlink import MavlinkAttitude, MavlinkThrusters  # noqa: E402
from liva_fsw.sim.ardusub import ArduSubBoard  # noqa: E402
from polling import wait_until, drive  # noqa: E402


@pytest.fixture
def board():
    b = ArduSubBoard.udp(vehicle_state=lambda t: {"euler": (0.1, -0.2, 3.0), "rates": (0.01, 0.02, -0.03),
                                                  "depth_m": 1.5}).start()
    yield b
    b.close()


def opts(board, tmp_path, **kw):
    # link_timeout_s at its 1 s maximum: a loaded CI machine must not fake a link loss in tests that
    # are not about link loss (tests/test_mavlink_safety.py runs with the 0.5 s default)
    o = {"url": board.url, "params_file": str(tmp_path / "orig.json"), "neutral_confirm_timeout_s": 2.0,
         "link_timeout_s": 1.0}
    o.update(kw)
    return o


def test_registered():
    assert registry.load("thrusters", "mavlink") is MavlinkThrusters
    assert registry.load("attitude", "mavlink") is MavlinkAttitude


@pytest.mark.e2e
def test_open_configures_board_saves_originals_and_says_so(board, tmp_path, caplog):
    caplog.set_level(logging.WARNING, "liva_fsw.drivers.mavlink")
    drv = MavlinkThrusters(opts(board, tmp_path, fs_pilot_timeout_s=0.7))
    drv.open()
    try:
        for n in range(1, 7):
            assert board.param(f"SERVO{n}_FUNCTION") == 50 + n
        assert board.param("FS_PILOT_INPUT") == 1 and board.param("FS_PILOT_TIMEOUT") == pytest.approx(0.7)
        assert board.param("FS_GCS_ENABLE") == 2
        assert np.all(board.outputs[:6] == 1500)          # open() ends with neutral, confirmed
        assert drv.neutral_confirmed
        saved = json.loads((tmp_path / "orig.json").read_text())
        (key, orig), = saved.items()
        assert orig["SERVO1_FUNCTION"] == 33 and orig["FS_PILOT_TIMEOUT"] == 3.0
        assert "RECONFIGURED" in caplog.text
    finally:
        drv.close()
    assert "VEHICLE LEFT RECONFIGURED" in caplog.text
    # a second run must not take our own settings for the board's originals
    drv = MavlinkThrusters(opts(board, tmp_path))
    drv.open()
    try:
        assert json.loads((tmp_path / "orig.json").read_text())[key]["SERVO1_FUNCTION"] == 33
        assert "SERVO1_FUNCTION" in drv.changed_params
        restored = drv.restore_params()
        assert "SERVO1_FUNCTION" in restored
        assert board.param("SERVO1_FUNCTION") == 33 and board.param("FS_PILOT_TIMEOUT") == 3.0
    finally:
        drv.close()        # outputs are Motor1..6 again: disarmed, they sit at trim (1500)
    assert json.loads((tmp_path / "orig.json").read_text()) == {}


@pytest.mark.e2e
def test_channel_map_reversal_and_output_readback(board, tmp_path):
    drv = MavlinkThrusters(opts(board, tmp_path, rc_channels=[3, 4, 5, 6, 1, 2], servo_outputs=[1, 2, 3, 4, 7, 8],
                                reversed=[False, True, False, False, False, False],
                                pwm_min_us=[1100, 1100, 1200, 1100, 1100, 1100]))
    with drv:
        assert board.param("SERVO7_FUNCTION") == 51 and board.param("SERVO1_FUNCTION") == 53
        cmd = np.array([1600.0, 1600.0, 1150.0, 1510.0, 1700.0, 1800.0])
        assert drive(drv, cmd, lambda: drv.output() is not None and np.allclose(drv.output(), [1600, 1600, 1200, 1510, 1700, 1800]))
        out = board.outputs
        assert out[0] == 1600 and out[1] == 1400          # thruster 2 reversed about neutral
        assert out[2] == 1200                               # clamped to its own pwm_min
        assert out[6] == 1700 and out[7] == 1800
        assert out[4] == 1500 and out[5] == 1500            # outputs 5, 6 are still Motor5/6 (trim)
        assert not drv.output_mismatch()
    assert np.all(board.outputs[[0, 1, 2, 3, 6, 7]] == 1500)


@pytest.mark.e2e
@pytest.mark.realtime
def test_driver_reports_what_went_on_the_wire(board, tmp_path):
    """sent_seq / sent_pwm / sent_t describe each transmitted override (thruster order, before
    reversal), so the daemon's F_hat records the command when it really left, not when it was
    handed over; commands handed over between two send slots are never reported as sent."""
    drv = MavlinkThrusters(opts(board, tmp_path, reversed=[False, True, False, False, False, False]))
    with drv:
        cmd = np.array([1600.0, 1600.0, 1550.0, 1510.0, 1700.0, 1450.0])
        assert drive(drv, cmd, lambda: np.allclose(drv.sent_pwm, cmd))
        seq0, t0 = drv.sent_seq, drv.sent_t
        assert seq0 > 0 and np.isfinite(t0)
        # reversal applies on the wire only (the board applies it within its ~50 Hz cycle)
        assert drive(drv, cmd, lambda: board.outputs[1] == 1400)
        n_handed = 0
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            drv.command(cmd)
            n_handed += 1
            time.sleep(0.001)
        sent = drv.sent_seq - seq0
        assert 0 < sent < n_handed                           # the wire runs at the send rate
        assert sent <= drv.send_rate_hz * 0.5 * 1.5 + 2
        assert drv.sent_t > t0


@pytest.mark.e2e
def test_mismatch_is_reported(board, tmp_path):
    with MavlinkThrusters(opts(board, tmp_path)) as drv:
        board.set_param("SERVO3_FUNCTION", 35)             # someone re-assigned output 3 behind our back
        assert drive(drv, np.full(6, 1650.0), drv.output_mismatch)
        assert drv.stats()["mismatches"] >= 1
        board.set_param("SERVO3_FUNCTION", 53)
        assert drive(drv, np.full(6, 1650.0), lambda: not drv.output_mismatch())


@pytest.mark.e2e
def test_stale_command_falls_back_to_neutral(board, tmp_path):
    with MavlinkThrusters(opts(board, tmp_path, command_timeout_s=0.1)) as drv:
        assert drive(drv, np.full(6, 1700.0), lambda: np.all(board.outputs[:6] == 1700))
        # the caller stops calling command(): the driver's own thread sends neutral
        assert wait_until(lambda: np.all(board.outputs[:6] == 1500))


@pytest.mark.e2e
def test_close_without_confirmation_is_a_loud_error(board, tmp_path):
    drv = MavlinkThrusters(opts(board, tmp_path, neutral_confirm_timeout_s=0.3))
    drv.open()
    assert drive(drv, np.full(6, 1700.0), lambda: np.all(board.outputs[:6] == 1700))
    board.silence(True)
    with pytest.raises(DriverError, match="NEUTRAL NOT CONFIRMED"):
        drv.close()
    assert not drv.is_open


@pytest.mark.realtime          # waits out connect_timeout_s on the wall clock
def test_no_board_is_a_clear_error(tmp_path):
    import socket
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        drv = MavlinkThrusters({"url": f"udpout:127.0.0.1:{s.getsockname()[1]}", "connect_timeout_s": 0.3,
                                "params_file": str(tmp_path / "o.json")})
        with pytest.raises(DriverError, match="no heartbeat"):
            drv.open()
    finally:
        s.close()


@pytest.mark.e2e
def test_board_reboot_latches_neutral_until_resume(board, tmp_path):
    changes = []
    with MavlinkThrusters(opts(board, tmp_path), on_link_change=changes.append) as drv:
        assert drive(drv, np.full(6, 1700.0), lambda: np.all(board.outputs[:6] == 1700))
        # a board that has been up for a while (a reboot shows as its boot time going backwards)
        assert drive(drv, np.full(6, 1700.0), lambda: board.clock() - board.boot_t > 1.5)
        board.reboot(0.2)                       # quicker than the link timeout
        assert wait_until(lambda: False in changes)
        assert wait_until(lambda: changes[-1] is True)   # reported as lost, then restored
        assert drive(drv, np.full(6, 1700.0), lambda: drv.link_ok() and np.all(board.outputs[:6] == 1500), 8.0), \
            ("not back at neutral", board.outputs, drv.stats(), changes)
        assert drv.holding_neutral
        assert wait_until(drv.resume)
        assert drive(drv, np.full(6, 1700.0), lambda: np.all(board.outputs[:6] == 1700)), \
            ("no thrust after resume", board.outputs, drv.stats(), changes)


@pytest.mark.e2e
def test_set_servo_profile_on_plain_pwm_board(tmp_path):
    params = {f"SERVO{n}_FUNCTION": 0 for n in range(1, 9)}
    with ArduSubBoard.udp(params=params) as b:
        with MavlinkThrusters(opts(b, tmp_path, profile="set-servo", servo_outputs=[3, 4, 5, 6, 7, 8],
                                   fs_pilot_input=0)) as drv:
            assert drive(drv, np.array([1600.0, 1610, 1620, 1630, 1640, 1650]),
                         lambda: list(b.outputs[2:8]) == [1600, 1610, 1620, 1630, 1640, 1650])
            assert list(b.outputs[:2]) == [0, 0]
            assert b.rx_counts.get("RC_CHANNELS_OVERRIDE", 0) == 0
            assert drv.stats()["ack_failures"] == 0
        assert list(b.outputs[2:8]) == [1500] * 6


@pytest.mark.e2e
def test_battery_telemetry(board, tmp_path):
    with MavlinkThrusters(opts(board, tmp_path)) as drv:
        assert drive(drv, np.full(6, 1700.0), lambda: drv.battery.get("current_a", 0) > 10)
        assert drv.battery["voltage_v"] == pytest.approx(12.6)           # SITL's battery (twin item 5)
        assert drv.battery["current_a"] == pytest.approx(board.current_a(), abs=0.02)


@pytest.mark.e2e
@pytest.mark.parametrize("message", ["ATTITUDE", "ATTITUDE_QUATERNION"])
def test_attitude_and_depth_share_the_link(board, tmp_path, message):
    t_before = time.monotonic()
    with MavlinkThrusters(opts(board, tmp_path)) as thr, \
            MavlinkAttitude({"url": board.url, "message": message}) as att:
        assert att.link is thr.link
        assert wait_until(lambda: att.latest() is not None and att.depth() is not None)
        s = att.latest()
        assert s.t >= t_before
        assert np.allclose(s.euler, [0.1, -0.2, 3.0], atol=1e-5) and np.allclose(s.rates, [0.01, 0.02, -0.03], atol=1e-6)
        assert att.depth()[1] == pytest.approx(1.5, abs=1e-3)


@pytest.mark.e2e
def test_config_errors_name_the_key(board):
    with pytest.raises(ConfigError, match="profile"):
        MavlinkThrusters({"url": board.url, "profile": "pwm"})
    with pytest.raises(ConfigError, match="rc_channels"):
        MavlinkThrusters({"url": board.url, "rc_channels": [1, 1, 2, 3, 4, 5]})
    with pytest.raises(ConfigError, match="pwm_max_us"):
        MavlinkThrusters({"url": board.url, "pwm_max_us": 65535})
    with pytest.raises(ConfigError, match="baud"):
        MavlinkThrusters({"url": "/dev/null", "baud": 1200, "profile": "set-servo"})
    with pytest.raises(ConfigError, match="url"):
        MavlinkThrusters({})


@pytest.mark.subprocess
def test_mavlink2_even_if_mavutil_was_imported_for_mavlink1():
    code = ("import os; os.environ.pop('MAVLINK20', None)\n"
            "from pymavlink import mavutil; assert mavutil.mavlink.WIRE_PROTOCOL_VERSION == '1.0'\n"
            "import liva_fsw.drivers.mavlink as m; print(m.mavlink.WIRE_PROTOCOL_VERSION)\n")
    env = {k: v for k, v in os.environ.items() if k != "MAVLINK20"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "2.0"


@pytest.mark.e2e
def test_survives_dropped_messages_both_ways(tmp_path):
    with ArduSubBoard.udp(seed=7) as b:
        b.drop_rate = 0.15                  # 15 % of the messages lost in each direction
        with MavlinkThrusters(opts(b, tmp_path, neutral_confirm_timeout_s=5.0)) as drv:
            assert b.param("SERVO1_FUNCTION") == 51          # set-and-verify retried through the losses
            assert drive(drv, np.full(6, 1620.0), lambda: np.all(b.outputs[:6] == 1620))
            assert drv.link_ok()
        assert np.all(b.outputs[:6] == 1500)
        assert b.tx_dropped > 0


@pytest.mark.e2e
def test_warns_about_thrusters_the_pilot_failsafe_cannot_reach(board, tmp_path, caplog):
    drv = MavlinkThrusters(opts(board, tmp_path, rc_channels=[1, 2, 3, 4, 7, 8]))
    assert "only neutralises channels 1-6" in drv.fs_neutral_warning
    drv = MavlinkThrusters(opts(board, tmp_path, pwm_neutral_us=1490))
    assert "1500 us" in drv.fs_neutral_warning
    assert MavlinkThrusters(opts(board, tmp_path)).fs_neutral_warning is None


@pytest.mark.e2e
def test_driver_listening_on_udpin(tmp_path):
    import socket
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    with ArduSubBoard.udp_to(port) as b:
        assert b.url == f"udpin:127.0.0.1:{port}"
        with MavlinkThrusters(opts(b, tmp_path)) as drv:
            assert drive(drv, np.full(6, 1580.0), lambda: np.all(b.outputs[:6] == 1580))


@pytest.mark.e2e
def test_line_noise_is_dropped_and_the_link_survives(tmp_path):
    import random
    rng = random.Random(3)
    with ArduSubBoard.pty(baud=115200, params={"FS_PILOT_INPUT": 0}) as b:
        with MavlinkThrusters(opts(b, tmp_path, baud=115200, neutral_confirm_timeout_s=5.0)) as drv:
            for k in range(60):
                noise = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
                if k % 3 == 0:
                    noise += b"\xfd\x09\x00"          # a truncated MAVLink 2 header start
                b.inject(noise)
                drv.command(np.full(6, 1550.0 + k))
                time.sleep(0.01)
            assert drive(drv, np.full(6, 1640.0), lambda: np.all(b.outputs[:6] == 1640))
            assert drv.link_ok() and drv.link_losses == 0
            assert drv.stats()["rx_errors"] > 0
            assert not drv.output_mismatch()
