"""The daemon's clocks: what its loop waits on between ticks, on the time its backend keeps.

* :class:`RealClock` -- time passes by itself (the vehicle's ``time.monotonic``, or a simulated
  world anchored to it): wait until the deadline;
* :class:`SteppedClock` -- a backend whose clock is ``"fast"`` (the simulated world faster than real
  time): instead of sleeping, the backend advances simulated time to the deadline.  While no mission
  runs (``fast=False``) it paces at wall-clock rate, so an operator's commands arrive at sensible
  simulated times.

Each clock waits two ways: ``wait_until`` blocks the calling thread (the control loop's own
thread, loop.py) and ``sleep_until`` awaits on asyncio (start-up and shut-down, which run on the
event loop while the control thread is not ticking).

``RealClock.wait_until`` is an absolute-time wait: ``clock_nanosleep(CLOCK_MONOTONIC,
TIMER_ABSTIME)`` (through ctypes, which releases the GIL) to the deadline minus ``spin_s``, then a
busy-wait to the deadline itself (without the GIL where spin.py can).  An absolute sleep does not drift by the time spent computing
how long to sleep, and the short spin absorbs the kernel's wake-up latency.  Where libc's
``clock_nanosleep`` cannot be had, ``time.sleep`` (relative) stands in.

:func:`realtime_setup` gives the calling thread SCHED_FIFO and a CPU set where permitted, and
drops its timer slack to 1 ns (the default 50 us slack of a normal thread delays every wake-up);
what could not be had is reported, never fatal.

The backend (liva_fsw/core/ports.py) says what time it is and moves simulated time; the waiting
happens here, in the application (the core has no asyncio).
"""
from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import os
import selectors
import threading
import time

SPIN_S = 100e-6          # default busy-wait before each deadline (wake-up latency it absorbs)


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _load_libc():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.clock_nanosleep
        fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p]
        fn.restype = ctypes.c_int
        return libc, fn
    except (OSError, AttributeError):
        return None, None


_LIBC, _CLOCK_NANOSLEEP = _load_libc()
_TIMER_ABSTIME = 1
_CLOCK_MONOTONIC = getattr(time, "CLOCK_MONOTONIC", 1)
_PR_SET_TIMERSLACK = 29


def sleep_until_monotonic(t_wall: float) -> None:
    """Block the calling thread until ``time.monotonic() >= t_wall`` (an absolute wait on
    CLOCK_MONOTONIC, GIL released), or about then with the relative fall-back."""
    if _CLOCK_NANOSLEEP is not None:
        sec = int(t_wall)
        ts = _Timespec(sec, int((t_wall - sec) * 1e9))
        while True:
            rc = _CLOCK_NANOSLEEP(_CLOCK_MONOTONIC, _TIMER_ABSTIME, ctypes.byref(ts), None)
            if rc != 4:          # EINTR: a signal; the deadline is absolute, so just wait again
                return
    d = t_wall - time.monotonic()
    if d > 0:
        time.sleep(d)

from liva_fsw.core.config import ConfigError


class RealClock:
    kind = "realtime"

    def __init__(self, now=time.monotonic, spin_s: float = SPIN_S):
        self.now = now
        self.spin_s = float(spin_s)
        self._is_monotonic = now is time.monotonic
        self._spin = None
        if self.spin_s > 0:
            from liva_fsw.app.daemon import spin
            if spin.available():
                self._spin = spin.spin_for        # the spin without the GIL (spin.py)

    def wait_until(self, t: float, *, fast: bool = False) -> None:
        """Block until ``now() >= t``: absolute sleep to ``t - spin_s``, then spin (without the
        GIL where spin.py can, the last microseconds in Python on the clock itself)."""
        now = self.now
        d = t - now()
        if d <= 0:
            return
        # the clock's deadline on CLOCK_MONOTONIC (a backend's clock may be offset from it)
        t_wall = t if self._is_monotonic else time.monotonic() + d
        if d > self.spin_s:
            sleep_until_monotonic(t_wall - self.spin_s)
        if self._spin is not None:
            self._spin(t_wall - time.monotonic() - 2e-6)
        while now() < t:
            pass

    async def sleep_until(self, t: float, *, fast: bool = False) -> None:
        d = t - self.now()
        if d > 0:
            await asyncio.sleep(d)
        else:
            await asyncio.sleep(0)


