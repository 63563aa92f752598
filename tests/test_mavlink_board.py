"""The simulated ArduSub board follows ArduSub 4.6.0-dev SITL as measured (issues 4 and 12), over
real UDP, TCP and a pty.

A plain pymavlink connection plays the GCS/companion (and a second one the independent
monitor), so these tests check the board alone.  Each test says which twin behaviour it checks;
the defaults are SITL's (no pilot-input failsafe, no FS_GCS_TIMEOUT, passthrough every 400 Hz
main-loop pass), options select the rest.
"""
import os
import socket
import time

os.environ["MAVLINK20"] = "1"
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from liva_fsw.sim.ardusub import ArduSubBoard, Failsafes  # noqa: E402
from liva_fsw.sim.ardusub.params import ARDUSUB_PARAM_COUNT, ParamTable  # noqa: E402
from liva_fsw.sim.ardusub.transports import TcpTransport  # noqa: E402
from polling import wait_until  # noqa: E402

pytestmark = pytest.mark.e2e

mav = mavutil.mavlink


class Gcs:
    """A minimal MAVLink peer that sends as ``sysid`` to the board."""

    def __init__(self, url, sysid=255, baud=115200):
        self.conn = mavutil.mavlink_connection(url, baud=baud, source_system=sysid, source_component=190)
        self.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        self.seen = []                  # every message received, in order

    def override(self, board, fields, mavlink1=False):
        msg = mav.MAVLink_rc_channels_override_message(1, 1, *fields)
        n0 = len(board.override_log) + board.rejected_overrides
        self.conn.write(msg.pack(self.conn.mav, force_mavlink1=mavlink1))
        assert wait_until(lambda: len(board.override_log) + board.rejected_overrides > n0)
        ticks = board.apply_ticks
        assert wait_until(lambda: board.apply_ticks >= ticks + 2)   # applied by the output pass

    def recv(self, mtype, timeout=3.0, cond=lambda m: True):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.conn.recv_match(blocking=True, timeout=0.1)
            if m is None:
                continue
            self.seen.append(m)
            if m.get_type() == mtype and cond(m):
                return m
        return None

    def saw(self, mtype, cond=lambda m: True):
        return any(m.get_type() == mtype and cond(m) for m in self.seen)

    def interval(self, name, rate_hz):
        self.conn.mav.command_long_send(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                        getattr(mav, f"MAVLINK_MSG_ID_{name}"), 1e6 / rate_hz, 0, 0, 0, 0, 0)
        return self.recv("COMMAND_ACK", cond=lambda m: m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL)

    def close(self):
        self.conn.close()


def ch(*vals, n9=None):
    """18 override fields: the given ch1-8 values (65535 for the rest), ch9-18 = 0 unless given."""
    f = list(vals) + [65535] * (8 - len(vals))
    f += list(n9 or []) + [0] * (10 - len(n9 or []))
    return f


@pytest.fixture
def board():
    params = {f"SERVO{n}_FUNCTION": 50 + n for n in range(1, 11)}   # outputs 1..10 = RCIN1..10
    b = ArduSubBoard.udp(params=params).start()
    yield b
    b.close()


def test_defaults_and_boot_outputs_as_measured():
    """Twin: ArduSub 4.6.0-dev's defaults (item 1) and its outputs at boot (item 7)."""
    with ArduSubBoard.udp() as b:
        assert b.param("FS_PILOT_INPUT") == 2 and b.param("FS_GCS_ENABLE") == 2
        assert "FS_GCS_TIMEOUT" not in b.params
        assert [b.param(f"SERVO{n}_FUNCTION") for n in range(1, 10)] == [33, 34, 35, 36, 37, 38, 0, 7, 59]
        g = Gcs(b.url)
        try:
            g.conn.mav.param_request_read_send(1, 1, b"FS_GCS_TIMEOUT", -1)
            assert g.recv("PARAM_VALUE", timeout=1.0, cond=lambda m: m.param_id == "FS_GCS_TIMEOUT") is None
            assert g.interval("SERVO_OUTPUT_RAW", 50).result == mav.MAV_RESULT_ACCEPTED
            m = g.recv("SERVO_OUTPUT_RAW")
            raw = [getattr(m, f"servo{i}_raw") for i in range(1, 17)]
            assert raw == [1500] * 6 + [0, 1500, 0, 1500] + [0] * 6
        finally:
            g.close()


