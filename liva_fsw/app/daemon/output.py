"""The thruster side of the loop: PWM to the output driver at the ESC rate, the applied command
back to the pipeline (F_hat, eq. 26), the check that the board outputs what was commanded, and
"neutral until the board confirms it".

The applied command comes through the thruster contract only (``ThrusterOutput.sent()``): each
new transmission (its ``seq`` changes) is recorded as the command applied from now on.  A driver
that hands each command straight on has it recorded by ``command()`` itself, so it is recorded in
the same tick (the simulated twins); one that transmits on its own schedule (MAVLink: at most the
link's and the board's rate) reports it when it transmits, and it is recorded at the next tick.
"""
from __future__ import annotations

import math
import time

import numpy as np
from numba import njit

from liva_fsw.core.ports import NEUTRAL_TOL_US

LINK_CHECK_PERIOD_S = 0.05      # how often the board's reported output is compared
RECENT_S = 0.5                  # the board's output must match a command of the last RECENT_S
MATCH_US = NEUTRAL_TOL_US        # ... to within this many microseconds per channel


@njit(cache=True)
def board_matches(out, ring, ring_t, t_recent, match_us) -> int:
    """The board's reported ``out`` against the commands sent (``ring`` rows, sent at
    ``ring_t``): 1 when it equals, to ``match_us`` on every channel, one of the commands sent
    after ``t_recent`` (or, when none was, the newest command); 0 when it equals none of them;
    -1 when ``out`` has a channel that is not finite (garbage).  Compiled: on numpy's small-array
    calls this took about 55 us, every 50 ms, on the loop's thread."""
    n = out.shape[0]
    for i in range(n):
        if not np.isfinite(out[i]):
            return -1
    any_recent = False
    newest = -1
    for k in range(ring_t.shape[0]):
        if ring_t[k] > t_recent:
            any_recent = True
        if newest < 0 or ring_t[k] > ring_t[newest]:
            newest = k
    for k in range(ring_t.shape[0]):
        if (any_recent and ring_t[k] > t_recent) or (not any_recent and ring_t[k] == ring_t[newest]):
            ok = True
            for i in range(n):
                if not abs(ring[k, i] - out[i]) <= match_us:
                    ok = False
                    break
            if ok:
                return 1
    return 0


class Output:
    """PWM out, applied command back, output verification.

    ``thrusters``: the output driver; ``pipe``: the flight pipeline (``record_applied``);
    ``table``: PWM -> thrust [N] (the calibration table), or None for the pipeline's own
    calibration table read back in a compiled call (``defer_applied_pwm``, what the daemon uses:
    the record is done at the start of the next tick's call); ``esc_period``: the driver's slot [s]."""

    def __init__(self, thrusters, pipe, table, esc_period: float, ring: int = 64):
        self.thrusters = thrusters
        self.pipe = pipe
        self.table = table
        self.esc_period = esc_period
        self.neutral = thrusters.pwm_neutral.copy()
        self.next_esc = -math.inf
        self._ring = np.tile(self.neutral, (ring, 1))
        self._ring_t = np.full(ring, -math.inf)
        board_matches(self.neutral, self._ring, self._ring_t, 0.0, MATCH_US)   # loaded now, not in a tick
        self._i = 0
        self._seq_seen = None
        self.link_ok = True
        self.link_detail = ""
        self._last_link_check = -math.inf

    # -- out ---------------------------------------------------------------------------------
    def due(self, now: float) -> bool:
        """The driver's next ESC slot has come."""
        return now >= self.next_esc - 1e-9

    def send(self, now: float, pwm: np.ndarray) -> None:
        """Hand ``pwm`` to the driver now (its slot starts now) and record what went out."""
        sent = self.thrusters.command(pwm)
        self.record_sent(now)
        i = self._i % len(self._ring_t)
        self._ring[i] = sent
        self._ring_t[i] = now
        self._i += 1
        self.next_esc = now + self.esc_period

    def record_sent(self, now: float) -> None:
        """A transmission the driver reports since the last look (``sent()``, a new ``seq``) is
        the command applied from ``now`` on: F_hat must see what really went out, when."""
        s = self.thrusters.sent()
        if s is not None and s.seq != self._seq_seen:
            self._seq_seen = s.seq
            if self.table is None:              # done at the start of the next step's call
                self.pipe.defer_applied_pwm(now, s.pwm_us)
            else:
                self.pipe.record_applied(now, self.table(s.pwm_us))

    # -- verification ------------------------------------------------------------------------
    def check_link(self, now: float) -> None:
        """Every LINK_CHECK_PERIOD_S: the driver's link is up, the board reports an output, and
        it equals one of the recent commands (to MATCH_US)."""
        if now - self._last_link_check < LINK_CHECK_PERIOD_S:
            return
        self._last_link_check = now
        if not self.thrusters.link_ok():
            self.link_ok, self.link_detail = False, "driver reports link down"
            return
        out = self.thrusters.output()
        if out is None:
            self.link_ok, self.link_detail = False, "board reports no output"
            return
        out = np.ascontiguousarray(out, dtype=float)
        m = board_matches(out, self._ring, self._ring_t, now - RECENT_S, MATCH_US) \
            if out.shape == self.neutral.shape else -1
        if m < 0:
            self.link_ok, self.link_detail = False, "board reports garbage output"
            return
        if m == 0:
            self.link_ok, self.link_detail = False, "board output differs from every recent command"
            return
        self.link_ok, self.link_detail = True, ""

    def output_is_neutral(self) -> bool:
        """The board reports neutral on every channel (to MATCH_US, the contract's
        ``output_is_neutral``); a driver that reports nothing, or fails, has not confirmed it."""
        try:
            return bool(self.thrusters.output_is_neutral(MATCH_US))
        except Exception:
            return False

    async def confirm_neutral(self, clock, catch_up, timeout: float) -> bool:
        """Command neutral, one ESC slot at a time, until the board reports neutral on every
        channel (True) or ``timeout`` seconds of wall time have passed (False).  ``catch_up(t)``
        brings a real-time simulated world up to the clock after each wait (None: nothing to do).

        The contract's blocking ``ThrusterOutput.confirm_neutral`` cannot serve here: this runs on
        the event loop (a blocking sleep would stop telemetry and commands), waits on the backend's
        clock (a fast simulated clock moves only when the loop advances it) and sends through
        :meth:`send`, so each neutral command is recorded as the applied one.  The predicate is
        the same."""
        t_end = time.monotonic() + timeout
        while True:
            now = clock.now()
            try:
                self.send(now, self.neutral)
            except Exception:
                pass
            await clock.sleep_until(now + self.esc_period, fast=True)
            if catch_up is not None:
                catch_up(clock.now())
            if self.output_is_neutral():
                return True
            if time.monotonic() > t_end:
                return False