class SteppedClock:
    """Simulated time of a ``"fast"`` backend.  ``fast=True`` (mission running): advance without
    sleeping; otherwise pace at wall-clock rate."""

    kind = "fast"

    def __init__(self, backend):
        self.backend = backend
        self.now = backend.now
        self._wall0 = time.monotonic()
        self._sim0 = backend.now()
        self.yields = 0

    def _pace(self, t: float, fast: bool) -> float:
        """Wall-clock seconds to wait before simulated time ``t`` (0 when fast or behind)."""
        if fast:
            self._wall0 = time.monotonic()
            self._sim0 = t
            return 0.0
        wall_target = self._wall0 + (t - self._sim0)
        d = wall_target - time.monotonic()
        if d < -0.5:               # fell behind (e.g. after a fast phase): re-anchor
            self._wall0 = time.monotonic()
            self._sim0 = t
        return d

    def wait_until(self, t: float, *, fast: bool = False) -> None:
        d = self._pace(t, fast)
        if d > 0:
            sleep_until_monotonic(time.monotonic() + d)
        self.backend.advance_to(t)
        self.yields += 1

    async def sleep_until(self, t: float, *, fast: bool = False) -> None:
        d = self._pace(t, fast)
        if d > 0:
            await asyncio.sleep(d)
        self.backend.advance_to(t)
        self.yields += 1
        await asyncio.sleep(0)


def devices_on_their_own_time(cfg) -> tuple[list[str], list[str]]:
    """(drivers that talk to a real device on its own time, drivers that live in a simulated
    world) of the daemon config: a driver class without ``needs_world`` is the former."""
    from liva_fsw.core import registry
    real, simulated = [], []
    for role in ("attitude", "position", "thrusters"):
        spec = getattr(cfg, role)
        cls = registry.load(role, spec.name)
        (simulated if getattr(cls, "needs_world", False) else real).append(f"drivers.{role} = {spec.name!r}")
    return real, simulated


def check_clock(cfg) -> None:
    """Refuse a fast (simulated) clock that would drive a real device: ConfigError naming them.

    A fast clock moves only when the daemon advances it, and it does not while a driver opens
    or waits for its device: the MAVLink driver's send slots and its neutral confirmation then
    stand still ("did not confirm neutral ... within 3 s"), and what it stamps is not the
    device's time.  A real device needs the real-time clock (``--realtime``)."""
    sim = getattr(cfg, "sim", None)
    if sim is None or sim.clock != "fast":
        return
    real, simulated = devices_on_their_own_time(cfg)
    if real and simulated:      # (only real devices: the simulated backend keeps monotonic time)
        raise ConfigError(cfg.file, "sim.clock", "fast",
                          f"\"realtime\" (liva-fsw run --realtime): {', '.join(real)} talk"
                          f"{'s' if len(real) == 1 else ''} to a real device on its own time, which a fast "
                          "simulated clock (moved only by the daemon's loop) cannot drive")


def clock_for(backend, *, spin_s: float = SPIN_S):
    """The clock the daemon's loop runs on for this backend."""
    if backend.clock_kind == "fast":
        return SteppedClock(backend)
    if backend.clock_kind == "realtime":
        return RealClock(backend.now, spin_s=spin_s)
    raise ValueError(f"backend clock kind {backend.clock_kind!r}: 'realtime' or 'fast'")


def new_event_loop() -> asyncio.AbstractEventLoop:
    """A select()-based event loop: microsecond sleep resolution (epoll rounds to milliseconds)."""
    return asyncio.SelectorEventLoop(selectors.SelectSelector())


CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"