def test_rcin_outputs_read_zero_without_pilot_input_like_sitl(board):
    """Twin: SITL compiles the pilot-input failsafe out (item 7): RCIN outputs that never had
    input read 0 past FS_PILOT_TIMEOUT, however long."""
    board.set_param("FS_PILOT_TIMEOUT", 0.3)
    ticks = board.apply_ticks
    assert wait_until(lambda: board.apply_ticks >= ticks + 400 * 1.0)      # 1 s of output passes
    assert np.all(board.outputs[:10] == 0)
    assert not any(text == "Lost manual control" for _, text in board.statustexts)


def test_field_semantics_ch1_8_and_ch9_16(board):
    g = Gcs(board.url)
    try:
        assert wait_until(lambda: board.apply_ticks > 2)
        assert np.all(board.outputs[:10] == 0)          # never had a source: no pulse
        g.override(board, ch(1600, 1700, n9=[1800]))
        out = board.outputs
        assert (out[0], out[1], out[8]) == (1600, 1700, 1800)
        assert np.all(out[2:8] == 0) and out[9] == 0      # 65535 on ch3-8 and 0 on ch10 left them alone
        # ch1 65535 = unchanged, ch2 0 = release (no RC receiver: holds), ch9 0 = unchanged
        g.override(board, ch(65535, 0, n9=[0, 65535]))
        out = board.outputs
        assert (out[0], out[1], out[8], out[9]) == (1600, 1700, 1800, 0)
        # ch9 65534 = release: with no receiver the output holds its value
        g.override(board, ch(n9=[65534]))
        assert board.outputs[8] == 1800
        # the released ch2 is no longer overridden: a later value takes effect again
        g.override(board, ch(65535, 1450))
        assert board.outputs[1] == 1450
    finally:
        g.close()


def test_override_reaches_the_outputs_in_the_next_main_loop_pass(board):
    """Twin: ArduSub 4.6 outputs an override in the main-loop pass after the one that read it
    (a pass starts with the outputs, then reads what arrived): 400 Hz, not a 50 Hz task (item 6;
    the measured rate and latency are `liva-fsw bench mavlink`'s)."""
    import bisect
    g = Gcs(board.url)
    try:
        for v in range(1600, 1620):
            g.override(board, ch(v))
        rx = {f[0]: t for t, _, f in board.override_log}
        out = {o[0]: t for t, o in board.output_log}
        passes = list(board.pass_log)
        for v in range(1600, 1620):
            k = bisect.bisect_right(passes, rx[v])           # the pass after the one that read it
            assert out[v] == passes[k], v
        assert board.apply_ticks == pytest.approx(board.loop_ticks, abs=2)
    finally:
        g.close()
    with ArduSubBoard.udp(params={"SERVO1_FUNCTION": 51}, apply_rate_hz=50) as old:   # older firmware
        ticks = old.loop_ticks
        assert wait_until(lambda: old.loop_ticks >= ticks + 80)
        assert old.apply_ticks < old.loop_ticks / 4


def test_release_returns_to_rc_receiver_when_there_is_one():
    params = {f"SERVO{n}_FUNCTION": 50 + n for n in range(1, 11)}
    with ArduSubBoard.udp(params=params, rc_receiver=lambda t: [1234] * 16) as b:
        g = Gcs(b.url)
        try:
            g.override(b, ch(1600, n9=[1800]))
            assert (b.outputs[0], b.outputs[1], b.outputs[8]) == (1600, 1234, 1800)
            g.override(b, ch(0, n9=[65534]))
            assert (b.outputs[0], b.outputs[8]) == (1234, 1234)
        finally:
            g.close()


