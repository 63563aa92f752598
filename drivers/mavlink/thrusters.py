"""Six thrusters through a MAVLink board (ArduSub): the ``mavlink`` thruster output.

The rate limiter (PWM updates at the rate the board applies and the line carries, see
``budget.py``), the neutral latch (neutral after a lost link or a reboot until ``resume()``,
neutral on every exit path, confirmed from ``SERVO_OUTPUT_RAW``), and the checks of what the
board really outputs (mismatch with what was sent, an output dropping to no pulse).  The board's
parameters are ``params.py``; the connection is ``link.py``.
"""
from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable

import numpy as np

from liva_fsw.core.ports import DriverError, ThrusterOutput, pwm_is_neutral
from liva_fsw.drivers.mavlink import budget
from liva_fsw.drivers.mavlink.budget import is_serial_url
from liva_fsw.drivers.mavlink.link import MavLink, acquire_link, link_options, release_link
from liva_fsw.drivers.mavlink.params import BoardParams, ParamNameCache, board_param_names, wanted_params
from liva_fsw.drivers.mavlink.wire import MSG_IDS, mavlink, wire_size

log = logging.getLogger("liva_fsw.drivers.mavlink")


class MavlinkThrusters(ThrusterOutput):
    """Six thrusters through a MAVLink board.  Options (all under ``[drivers.thrusters]``):

    ``url`` (serial device or ``udpout:``/``udpin:``/``tcp:`` URL), ``baud``, ``profile``
    (``"rc-override"`` | ``"set-servo"``), ``rc_channels`` (RC channel per thruster, default 1-6),
    ``servo_outputs`` (board output per thruster, default 1-6), ``reversed`` (bool per thruster),
    ``pwm_min_us``/``pwm_neutral_us``/``pwm_max_us`` (per channel), ``rate_hz`` (50),
    ``board_rate_hz`` (``"measure"``: the board's apply rate is measured at start-up; or a number
    for this board), ``link_share`` (0.8 of the serial
    line for our commands), ``gcs_sysid`` (255 = ArduSub's SYSID_MYGCS default), ``compid`` (191),
    ``configure_params`` (true for rc-override), ``param_names_file`` (the cache of each
    firmware's parameter names, next to ``params_file``), ``fs_pilot_input`` (1), ``fs_pilot_timeout_s``
    (1.0), ``fs_gcs_enable`` (2), ``fs_gcs_timeout_s`` (2.0), ``restore_on_close`` (false),
    ``params_file`` (where the board's original parameters are kept),
    ``command_timeout_s`` (0.25: a command older than this is replaced by neutral),
    ``link_timeout_s`` (0.5), ``heartbeat_timeout_s`` (3.0), ``neutral_confirm_timeout_s`` (3.0),
    ``mismatch_tolerance_us`` (2), ``mismatch_window_s`` (0.1), ``stream_rates_hz`` (table).
    """

    DEFAULT_STREAMS = {"SERVO_OUTPUT_RAW": 50.0, "SYS_STATUS": 2.0, "BATTERY_STATUS": 2.0}
    transmits_on_schedule = True      # each override is recorded (sent()) when it is transmitted

    def __init__(self, options: dict | None = None, *, clock=time.monotonic,
                 on_link_change: Callable[[bool], None] | None = None):
        super().__init__(options, clock=clock)
        s = self.option_section()
        n = self.n_channels
        self.cfg = link_options(s)
        self.profile = s.string("profile", "rc-override", choices=("rc-override", "set-servo"))
        self.rc_channels = [int(v) for v in s.vector("rc_channels", n, [float(i + 1) for i in range(n)], lo=1, hi=16)]
        self.servo_outputs = [int(v) for v in s.vector("servo_outputs", n, [float(i + 1) for i in range(n)], lo=1, hi=16)]
        if len(set(self.rc_channels)) != n:
            s.fail("rc_channels", self.rc_channels, "distinct channels")
        if len(set(self.servo_outputs)) != n:
            s.fail("servo_outputs", self.servo_outputs, "distinct outputs")
        rev = s.raw("reversed", [False] * n)
        if not (isinstance(rev, list) and len(rev) == n and all(isinstance(r, bool) for r in rev)):
            s.fail("reversed", rev, f"an array of {n} booleans")
        self.reversed = np.array(rev, dtype=bool)
        if np.any(self.pwm_min < 800) or np.any(self.pwm_max > 2200):
            s.fail("pwm_min_us/pwm_max_us", (self.pwm_min.tolist(), self.pwm_max.tolist()),
                   "PWM limits inside [800, 2200] us (0, 65534 and 65535 are override codes)")
        self.rate_hz = s.number("rate_hz", 50.0, lo=0.0, lo_open=True, hi=1000.0)
        # the board's apply rate: measured at open() ("measure"), or given for this board
        self.measure_board_rate = s.raw("board_rate_hz", "measure") == "measure"
        if self.measure_board_rate and self.profile == "set-servo":
            # not measured for set-servo (each update is six acknowledged commands): 50 Hz unless given
            self.measure_board_rate, self.board_rate_hz = False, 50.0
        elif self.measure_board_rate:
            self.board_rate_hz = math.inf         # until open() has measured it
        else:
            self.board_rate_hz = s.number("board_rate_hz", lo=0.0, lo_open=True, hi=1000.0)
        self.link_share = s.number("link_share", 0.8, lo=0.05, hi=1.0)
        self.configure_params = s.boolean("configure_params", self.profile == "rc-override")
        self.fs_pilot_input = s.integer("fs_pilot_input", 1, lo=0, hi=2)
        self.fs_pilot_timeout_s = s.number("fs_pilot_timeout_s", 1.0, lo=0.1, hi=3.0)
        self.fs_gcs_enable = s.integer("fs_gcs_enable", 2, lo=0, hi=5)
        self.fs_gcs_timeout_s = s.number("fs_gcs_timeout_s", 2.0, lo=0.1, hi=120.0)
        self.restore_on_close = s.boolean("restore_on_close", False)
        self.params_file = Path(s.string("params_file", str(Path(os.environ.get(
            "XDG_STATE_HOME", Path.home() / ".local" / "state")) / "liva-fsw" / "mavlink_original_params.json")))
        names_file = s.string("param_names_file", str(self.params_file.with_name("mavlink_param_names.json")))
        self.param_names = ParamNameCache(Path(names_file) if names_file else None)
        self.command_timeout_s = s.number("command_timeout_s", 0.25, lo=0.001)
        self.neutral_confirm_timeout_s = s.number("neutral_confirm_timeout_s", 3.0, lo=0.1)
        self.mismatch_tol = s.number("mismatch_tolerance_us", 2.0, lo=0.0)
        self.mismatch_window_s = s.number("mismatch_window_s", 0.1, lo=0.0)
        streams = s.sub("stream_rates_hz", {})
        self.streams = dict(self.DEFAULT_STREAMS)
        for k in streams.table:
            if k not in MSG_IDS:
                streams.fail(k, streams.table[k], "one of " + ", ".join(MSG_IDS))
            self.streams[k] = streams.number(k, lo=0.1, hi=400.0)
        self.on_link_change = on_link_change
        self.link: MavLink | None = None
        # runtime state
        self._svc_lock = threading.Lock()
        self._desired = self.pwm_neutral.copy()
        self._desired_t = -math.inf
        self._hold_neutral = True          # latched after a lost link / reboot until resume()
        self._was_ok = False
        self._next_send = -math.inf
        self._sent_log: deque = deque(maxlen=64)    # (t, wire pwm per thruster)
        self._board_raw: np.ndarray | None = None   # per thruster, wire terms
        self._board_raw_t: float | None = None
        self._neutral_seen_t = -math.inf            # last SERVO_OUTPUT_RAW showing neutral everywhere
        self.n_sent = 0                    # overrides transmitted (sent() is the contract's: the newest one)
        self.suppressed = 0                # commands replaced by neutral while latched/stale
        # what really went on the wire, in thruster order, and when (for the controller's F_hat)
        self.sent_seq = 0
        self.sent_t = -math.inf
        self.sent_pwm = self.pwm_neutral.copy()
        self.link_losses = 0
        self.link_lost_t: float | None = None
        self.link_restored_t: float | None = None
        self._resumed_t = -math.inf
        self.mismatches = 0
        self._mismatch_run = 0
        self.mismatch = False
        self.battery: dict[str, float] = {}
        self.ack_failures = 0
        self.acks_accepted = 0
        self._refused_t = -math.inf                # last refused DO_SET_SERVO (set-servo)
        self._accepted_t = -math.inf               # last accepted DO_SET_SERVO
        self.refused_backoff_s = 1.0               # while refused: one update per this many seconds
        self.neutral_confirmed = False
        self.open_s: float | None = None           # how long the last open() took
        self.open_phases: dict[str, float] = {}
        self.param_names_source: str | None = None
        self.board_rate_measured: dict | None = None
        self.clock_steps_back = 0
        self._last_service_t = -math.inf
        self.board_params = BoardParams(self.params_file, wanted_params(
            profile=self.profile, rc_channels=self.rc_channels, servo_outputs=self.servo_outputs,
            gcs_sysid=self.cfg["sysid"], fs_pilot_input=self.fs_pilot_input,
            fs_pilot_timeout_s=self.fs_pilot_timeout_s, fs_gcs_enable=self.fs_gcs_enable,
            fs_gcs_timeout_s=self.fs_gcs_timeout_s))
        self.send_rate_hz = self._compute_rate()
        warn = []
        if self.profile == "rc-override" and np.any(self.pwm_neutral != 1500.0) and self.fs_pilot_input:
            warn.append("ArduSub's pilot-input failsafe returns channels 1-6 to 1500 us, "
                        f"not to the configured neutral {self.pwm_neutral.tolist()}")
        if self.profile == "rc-override" and any(c > 6 for c in self.rc_channels):
            warn.append(f"thrusters on RC channels {[c for c in self.rc_channels if c > 6]}: ArduSub's "
                        "pilot-input failsafe only neutralises channels 1-6, these hold their last value "
                        "if this process is killed")
        if self.profile == "set-servo":
            warn.append("set-servo profile: a board holds the last DO_SET_SERVO value if this process is killed; "
                        "it has no pilot-input failsafe for these outputs")
        self.fs_neutral_warning = "; ".join(warn) or None

    # -- rate (the line budget: budget.py) -------------------------------------------------------
    def update_wire_bytes(self) -> int:
        """Bytes on the wire per PWM update (worst case, all thrusters at the top of their range)."""
        if self.profile == "rc-override":
            return wire_size(self._override_msg(np.maximum(self.pwm_max, 2 * self.pwm_neutral - self.pwm_min)))
        return sum(wire_size(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_SERVO, 0,
                                                                  float(o), 1900.0, 0, 0, 0, 0, 0))
                   for o in self.servo_outputs)

    def link_rate_hz(self) -> float:
        """Updates per second the link carries (inf for UDP/TCP)."""
        if not is_serial_url(self.cfg["url"]):
            return math.inf
        return budget.link_rate_hz(self.cfg["url"], self.cfg["baud"], self.link_share, self.update_wire_bytes())

    def stream_rates(self) -> dict[str, float]:
        """Requested telemetry rates, scaled down together if the serial line cannot carry them."""
        return budget.fit_stream_rates(self.streams, self.cfg["url"], self.cfg["baud"], self.link_share)

    def _compute_rate(self) -> float:
        r = min(self.rate_hz, self.board_rate_hz, self.link_rate_hz())
        if r < 1.0:
            self.option_section().fail("baud", self.cfg["baud"],
                                       f"a link that carries at least 1 PWM update/s (this one carries {r:.2f})")
        return r

    # -- encoding --------------------------------------------------------------------------------
    def to_wire(self, pwm: np.ndarray) -> np.ndarray:
        """Thruster-order PWM -> wire PWM (reversal mirrored about neutral, clamped, integer us)."""
        w = np.where(self.reversed, 2 * self.pwm_neutral - pwm, pwm)
        w = np.clip(np.rint(w), np.ceil(self.pwm_min), np.floor(self.pwm_max))
        assert np.all(np.isfinite(w))
        return w.astype(int)

    def from_wire(self, w: np.ndarray) -> np.ndarray:
        w = np.asarray(w, dtype=float)
        return np.where(self.reversed, 2 * self.pwm_neutral - w, w)

    def _override_msg(self, wire: np.ndarray):
        fields = [65535] * 8 + [0] * 10       # ch1-8 unchanged; ch9-18 unchanged (0)
        for i, ch in enumerate(self.rc_channels):
            fields[ch - 1] = int(wire[i])
        ts = (self.link.target_system if self.link else None) or 1
        tc = (self.link.target_component if self.link else None) or 1
        return mavlink.MAVLink_rc_channels_override_message(ts, tc, *fields)

    def _transmit(self, wire: np.ndarray, now: float) -> None:
        if not (np.all(wire >= np.ceil(self.pwm_min)) and np.all(wire <= np.floor(self.pwm_max))):
            raise AssertionError("mavlink: refusing to send an out-of-range PWM")   # unreachable by construction
        if self.profile == "rc-override":
            ok = self.link.send(self._override_msg(wire))
        else:
            ok = True
            for i, o in enumerate(self.servo_outputs):
                ok &= self.link.command_long(mavlink.MAV_CMD_DO_SET_SERVO, float(o), float(wire[i]))
        if ok:
            self.n_sent += 1
            self._sent_log.append((now, wire.copy()))

    # -- life cycle ------------------------------------------------------------------------------
    def _open(self) -> None:
        t_open = time.monotonic()
        phases = self.open_phases = {}

        def phase(name, t0):
            phases[name] = round(time.monotonic() - t0, 3)
            return time.monotonic()
        self.link = acquire_link(self.cfg, self.clock)
        if self.deadline_gate is not None:
            self.link.deadline_gate = self.deadline_gate
        try:
            t0 = time.monotonic()
            self.link.wait_board(self.cfg["connect_timeout_s"])
            t0 = phase("heartbeat", t0)
            self.link.subscribe("SERVO_OUTPUT_RAW", self._on_servo_output_raw)
            self.link.subscribe("SYS_STATUS", self._on_sys_status)
            self.link.subscribe("BATTERY_STATUS", self._on_battery_status)
            self.link.subscribe("COMMAND_ACK", self._on_ack)
            self.link.on_reboot(self._on_reboot)
            for name, hz in self.stream_rates().items():
                self.link.request_stream(name, hz)
            if self.profile == "set-servo":          # before anything is sent: a refused output floods the board
                self._check_servo_functions()
                t0 = phase("servo_functions", t0)
            self.link.add_service(self._service)
            self._hold_neutral = True      # every (re)start begins with neutral, before anything else
            self._was_ok = True
            if self.configure_params:
                names, self.param_names_source = board_param_names(self.link, self.param_names)
                if names is None:
                    log.warning("mavlink: %s; parameters the board may not have are probed by name",
                                self.param_names_source)
                t0 = phase("param_names", t0)
                self.board_params.configure(self.link, names)
                t0 = phase("params", t0)
            if self.fs_neutral_warning:
                log.warning("mavlink: %s", self.fs_neutral_warning)
            if not self._confirm_neutral(self.neutral_confirm_timeout_s):
                raise DriverError(f"mavlink: the board on {self.cfg['url']} did not confirm neutral on outputs "
                                  f"{self.servo_outputs} within {self.neutral_confirm_timeout_s:g} s "
                                  f"(SERVO_OUTPUT_RAW {self._board_raw}); check SERVOn_FUNCTION and SYSID_MYGCS")
            t0 = phase("neutral", t0)
            if self.measure_board_rate:
                self._measure_board_rate()
                if not self._confirm_neutral(self.neutral_confirm_timeout_s):
                    raise DriverError(f"mavlink: the board on {self.cfg['url']} did not confirm neutral after "
                                      "the apply-rate measurement")
                t0 = phase("board_rate", t0)
            self._hold_neutral = False
            self.open_s = round(time.monotonic() - t_open, 3)
            log.info("mavlink: thrusters ready on %s in %.2f s, profile %s, %.1f PWM updates/s (configured %.1f, "
                     "board %s, link %.1f)", self.cfg["url"], self.open_s, self.profile, self.send_rate_hz,
                     self.rate_hz, f"{self.board_rate_hz:.1f}" if math.isfinite(self.board_rate_hz) else "not limiting",
                     self.link_rate_hz())
        except BaseException:
            self._hold_neutral = True
            try:
                if self.link is not None and self.link.ok() and self._service in self.link._service_hooks:
                    self._confirm_neutral(min(1.0, self.neutral_confirm_timeout_s))   # error path: neutral too
            finally:
                self._teardown()
            raise

    # DO_SET_SERVO is taken by outputs with these functions (AP_ServoRelayEvents::do_set_servo):
    # Disabled, RCPassThru, sprayer pump/spinner, gripper, RCIN1..16; any other output is "in use"
    SET_SERVO_FUNCTIONS = {0: "Disabled", 1: "RCPassThru", 22: "SprayerPump", 23: "SprayerSpinner",
                           28: "Gripper", **{50 + k: f"RCIN{k}" for k in range(1, 17)}}

    def _check_servo_functions(self) -> None:
        """set-servo: refuse outputs whose function refuses DO_SET_SERVO (a Motor output: every
        command refused, the board floods every link with "ServoRelayEvent: Channel N is already
        in use", and the disarmed output sits at trim, which looks like neutral)."""
        bad, unknown = [], []
        for o in self.servo_outputs:
            fn = self.link.params.get(f"SERVO{o}_FUNCTION")
            if fn is None:
                unknown.append(f"SERVO{o}_FUNCTION")
            elif int(fn) not in self.SET_SERVO_FUNCTIONS:
                name = f"Motor{int(fn) - 32}" if 33 <= int(fn) <= 40 else f"function {int(fn)}"
                bad.append(f"SERVO{o}_FUNCTION = {int(fn)} ({name})")
        if unknown:
            raise DriverError(f"mavlink: cannot read {', '.join(unknown)} from the board on {self.cfg['url']}: "
                              "the set-servo profile needs to know that the outputs take DO_SET_SERVO")
        if bad:
            raise DriverError(
                f"mavlink: the set-servo profile cannot drive {'; '.join(bad)} on the board on {self.cfg['url']}: "
                "ArduPilot refuses MAV_CMD_DO_SET_SERVO on an output with that function (\"ServoRelayEvent: "
                "Channel N is already in use\", sent to every link) and a disarmed Motor output sits at its "
                "trim, which only looks like neutral. Set those SERVOn_FUNCTION to 0 (Disabled) or 1 "
                "(RCPassThru), or use the rc-override profile (RCINn outputs, set by the driver).")

    def _measure_board_rate(self) -> None:
        """The board's apply rate (override -> output), measured at start-up instead of assumed.

        SERVO_OUTPUT_RAW is asked for at up to 400 Hz (ArduPilot caps it at 333 Hz); thruster
        1's channel then cycles through neutral - 2 .. neutral + 2 us (inside every ESC's dead
        band: no thrust) at half the report rate, and each command is checked for whether the
        board output it (a report with its value while it was in force, or just after).  A
        board that outputs at least 80 % of the commands keeps up and does not limit the send
        rate.  One that does not (a 50 Hz passthrough outputs one in three at 160 Hz) limits it
        to its apply rate, the fraction output times the probe rate.  Commands held for less
        than one report period (the sender ran late on a loaded machine) are not counted."""
        link = self.link
        report_hz, probe_cap = 400.0, min(200.0, self.link_rate_hz())
        if link.serial:                               # the probe and twice as many reports must fit the line
            share = self.link_share * link.bytes_per_s
            per_probe = self.update_wire_bytes() + 2 * budget.stream_wire_bytes("SERVO_OUTPUT_RAW")
            probe_cap = min(probe_cap, share / per_probe)
            report_hz = 2 * probe_cap
        if probe_cap < 50.0:
            self.board_rate_measured = {"measured": False, "why": f"the line carries too little to observe it "
                                        f"(a {probe_cap:.0f} Hz probe); the line limits the rate"}
            log.info("mavlink: board apply rate not measured: %s", self.board_rate_measured["why"])
            return
        seen: list[tuple[float, int]] = []
        ch = 0
        base = self.to_wire(self.pwm_neutral)
        steps = []
        for d in (-2, -1, 0, 1, 2):
            w = base.copy()
            w[ch] = int(np.clip(base[ch] + d, np.ceil(self.pwm_min[ch]), np.floor(self.pwm_max[ch])))
            steps.append(w)

        def on_raw(m, t):
            seen.append((time.monotonic(), int(getattr(m, f"servo{self.servo_outputs[ch]}_raw", 0))))
        configured = self.stream_rates().get("SERVO_OUTPUT_RAW", 50.0)
        link.set_stream("SERVO_OUTPUT_RAW", report_hz)
        link.subscribe("SERVO_OUTPUT_RAW", on_raw)
        sent: list[tuple[float, int]] = []
        probe_hz, reports_hz = 0.0, 0.0
        with self._svc_lock:                          # the service thread keeps off the wire meanwhile
            try:
                # the report rate the board really gives (the probe runs at half of it)
                t_end = time.monotonic() + 1.5
                n_start, t_start = None, 0.0
                while time.monotonic() < t_end:
                    self._transmit(base, self.clock())
                    time.sleep(0.01)
                    if n_start is None and len(seen) >= 3:
                        n_start, t_start = len(seen), time.monotonic()
                    if n_start is not None and time.monotonic() - t_start >= 0.2:
                        break
                if n_start is not None and len(seen) - n_start >= 3 and seen[-1][0] > seen[n_start][0]:
                    reports_hz = (len(seen) - 1 - n_start) / (seen[-1][0] - seen[n_start][0])
                probe_hz = max(1.0, min(probe_cap, reports_hz / 2 if reports_hz else 25.0))
                period = 1.0 / probe_hz
                t_next = time.monotonic()
                for k in range(int(probe_hz * 0.4) + 5):
                    w = steps[k % len(steps)]
                    self._transmit(w, self.clock())
                    sent.append((time.monotonic(), int(w[ch])))
                    t_next += period
                    d = t_next - time.monotonic()
                    if d > 0:
                        time.sleep(d)
                sent.append((time.monotonic(), int(base[ch])))
                t_end = time.monotonic() + 0.1
                while time.monotonic() < t_end:
                    self._transmit(base, self.clock())
                    time.sleep(0.01)
            finally:
                link.remove(on_raw)
                link.set_stream("SERVO_OUTPUT_RAW", configured)
                self._next_send = -math.inf
        rep = reports_hz if reports_hz > 0 else probe_hz
        lag = 2.0 / rep + 0.01                        # report period and transport, after the command
        counted = output = 0
        j = 0
        for (t0, v), (t1, _) in zip(sent[:-1], sent[1:]):
            if t1 - t0 < 1.0 / rep:
                continue
            counted += 1
            while j < len(seen) and seen[j][0] < t0:
                j += 1
            k = j
            while k < len(seen) and seen[k][0] <= t1 + lag:
                if seen[k][1] == v:
                    output += 1
                    break
                k += 1
        fraction = output / counted if counted else 0.0
        span = sent[-1][0] - sent[0][0]
        sent_hz = (len(sent) - 1) / span if span > 0 else probe_hz
        keeps_up = counted >= 10 and fraction >= 0.8
        self.board_rate_hz = math.inf if keeps_up else max(1.0, fraction * sent_hz)
        self.board_rate_measured = {"measured": True, "probe_hz": round(probe_hz, 1), "reports_hz": round(reports_hz, 1),
                                    "commands": counted, "output_fraction": round(fraction, 3),
                                    "keeps_up": keeps_up,
                                    "board_rate_hz": None if keeps_up else round(self.board_rate_hz, 1)}
        self.send_rate_hz = self._compute_rate()
        log.info("mavlink: board apply rate: %d of %d commands at %.0f/s output (reports at %.0f Hz): %s",
                 output, counted, probe_hz, reports_hz, "keeps up, not limiting" if keeps_up
                 else f"limits the send rate to {self.board_rate_hz:.0f} Hz")

    def _teardown(self) -> None:
        if self.link is not None:
            for fn in (self._on_servo_output_raw, self._on_sys_status, self._on_battery_status,
                       self._on_ack, self._on_reboot, self._service):
                self.link.remove(fn)
            release_link(self.link)
            self.link = None

    def _close(self) -> None:
        confirmed = False
        try:
            self._hold_neutral = True
            confirmed = self._confirm_neutral(self.neutral_confirm_timeout_s)
            if self.restore_on_close and self.changed_params:
                self.restore_params()
            elif self.changed_params:
                self.board_params.warn_reconfigured(self.link)
        finally:
            self._teardown()
        if not confirmed:
            raise DriverError(f"mavlink: NEUTRAL NOT CONFIRMED by the board on {self.cfg['url']}: no "
                              f"SERVO_OUTPUT_RAW at neutral within {self.neutral_confirm_timeout_s:g} s "
                              f"(last report {self._board_raw}, link {'up' if self._was_ok else 'down'}). "
                              "Its outputs may still be driving the thrusters: cut power.")

    def _confirm_neutral(self, timeout_s: float) -> bool:
        """Command neutral until SERVO_OUTPUT_RAW (received after it was sent) shows it.

        Stricter than the contract's ``confirm_neutral``, on the same predicate
        (``pwm_is_neutral``, on the wire, to ``mismatch_tolerance_us``): the report must be
        newer than the first neutral transmission (an older report may still show neutral from
        before a reboot), and this loop services the link itself while the driver starts or
        stops."""
        neutral_wire = self.to_wire(self.pwm_neutral)
        t_first = None
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self._service(self.clock())
            if t_first is None and self._sent_log and np.array_equal(self._sent_log[-1][1], neutral_wire):
                t_first = self._sent_log[-1][0]
            raw, t_raw = self._board_raw, self._board_raw_t
            # set-servo: a refused DO_SET_SERVO leaves a Motor output at trim, which looks like neutral
            acked = self.profile != "set-servo" or (t_first is not None and self._accepted_t >= t_first
                                                    and self._refused_t < t_first)
            if t_first is not None and raw is not None and t_raw is not None and t_raw > t_first and acked and \
                    pwm_is_neutral(raw, neutral_wire, self.mismatch_tol):
                self.neutral_confirmed = True
                return True
            time.sleep(0.005)
        self.neutral_confirmed = False
        return False

    # -- parameters (params.py) ------------------------------------------------------------------
    @property
    def changed_params(self) -> dict[str, tuple[float, float]]:
        """Board parameters this driver left changed: name -> (original, new)."""
        return self.board_params.changed

    def restore_params(self) -> list[str]:
        """Put back the board's original parameters (set and verified); returns what was restored."""
        if self.link is None:
            raise DriverError("mavlink: restore_params() needs an open connection")
        return self.board_params.restore(self.link)

    def set_deadline_gate(self, gate) -> None:
        """The loop's gate, for the link's I/O thread too (the thread that parses what the
        board sends)."""
        super().set_deadline_gate(gate)
        if self.link is not None:
            self.link.deadline_gate = gate

    # -- hot path --------------------------------------------------------------------------------
    def _send(self, pwm_us: np.ndarray) -> None:
        now = self.clock()
        self._desired = pwm_us
        self._desired_t = now
        if self.link is not None and now >= self._next_send:   # not due: the hot path ends here
            self._service(now)

    def _service(self, now: float) -> None:
        """Rate-limited transmission, link supervision, staleness watchdog (both threads call it)."""
        if not self._svc_lock.acquire(blocking=False):
            return                       # the other thread is doing it right now
        try:
            link = self.link
            if link is None:
                return
            ok = link.ok_live(now)
            if ok != self._was_ok:
                self._was_ok = ok
                if not ok:
                    self._hold_neutral = True
                    self.link_losses += 1
                    self.link_lost_t = now
                    log.error("mavlink: LINK LOST to board on %s (%s); holding neutral until resume()",
                              self.cfg["url"], link.down_reason(now))
                else:
                    self.link_restored_t = now
                    self._next_send = -math.inf      # neutral goes out at once
                    log.warning("mavlink: link to board on %s restored; commanding neutral, thrust stays off "
                                "until resume()", self.cfg["url"])
                if self.on_link_change is not None:
                    try:
                        self.on_link_change(ok)
                    except Exception:
                        log.exception("mavlink: link-change callback failed")
            period = 1.0 / self.send_rate_hz
            if self.profile == "set-servo" and now - self._refused_t < self.refused_backoff_s:
                period = max(period, self.refused_backoff_s)     # the board refuses: do not flood it
            if now < self._last_service_t - 0.25:
                # the clock stepped backwards under the driver (a clock re-anchored after open()):
                # a send slot seconds in the future would starve the board of commands
                self.clock_steps_back += 1
                if self.clock_steps_back in (1, 10, 100):
                    log.warning("mavlink: the driver's clock stepped back by %.3f s; send schedule reset",
                                self._last_service_t - now)
                self._next_send = now
            self._last_service_t = now
            if now < self._next_send:
                return
            stale = now - self._desired_t > self.command_timeout_s
            if self._hold_neutral or not ok:
                out = self.pwm_neutral
                if not np.array_equal(self._desired, self.pwm_neutral) and not stale:
                    self.suppressed += 1       # a thrust command that the latch kept off the wire
            elif stale:
                out = self.pwm_neutral         # the caller stopped commanding: neutral, not the last value
            else:
                out = self._desired
            self._transmit(self.to_wire(out), now)
            self.sent_pwm = np.array(out, dtype=float)
            self.sent_t = now
            self.sent_seq += 1
            self._record_sent(out, now)
            if now - self._next_send > period:
                self._next_send = now + period
            else:
                self._next_send += period
        finally:
            self._svc_lock.release()

    def resume(self) -> bool:
        """Allow thrust again after a lost link (the daemon's explicit decision).

        False (and thrust stays off) while the link is down, or until the board has reported
        neutral on every thruster output since the link came back."""
        if self.link is None or not self.link.ok():
            return False
        since = max(t for t in (self.link_lost_t, self.link_restored_t, -math.inf) if t is not None)
        if self._neutral_seen_t <= since:
            return False
        self._hold_neutral = False
        self._resumed_t = self.clock()
        log.warning("mavlink: thrust resumed on %s", self.cfg["url"])
        return True

    @property
    def holding_neutral(self) -> bool:
        return self._hold_neutral

    def _on_reboot(self, t: float, why: str = "the board rebooted") -> None:
        """A board reboot counts as a lost link: neutral latched, and the next healthy service
        tick reports the link as restored (so the daemon sees False, then True).  Evidence of
        the same outage (a reboot seen in a boot time after the connection dropped) is not
        reported again while thrust has not been resumed since."""
        if self._hold_neutral and self.link_lost_t is not None and self._resumed_t < self.link_lost_t:
            log.info("mavlink: %s (outage already reported; neutral held)", why)
            self._next_send = -math.inf
            return
        self._hold_neutral = True
        self.link_losses += 1
        self.link_lost_t = t
        self._was_ok = False
        self._next_send = -math.inf
        log.error("mavlink: %s: its outputs may have been reset; neutral until resume()", why)
        if self.on_link_change is not None:
            try:
                self.on_link_change(False)
            except Exception:
                log.exception("mavlink: link-change callback failed")

    # -- telemetry in ----------------------------------------------------------------------------
    def _on_servo_output_raw(self, m, t: float) -> None:
        raw = np.array([getattr(m, f"servo{o}_raw", 0) for o in self.servo_outputs], dtype=float)
        # An output we have sourced that drops to "no pulse" means the board lost its state
        # (a reboot too quick for the link timeout): treat it like one.
        if self.neutral_confirmed and self._board_raw is not None and np.any((raw == 0) & (self._board_raw > 0)):
            self._on_reboot(t, f"board output(s) {[o for o, r in zip(self.servo_outputs, raw) if r == 0]} "
                               "went to no pulse")
        self._board_raw, self._board_raw_t = raw, t
        if pwm_is_neutral(raw, self.to_wire(self.pwm_neutral), self.mismatch_tol):
            self._neutral_seen_t = t
        # compare with what was sent recently (the board applies it within ~1-2 of its ticks)
        log_ = list(self._sent_log)
        if not log_:
            return
        cands = [w for (ts, w) in log_ if t - self.mismatch_window_s <= ts <= t]
        older = [w for (ts, w) in log_ if ts < t - self.mismatch_window_s]
        if older:
            cands.append(older[-1])
        if not cands:
            return
        if any(np.all(np.abs(raw - w) <= self.mismatch_tol) for w in cands):
            self._mismatch_run = 0
            self.mismatch = False
        else:
            self._mismatch_run += 1
            if self._mismatch_run >= 3:
                if not self.mismatch:
                    log.error("mavlink: OUTPUT MISMATCH: board outputs %s on %s, commanded %s",
                              raw.astype(int).tolist(), self.servo_outputs, cands[-1].tolist())
                self.mismatch = True
                self.mismatches += 1

    def _on_sys_status(self, m, t: float) -> None:
        if m.voltage_battery != 65535:
            self.battery["voltage_v"] = m.voltage_battery / 1000.0
        if m.current_battery != -1:
            self.battery["current_a"] = m.current_battery / 100.0
        self.battery["t"] = t

    def _on_battery_status(self, m, t: float) -> None:
        if m.current_battery != -1:
            self.battery["current_a"] = m.current_battery / 100.0
        if m.current_consumed != -1:
            self.battery["consumed_mah"] = float(m.current_consumed)
        self.battery["t"] = t

    def _on_ack(self, m, t: float) -> None:
        if m.command != mavlink.MAV_CMD_DO_SET_SERVO:
            return
        if m.result == mavlink.MAV_RESULT_ACCEPTED:
            self.acks_accepted += 1
            self._accepted_t = t
            return
        self.ack_failures += 1
        self._refused_t = t           # _service sends at most one update per refused_backoff_s now
        if self.ack_failures in (1, 10, 100) or self.ack_failures % 1000 == 0:
            log.error("mavlink: the board refused DO_SET_SERVO (result %d, %d so far): an output's SERVOn_FUNCTION "
                      "takes no DO_SET_SERVO (a Motor output?); sending at most one update per %g s until it "
                      "accepts again", m.result, self.ack_failures, self.refused_backoff_s)

    # -- contract --------------------------------------------------------------------------------
    def output(self) -> np.ndarray | None:
        if self._board_raw is None or self.link is None:     # closed, or open() failed: nothing to report
            return None
        return self.from_wire(self._board_raw)

    def output_mismatch(self) -> bool:
        return self.mismatch

    def link_ok(self, now: float | None = None) -> bool:
        return self.link is not None and self.link.ok(now)

    def stats(self) -> dict[str, Any]:
        st = super().stats()
        link = self.link
        st.update({
            "profile": self.profile, "send_rate_hz": self.send_rate_hz, "link_rate_hz": self.link_rate_hz(),
            "sent": self.n_sent, "suppressed": self.suppressed, "holding_neutral": self._hold_neutral,
            "link_ok": self.link_ok(), "link_losses": self.link_losses, "mismatch": self.mismatch,
            "mismatches": self.mismatches, "ack_failures": self.ack_failures, "acks_accepted": self.acks_accepted,
            "neutral_confirmed": self.neutral_confirmed, "battery": dict(self.battery),
            "params_changed": sorted(self.changed_params), "open_s": self.open_s, "open_phases_s": self.open_phases,
            "param_names": self.param_names_source, "board_rate": self.board_rate_measured,
            "clock_steps_back": self.clock_steps_back,
        })
        if link is not None:
            st.update({"rx": link.rx_count, "rx_errors": link.mav.total_receive_errors, "tx": link.tx_count,
                       "tx_errors": link.tx_errors, "tx_bytes": link.tx_bytes, "last_rx_t": link.last_rx_t,
                       "board_reboots": link.reboots, "board": (link.target_system, link.target_component),
                       **link.stats()})
        return st
