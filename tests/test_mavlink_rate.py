"""The PWM send rate adapts to the serial line (the simulated board on a pty models the UART rate)
and to the board's apply rate, measured at open().

Counted, not timed: the driver runs on a stepped clock (1 ms per control tick) for a fixed number
of ticks, and the test counts the messages the board received.  Twin behaviours relied on: the
pty's line rate; ``apply_rate_hz=50`` models a firmware whose passthrough runs at 50 Hz (the
ArduSub 4.6 default applies every 400 Hz main-loop pass and does not limit the rate).
"""
import os
import time

os.environ["MAVLINK20"] = "1"
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from liva_fsw.drivers.mavlink import MavlinkThrusters  # noqa: E402
from liva_fsw.sim.ardusub import ArduSubBoard  # noqa: E402
from polling import wait_until as _wait_until  # noqa: E402

TICKS = 1000
DT = 0.001


class SteppedClock:
    """Runs with the monotonic clock until frozen, then only moves when stepped."""

    def __init__(self):
        self.offset = 0.0
        self.frozen = None

    def __call__(self):
        return self.frozen if self.frozen is not None else time.monotonic() + self.offset

    def freeze(self):
        self.frozen = self()

    def step(self, dt):
        self.frozen += dt

    def thaw(self):
        self.offset = self.frozen - time.monotonic()
        self.frozen = None


def wait_until(pred, timeout=10.0):
    return _wait_until(pred, timeout)


def count_sends(profile, baud, tmp_path, **board_kw):
    plain = profile == "set-servo"
    params = {f"SERVO{n}_FUNCTION": 0 for n in range(1, 9)} if plain else {}
    with ArduSubBoard.pty(baud=baud, params=params, **board_kw) as board:
        clock = SteppedClock()
        drv = MavlinkThrusters({"url": board.url, "baud": baud, "profile": profile, "rate_hz": 400.0,
                                "params_file": str(tmp_path / f"{baud}.json"), "fs_pilot_input": 0,
                                "neutral_confirm_timeout_s": 5.0, "connect_timeout_s": 10.0, "link_timeout_s": 1.0}, clock=clock)
        per_update = 6 if plain else 1
        name = "COMMAND_LONG" if plain else "RC_CHANNELS_OVERRIDE"

        def board_count():
            if plain:
                return board.cmd_counts.get(183, 0)      # MAV_CMD_DO_SET_SERVO only
            return board.rx_counts.get(name, 0)
        drv.open()
        try:
            # everything sent so far has arrived (plus the set-servo acks/param traffic: count only ours)
            clock.freeze()           # no new send slot from here on, until the test steps the clock
            # a send in flight at the freeze, or one still due at the frozen time, completes: then the
            # driver's next slot lies after the frozen time and nothing goes out until the test steps
            assert wait_until(lambda: drv._next_send > clock(), 20.0)
            assert wait_until(lambda: board_count() // per_update == drv.n_sent, 20.0), \
                (board_count(), drv.n_sent, board.rx_counts, drv.stats())
            n0, s0 = board_count(), drv.n_sent
            pwm = np.full(6, 1600.0)
            for _ in range(TICKS):
                clock.step(DT)
                drv.command(pwm)
                time.sleep(DT)       # never let stepped time run ahead of real time (link timeouts)
            sent = drv.n_sent - s0
            assert wait_until(lambda: board_count() - n0 >= sent * per_update), (board_count() - n0, sent)
            got = (board_count() - n0) // per_update
            assert drv.link_ok() and drv.link_losses == 0, drv.stats()
            return got, sent, drv.send_rate_hz, drv.link_rate_hz(), drv.board_rate_hz
        finally:
            if clock.frozen is not None:
                clock.thaw()
            drv.close()


@pytest.mark.e2e
@pytest.mark.realtime
@pytest.mark.parametrize("profile,slow,fast", [("rc-override", 9600, 921600), ("set-servo", 57600, 921600)])
def test_rate_adapts_to_baud(profile, slow, fast, tmp_path):
    # the fast line is not the limit: the board is (a 50 Hz passthrough measured at open(); for
    # set-servo, which is not measured, 50 Hz)
    g_slow, s_slow, r_slow, l_slow, _ = count_sends(profile, slow, tmp_path)
    g_fast, s_fast, r_fast, l_fast, b_fast = count_sends(profile, fast, tmp_path, apply_rate_hz=50)
    T = TICKS * DT
    # the slow line is the limit: the rate is what the line carries at link_share (0.8) of its bytes/s
    assert r_slow == pytest.approx(l_slow) and r_slow < 50.0
    assert r_fast == pytest.approx(b_fast) and 40.0 <= b_fast <= 65.0 and l_fast > 100.0
    for got, sent, rate in ((g_slow, s_slow, r_slow), (g_fast, s_fast, r_fast)):
        assert got == sent, (got, sent)                    # the line carried every one of them
        assert abs(got - rate * T) <= 2, (got, rate * T)   # and the driver sent at the computed rate
    assert g_fast > g_slow * 1.5


@pytest.mark.e2e
@pytest.mark.realtime
def test_a_board_that_keeps_up_does_not_limit_the_rate(tmp_path):
    """ArduSub 4.6 applies overrides every main-loop pass (400 Hz): at 921600 baud the driver
    sends at its configured 400 Hz, and the line carries every override."""
    got, sent, rate, link, board = count_sends("rc-override", 921600, tmp_path)
    assert board == float("inf") and rate == 400.0 and link > 400.0
    assert got == sent and abs(got - rate * TICKS * DT) <= 2


def test_rate_before_open_is_the_lines_or_the_boards_setting(tmp_path):
    # 57600 baud carries ~150 overrides/s of 30 bytes; before open() has measured the board only
    # the line limits, and a per-board board_rate_hz limits at once
    drv = MavlinkThrusters({"url": "/dev/null", "baud": 57600, "rate_hz": 400.0,
                            "params_file": str(tmp_path / "o.json")})
    assert drv.update_wire_bytes() == 30
    assert drv.link_rate_hz() == pytest.approx((0.8 * 5760 - 21) / 30)
    assert drv.send_rate_hz == pytest.approx(drv.link_rate_hz())
    fixed = MavlinkThrusters({"url": "/dev/null", "baud": 57600, "rate_hz": 400.0, "board_rate_hz": 50,
                              "params_file": str(tmp_path / "o.json")})
    assert fixed.send_rate_hz == 50.0
    slow = MavlinkThrusters({"url": "/dev/null", "baud": 57600, "profile": "set-servo",
                             "params_file": str(tmp_path / "o.json")})
    assert slow.update_wire_bytes() == 6 * 44 and slow.send_rate_hz == pytest.approx((0.8 * 5760 - 21) / 264)