def test_override_only_from_sysid_mygcs(board):
    """Twin: an override from a sysid other than SYSID_MYGCS leaves the outputs at 0 (item 7)."""
    other = Gcs(board.url, sysid=200)
    try:
        other.override(board, ch(1700))
        assert board.rejected_overrides >= 1 and board.outputs[0] == 0
        board.set_param("SYSID_MYGCS", 200)
        other.override(board, ch(1700))
        assert board.outputs[0] == 1700
    finally:
        other.close()


def test_mavlink1_frame_carries_only_channels_1_to_8(board):
    from pymavlink.dialects.v10 import ardupilotmega as mavlink1
    g = Gcs(board.url)
    try:
        # what pymavlink sends without MAVLINK20=1: the v1 message has no field for ch9-18 at all
        m1 = mavlink1.MAVLink_rc_channels_override_message(1, 1, 1600, *[65535] * 7)
        n0 = len(board.override_log)
        g.conn.write(m1.pack(mavlink1.MAVLink(None, 255, 190)))
        assert wait_until(lambda: len(board.override_log) > n0)
        # a MAVLink 1 frame that carries the extension bytes anyway: ch9-18 are still not channels
        g.override(board, ch(1610, n9=[1800]), mavlink1=True)
        assert board.outputs[0] == 1610 and board.outputs[8] == 0
        assert board.override_log[-1][2][8] == 0
    finally:
        g.close()


def test_outputs_hold_when_overrides_stop_without_receiver(board):
    board.set_param("RC_OVERRIDE_TIME", 0.1)
    g = Gcs(board.url)
    try:
        g.override(board, ch(1650, 1350))
        ticks = board.apply_ticks
        assert wait_until(lambda: board.apply_ticks >= ticks + 200)   # 0.5 s of passes, 5x the override time
        assert (board.outputs[0], board.outputs[1]) == (1650, 1350)
    finally:
        g.close()


def test_override_time_reverts_to_receiver_only_with_one():
    params = {"SERVO1_FUNCTION": 51, "RC_OVERRIDE_TIME": 0.1}
    with ArduSubBoard.udp(params=params, rc_receiver=lambda t: [1111] * 16) as b:
        g = Gcs(b.url)
        try:
            g.override(b, ch(1650))
            assert b.outputs[0] == 1650
            assert wait_until(lambda: b.outputs[0] == 1111)
        finally:
            g.close()


def test_real_board_pilot_input_failsafe_neutralises_channels_1_to_6():
    """Twin option pilot_input_failsafe=True (a real board; SITL compiles it out): after
    FS_PILOT_TIMEOUT without pilot input, "Lost manual control" and 1500 on channels 1-6."""
    params = {f"SERVO{n}_FUNCTION": 50 + n for n in range(1, 11)}
    params.update({"FS_PILOT_INPUT": 1, "FS_PILOT_TIMEOUT": 0.3})
    with ArduSubBoard.udp(params=params, pilot_input_failsafe=True) as board:
        g = Gcs(board.url)
        try:
            g.override(board, ch(*[1700] * 8))
            t_last = board.override_log[-1][0]
            assert wait_until(lambda: np.all(board.outputs[:6] == 1500))
            assert np.all(board.outputs[6:8] == 1700)          # only 1-6 are touched by set_neutral_controls()
            t_fs = [t for t, text in board.statustexts if text == "Lost manual control"][-1]
            assert t_fs - t_last >= 0.3
            assert g.recv("STATUSTEXT", cond=lambda m: "Lost manual control" in m.text) is not None
        finally:
            g.close()


