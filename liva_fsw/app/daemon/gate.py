"""Keep the daemon's other Python threads off the GIL across the control loop's deadlines.

On a real-time clock the control thread sleeps to each deadline (clock.py) and then needs the GIL.
The flight log's publisher thread and the telemetry publisher are Python too: when the control
thread wakes while one of them runs, it waits for the GIL until that thread drops it, which a
CPU-bound thread does only when the interpreter forces it (every ``sys.setswitchinterval``, the
daemon's ``gil_switch_interval_s``).  That wait, not the kernel's wake-up, is what stretches the
loop's lateness p99 far beyond cyclictest's (``liva-fsw bench loop``).

:class:`DeadlineGate` is the cooperative half.  The control thread marks its passes
(``in_pass``) and, on a real-time clock, publishes its next deadline on CLOCK_MONOTONIC after
each pass (:meth:`DeadlineGate.set_next`).  A worker thread calls :meth:`DeadlineGate.wait`
between two small pieces of its work (one tick record, one message):

* when it runs while a pass is in progress (the interpreter switched to it: a forced switch,
  which would otherwise let it hold the GIL for a whole switch interval in the middle of the
  tick), it hands the GIL straight back (sleeps ``yield_s``, again while the pass lasts, at most
  ``max_yields`` times in a row and for at most ``max_yield_s`` of wall time, so that it is never
  starved: on a loaded machine each short sleep can last milliseconds);
* when the next deadline is less than ``guard_s`` away it sleeps, GIL released, until ``after_s``
  past it, so the control thread finds the GIL free when it wakes.

A worker never waits on a stopped or late loop (a deadline already ``after_s`` past), and on a
fast simulated clock only the first rule applies (no deadline is published there).
"""
from __future__ import annotations

import math
import time

GUARD_S = 150e-6          # a worker stops this long before a deadline (a piece of its work is shorter)
AFTER_S = 150e-6          # ... and sleeps until this long after it (the control pass, most of the time)
YIELD_S = 50e-6           # a worker caught mid-pass sleeps this long (and again while the pass lasts)
MAX_YIELDS = 20           # ... at most this many times in a row (1 ms)
MAX_YIELD_S = 1e-3        # ... and for at most this long in all (sleeps overrun under load)


class DeadlineGate:
    """The control loop's next deadline for the other threads (see the module docstring)."""

    __slots__ = ("deadline", "in_pass", "guard_s", "after_s", "yield_s", "max_yields", "max_yield_s", "waits", "waited_s",
                 "yields")

    def __init__(self, guard_s: float = GUARD_S, after_s: float = AFTER_S, yield_s: float = YIELD_S,
                 max_yields: int = MAX_YIELDS, max_yield_s: float = MAX_YIELD_S):
        self.deadline = math.inf          # CLOCK_MONOTONIC [s]; inf: no loop to keep clear of
        self.in_pass = False              # the control thread is in a pass (set and cleared by it)
        self.guard_s = float(guard_s)
        self.after_s = float(after_s)
        self.yield_s = float(yield_s)
        self.max_yields = int(max_yields)
        self.max_yield_s = float(max_yield_s)
        self.waits = 0                    # how many times a worker stood aside before a deadline
        self.waited_s = 0.0               # ... and for how long in all
        self.yields = 0                   # how many times a worker caught mid-pass gave the GIL back

    def set_next(self, t_mono: float) -> None:
        """The control thread, after a pass: its next deadline on CLOCK_MONOTONIC."""
        self.deadline = t_mono

    def clear(self) -> None:
        """The control loop stopped: nobody to keep clear of."""
        self.deadline = math.inf
        self.in_pass = False

    def wait(self) -> None:
        """A worker, between two pieces of work: give the GIL back to a pass in progress; stand
        aside if a deadline is near."""
        n = 0
        if self.in_pass:
            t_stop = time.monotonic() + self.max_yield_s
            while self.in_pass and n < self.max_yields and time.monotonic() < t_stop:
                time.sleep(self.yield_s)
                n += 1
                self.yields += 1
        t = self.deadline
        now = time.monotonic()
        if now < t - self.guard_s or now > t + self.after_s:
            return
        d = t + self.after_s - now
        time.sleep(d)
        self.waits += 1
        self.waited_s += d