class CpuLatencyRequest:
    """A PM QoS CPU latency request (the kernel's ``/dev/cpu_dma_latency``, Documentation/power/
    pm_qos_interface.rst): while the file is held open with a 32-bit value ``us`` written to it,
    no CPU enters an idle state whose exit latency exceeds ``us`` microseconds; closing it (or the
    process ending) withdraws the request.  cyclictest holds ``0`` for its whole run by default,
    so a loop compared with it must hold the same request to be compared at all.

    Measured on the development VM (SCHED_FIFO 80, CPU 1, idle machine; ``bench loop``'s empty
    loop, the daemon's wait with no spin): wake-up lateness p50 / p99 50.8 / 200 us without the
    request, 20.7 / 39.4 us with 0 us held (cyclictest: 18 / 26 us); with the default 100 us spin,
    p99 104.6 -> 1.4 us.  The price is power: the CPUs stay in shallow idle states while the
    daemon flies (on a Pi 4 class board a fraction of a watt beside the thrusters' hundreds).

    ``open()`` never raises: it returns the line saying what was done or why not (the device
    is root's, 0600, unless a udev rule gives it to the service's group: systemd/)."""

    def __init__(self, us: int, path: str = CPU_LATENCY_DEVICE):
        self.us = int(us)
        self.path = path
        self.fd: int | None = None

    def open(self) -> str:
        import struct
        if self.fd is not None:
            return f"CPU latency request {self.us} us held ({self.path})"
        try:
            fd = os.open(self.path, os.O_WRONLY | getattr(os, "O_CLOEXEC", 0))
        except OSError as exc:
            return (f"CPU latency request {self.us} us not made ({self.path}: {exc.strerror or exc}): "
                    "idle states may delay each wake-up (docs/daemon.md, \"Timing\")")
        try:
            os.write(fd, struct.pack("=i", self.us))
        except OSError as exc:
            os.close(fd)
            return f"CPU latency request {self.us} us refused ({self.path}: {exc.strerror or exc})"
        self.fd = fd
        return f"CPU latency request {self.us} us ({self.path})"

    def close(self) -> None:
        fd, self.fd = self.fd, None
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> "CpuLatencyRequest":
        self.note = self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class OthersOff:
    """Move every other thread of this process off ``cpus`` (the control thread's CPUs), so that
    nothing of the daemon's own runs on them while the control thread sleeps between two
    deadlines and leaves its caches cold; threads started later inherit their creator's set, so
    they stay off too.  :meth:`restore` gives the threads still alive their old sets back (a
    process that runs several daemons, the tests, keeps all its CPUs).  Never raises: ``note``
    says what was done or why not.

    Measured (the 1 kHz loop, SCHED_FIFO 80 on CPU 1, idle machine, 20 s each, two pairs): ticks
    over 100 us 14.2 % and 7.0 % with the other threads free to use CPU 1, 3.0 % and 3.2 % with
    them kept on CPU 0; tick p99 184 / 143 us against 122 / 138 us (docs/performance.md)."""

    def __init__(self, cpus):
        self.saved: dict[int, set] = {}
        self.note = ""
        if not cpus or not hasattr(os, "sched_setaffinity"):
            return
        want = set(int(c) for c in cpus)
        try:
            rest = os.sched_getaffinity(os.getpid()) - want    # the main thread's set, less the control CPUs
            if not rest:
                self.note = f"other threads left on all CPUs (none besides {sorted(want)})"
                return
            me = threading.get_native_id()
            for name in os.listdir("/proc/self/task"):
                tid = int(name)
                if tid == me:
                    continue
                try:
                    old = os.sched_getaffinity(tid)
                    os.sched_setaffinity(tid, rest)
                    self.saved[tid] = old
                except (PermissionError, OSError):
                    pass
            self.note = f"other threads ({len(self.saved)}) on CPUs {sorted(rest)}"
        except (OSError, ValueError) as exc:
            self.note = f"other threads not moved off {sorted(want)} ({getattr(exc, 'strerror', None) or exc})"

    def restore(self) -> None:
        saved, self.saved = self.saved, {}
        for tid, old in saved.items():
            try:
                os.sched_setaffinity(tid, old)
            except (PermissionError, OSError):
                pass                         # (the thread has ended)


def realtime_setup(priority: int = 0, cpus=()) -> list[str]:
    """Real-time settings for the calling thread, each where permitted: timer slack 1 ns,
    SCHED_FIFO at ``priority`` (1..99; 0 leaves the policy alone), affinity to ``cpus`` (empty:
    leave it).  Returns one line per setting saying what was done or why not (never raises)."""
    notes = []
    if _LIBC is not None:
        try:
            if _LIBC.prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0:
                notes.append("timer slack 1 ns")
            else:
                notes.append(f"timer slack unchanged (prctl: errno {ctypes.get_errno()})")
        except AttributeError:
            pass
    if priority:
        if not hasattr(os, "sched_setscheduler"):
            notes.append(f"SCHED_FIFO {priority} not available on this platform: normal scheduling")
        else:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
                notes.append(f"SCHED_FIFO priority {priority}")
            except (PermissionError, OSError) as exc:
                notes.append(f"SCHED_FIFO {priority} not permitted ({exc.strerror or exc}): normal scheduling "
                             "(give the service CAP_SYS_NICE / LimitRTPRIO, docs/daemon.md)")
    if cpus:
        if not hasattr(os, "sched_setaffinity"):
            notes.append(f"CPU affinity {sorted(cpus)} not available on this platform")
        else:
            try:
                os.sched_setaffinity(0, set(int(c) for c in cpus))
                notes.append(f"CPU affinity {sorted(cpus)}")
            except (PermissionError, OSError, ValueError) as exc:
                notes.append(f"CPU affinity {sorted(cpus)} not set ({getattr(exc, 'strerror', None) or exc})")
    return notes