def test_passthrough_ignores_arming_and_gcs_failsafe_disarm():
    """Twin: the GCS failsafe acts only when armed, its disarm leaves passthrough outputs alone;
    with the FS_GCS_TIMEOUT parameter (fs_gcs_timeout_param=True, newer builds) it is honoured."""
    params = {"SERVO1_FUNCTION": 51, "FS_GCS_ENABLE": 2, "FS_GCS_TIMEOUT": 0.2}
    with ArduSubBoard.udp(params=params, fs_gcs_timeout_param=True) as board:
        g = Gcs(board.url)
        try:
            g.conn.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            assert wait_until(lambda: board.armed)
            g.override(board, ch(1700))
            assert wait_until(lambda: not board.armed)          # GCS failsafe disarmed ...
            assert board.fs_gcs_active and board.outputs[0] == 1700   # ... and the passthrough output holds
            assert any(text == "MYGCS: 255, heartbeat lost" for _, text in board.statustexts)
        finally:
            g.close()


def test_gcs_failsafe_timing_and_warning_period():
    """Twin (failsafes.py, ArduSub's failsafe_gcs_check): nothing before a GCS was seen; the
    compiled-in 2.5 s without FS_GCS_TIMEOUT; "heartbeat lost" every 30 s; the action once, armed only."""
    fs = Failsafes(0.0)
    assert fs.gcs_check(100.0, 2, 2.5, armed=True) == (False, False)     # never seen a GCS
    fs.gcs_heard(10.0)
    assert fs.gcs_check(12.4, 2, 2.5, armed=False) == (False, False)
    assert fs.gcs_check(12.6, 2, 2.5, armed=False) == (True, False)      # warns, disarmed: no action
    assert fs.gcs_check(20.0, 2, 2.5, armed=True) == (False, True)       # acts once armed
    assert fs.gcs_check(42.5, 2, 2.5, armed=True) == (False, False)
    assert fs.gcs_check(42.7, 2, 2.5, armed=True) == (True, False)       # 30 s after the first warning
    # the pilot-input failsafe: off like SITL, or a real board's (fires FS_PILOT_TIMEOUT after boot)
    assert not Failsafes(0.0).pilot_input_check(10.0, 1, 3.0)
    real = Failsafes(0.0, pilot_input_enabled=True)
    assert not real.pilot_input_check(2.9, 1, 3.0) and real.pilot_input_check(3.1, 1, 3.0)


def test_set_servo_only_on_free_outputs_and_refusals_flood_every_link():
    """Twin: DO_SET_SERVO on a Motor output is refused (result 4) with "ServoRelayEvent:
    Channel N is already in use" on every link, once per refused command (item 7)."""
    with ArduSubBoard.udp(params={"SERVO9_FUNCTION": 0}) as b:
        mon_link = b.add_udp()
        g, mon = Gcs(b.url), Gcs(mon_link.url, sysid=254)
        try:
            g.conn.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_SERVO, 0, 9, 1600, 0, 0, 0, 0, 0)
            assert g.recv("COMMAND_ACK").result == mav.MAV_RESULT_ACCEPTED
            assert wait_until(lambda: b.outputs[8] == 1600)
            for _ in range(5):
                g.conn.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_SERVO, 0, 1, 1600, 0, 0, 0, 0, 0)
            assert g.recv("COMMAND_ACK").result == mav.MAV_RESULT_FAILED     # output 1 is Motor1
            assert wait_until(lambda: sum(t == "ServoRelayEvent: Channel 1 is already in use"
                                          for _, t in b.statustexts) == 5)
            assert mon.recv("STATUSTEXT", cond=lambda m: "Channel 1 is already in use" in m.text) is not None
            assert b.outputs[0] == 1500                          # Motor output, disarmed: trim
        finally:
            g.close()
            mon.close()


def test_params_index_count_truncation_and_broadcast():
    """Twin: a read by name answers with index 65535 and the full count (1363); an integer set
    to 51.7 becomes 51; the PARAM_VALUE after a PARAM_SET and the companion's heartbeats reach
    every link (item 2); the list carries every index."""
    with ArduSubBoard.udp() as b:
        mon_link = b.add_udp()
        g, mon = Gcs(b.url), Gcs(mon_link.url, sysid=254)
        try:
            assert mon.recv("HEARTBEAT", cond=lambda m: m.get_srcSystem() == 1) is not None
            g.conn.mav.param_request_read_send(1, 1, b"SYSID_MYGCS", -1)
            pv = g.recv("PARAM_VALUE", cond=lambda m: m.param_id == "SYSID_MYGCS")
            assert (pv.param_index, pv.param_count, pv.param_value) == (65535, ARDUSUB_PARAM_COUNT, 255)
            g.conn.mav.param_set_send(1, 1, b"SERVO3_FUNCTION", 51.7, mav.MAV_PARAM_TYPE_REAL32)
            pv = mon.recv("PARAM_VALUE", cond=lambda m: m.param_id == "SERVO3_FUNCTION")
            assert pv is not None and pv.param_value == 51 and pv.param_type == mav.MAV_PARAM_TYPE_INT16
            assert b.param("SERVO3_FUNCTION") == 51
            g.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            assert mon.recv("HEARTBEAT", cond=lambda m: m.get_srcSystem() == 255) is not None
            g.conn.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1, mav.MAV_PARAM_TYPE_REAL32)
            assert g.recv("PARAM_VALUE", timeout=0.5, cond=lambda m: m.param_id == "NO_SUCH_PARAM") is None
        finally:
            g.close()
            mon.close()
    table = ParamTable()
    assert len(table) == ARDUSUB_PARAM_COUNT and len(set(table.names)) == ARDUSUB_PARAM_COUNT


def test_param_list_carries_every_index_at_one_per_loop_pass():
    """Twin: PARAM_REQUEST_LIST is answered at one PARAM_VALUE per main-loop pass (about 3.4 s
    for 1363 on UDP), each with its index; the banner comes with it."""
    with ArduSubBoard.udp() as b:
        g = Gcs(b.url)
        try:
            ticks0 = b.loop_ticks
            g.conn.mav.param_request_list_send(1, 1)
            seen = {}
            end = time.monotonic() + 60
            while len(seen) < ARDUSUB_PARAM_COUNT and time.monotonic() < end:
                m = g.recv("PARAM_VALUE", timeout=1.0)
                if m is not None and m.param_index != 65535:
                    seen[m.param_index] = m.param_id
            assert sorted(seen) == list(range(ARDUSUB_PARAM_COUNT))
            assert b.loop_ticks - ticks0 >= ARDUSUB_PARAM_COUNT / 5     # never more than five per pass
        finally:
            g.close()


def test_heartbeat_and_unrequested_messages_at_start():
    """Twin: HEARTBEAT base_mode 81 (item 3); unrequested STATUSTEXT, PARAM_VALUE, TIMESYNC,
    GPS_GLOBAL_ORIGIN and HOME_POSITION to a new GCS; "MYGCS: 255, heartbeat lost" once it is gone."""
    with ArduSubBoard.udp() as b:
        g = Gcs(b.url)
        try:
            hb = g.recv("HEARTBEAT", cond=lambda m: m.get_srcSystem() == 1)
            assert (hb.base_mode, hb.custom_mode, hb.type) == (81, 19, mav.MAV_TYPE_SUBMARINE)
            want = {"STATUSTEXT", "PARAM_VALUE", "TIMESYNC", "GPS_GLOBAL_ORIGIN", "HOME_POSITION"}
            g.recv("HOME_POSITION", timeout=5)
            got = {m.get_type() for m in g.seen}
            assert want <= got, got
            # the GCS (sysid 255) stops talking: 2.5 s later the board says so
            assert wait_until(lambda: any(t == "MYGCS: 255, heartbeat lost" for _, t in b.statustexts), 10)
        finally:
            g.close()


def test_message_intervals_as_measured():
    """Twin: RC_CHANNELS is accepted; an id without an ap_message is denied with a STATUSTEXT;
    200 Hz asked gives a 207 Hz schedule, 400 Hz the 3 ms cap (333 Hz) (item 4)."""
    with ArduSubBoard.udp() as b:
        g = Gcs(b.url)
        try:
            assert g.interval("RC_CHANNELS", 10).result == mav.MAV_RESULT_ACCEPTED
            assert g.recv("RC_CHANNELS") is not None
            assert g.interval("GPS_RAW_INT", 5).result == mav.MAV_RESULT_DENIED
            assert g.saw("STATUSTEXT", cond=lambda m: m.text == "No ap_message for mavlink id (24)")
            assert g.interval("SERVO_OUTPUT_RAW", 200).result == mav.MAV_RESULT_ACCEPTED
            assert 1 / b.intervals[mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW] == pytest.approx(207, abs=0.5)
            assert g.interval("SERVO_OUTPUT_RAW", 400).result == mav.MAV_RESULT_ACCEPTED
            assert b.intervals[mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW] == pytest.approx(0.003)
        finally:
            g.close()


def test_sys_status_as_measured():
    """Twin: SYS_STATUS 12.6 V, battery_remaining 100, no current at neutral (item 5)."""
    with ArduSubBoard.udp() as b:
        g = Gcs(b.url)
        try:
            g.interval("SYS_STATUS", 10)
            s = g.recv("SYS_STATUS")
            assert (s.voltage_battery, s.battery_remaining, s.current_battery) == (12600, 100, 0)
        finally:
            g.close()


def test_autopilot_version():
    """Twin: MAV_CMD_REQUEST_MESSAGE(AUTOPILOT_VERSION) -> ArduSub 4.6.0-dev."""
    with ArduSubBoard.udp() as b:
        g = Gcs(b.url)
        try:
            g.conn.mav.command_long_send(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                                         mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
            v = g.recv("AUTOPILOT_VERSION")
            assert v.flight_sw_version >> 8 == 0x040600
        finally:
            g.close()


def test_params_streams_and_reboot():
    with ArduSubBoard.udp() as b:
        g = Gcs(b.url)
        try:
            g.conn.mav.param_set_send(1, 1, b"SERVO3_FUNCTION", 53, mav.MAV_PARAM_TYPE_REAL32)
            pv = g.recv("PARAM_VALUE", cond=lambda m: m.param_id == "SERVO3_FUNCTION")
            assert pv.param_value == 53 and pv.param_type == mav.MAV_PARAM_TYPE_INT16
            assert g.interval("SERVO_OUTPUT_RAW", 50).result == mav.MAV_RESULT_ACCEPTED
            assert g.recv("SERVO_OUTPUT_RAW") is not None
            boots = b.boot_count
            b.reboot(0.2)
            assert wait_until(lambda: b.boot_count == boots + 1)
            assert b.param("SERVO3_FUNCTION") == 53          # parameters persist
            assert b.intervals == {}                         # streams do not
        finally:
            g.close()


def test_telemetry_from_vehicle_state_and_current_model():
    outs = []
    state = {"euler": (0.1, -0.2, 2.0), "rates": (0.3, 0.2, 0.1), "depth_m": 3.0}
    params = {f"SERVO{n}_FUNCTION": 50 + n for n in range(1, 7)}
    model = ([1100, 1500, 1900], [20.0, 0.0, 10.0])
    with ArduSubBoard.udp(params=params, vehicle_state=lambda t: state, current_model=model,
                          on_output=lambda t, pwm: outs.append((t, pwm))) as b:
        g = Gcs(b.url)
        try:
            for name in ("ATTITUDE", "ATTITUDE_QUATERNION", "SCALED_PRESSURE2", "BATTERY_STATUS"):
                g.interval(name, 20)
            g.override(b, ch(1700, 1300, 1500, 1500, 1500, 1500))
            att = g.recv("ATTITUDE")
            assert np.allclose([att.roll, att.pitch, att.yaw, att.rollspeed], [0.1, -0.2, 2.0, 0.3], atol=1e-6)
            q = g.recv("ATTITUDE_QUATERNION")
            assert abs(q.q1 ** 2 + q.q2 ** 2 + q.q3 ** 2 + q.q4 ** 2 - 1) < 1e-5
            sp = g.recv("SCALED_PRESSURE2")
            assert abs((sp.press_abs * 100 - 101325.0) / (997.0 * 9.80665) - 3.0) < 1e-3
            bat = g.recv("BATTERY_STATUS", cond=lambda m: m.current_battery > 0)
            assert bat.current_battery == round((10.0 * 200 / 400 + 20.0 * 200 / 400) * 100)   # 5 A + 10 A
            assert any(p[0] == 1700 and p[1] == 1300 for _, p in outs)   # the vehicle felt the output
        finally:
            g.close()


def test_sitl_without_depth_sensor_reports_what_sitl_did():
    """Twin option depth_sensor=False: SCALED_PRESSURE2 press_abs -57617 hPa, as the measured SITL."""
    with ArduSubBoard.udp(depth_sensor=False) as b:
        g = Gcs(b.url)
        try:
            g.interval("SCALED_PRESSURE2", 10)
            assert g.recv("SCALED_PRESSURE2").press_abs == pytest.approx(-57617.0)
        finally:
            g.close()


@pytest.mark.realtime
def test_pty_transport_with_line_rate():
    params = {"SERVO1_FUNCTION": 51}
    with ArduSubBoard.pty(baud=57600, params=params) as b:
        g = Gcs(b.url, baud=57600)
        try:
            assert g.recv("HEARTBEAT", cond=lambda m: m.get_srcSystem() == 1) is not None
            g.override(b, ch(1555))
            assert b.outputs[0] == 1555
        finally:
            g.close()


def _tcp_client(port):
    s = socket.create_connection(("127.0.0.1", port), timeout=2.0)
    return s


def test_tcp_serves_one_client_at_a_time_and_keeps_the_links_streams():
    """Twin: a TCP server like SITL's SERIAL0: one client at a time (the next waits in the
    backlog until the first has gone), and the streams belong to the link, not the connection."""
    with ArduSubBoard.tcp() as b:
        assert b.url.startswith("tcp:127.0.0.1:")
        g = Gcs(b.url)
        try:
            assert g.recv("HEARTBEAT", cond=lambda m: m.get_srcSystem() == 1) is not None
            assert g.interval("SERVO_OUTPUT_RAW", 20).result == mav.MAV_RESULT_ACCEPTED
            second = _tcp_client(b.transport.port)   # accepted by the kernel, not served
            try:
                second.settimeout(1.5)
                with pytest.raises(socket.timeout):
                    second.recv(1)
                assert b.transport.accepts == 1
            finally:
                second.close()
        finally:
            g.close()
        assert wait_until(lambda: not b.transport.connected)
        g = Gcs(b.url)                                # a client that reconnects gets the streams again
        try:
            assert g.recv("SERVO_OUTPUT_RAW") is not None
            assert b.transport.accepts >= 2
        finally:
            g.close()


def test_tcp_reboot_refuses_connections_until_back_and_forgets_streams():
    """Twin: a rebooting board closes the TCP connection and refuses new ones until it is back."""
    with ArduSubBoard.tcp() as b:
        port = b.transport.port
        g = Gcs(b.url)
        try:
            assert g.interval("SERVO_OUTPUT_RAW", 20).result == mav.MAV_RESULT_ACCEPTED
            b.reboot(1.0)
            with pytest.raises(ConnectionRefusedError):
                _tcp_client(port).close()
            assert wait_until(lambda: b._reboot_until is None, 5)
            s = _tcp_client(port)
            s.close()
            assert b.intervals == {}
        finally:
            g.close()
    tr = TcpTransport(0)
    try:
        assert not tr.connected and tr.write(b"x", 0.0) is False
    finally:
        tr.close()
