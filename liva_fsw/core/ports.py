"""Driver contracts, one small abstract base per role (after python-can's ``BusABC``).

Roles:

* ``AttitudeSource`` -- attitude and body rates (an AHRS/IMU, or the autopilot's ATTITUDE).
* ``PositionSource`` -- x, y, z in the pool (NED) frame (the camera pose mapper).
* ``ThrusterOutput`` -- six thruster PWM outputs (a MAVLink ESC/autopilot board).

The contract is synchronous and non-blocking on its hot path: a driver owns its own I/O thread
(or process), stamps every sample with the monotonic clock *when it is received*, and the caller
only ever asks for the newest sample (``latest()``) or hands over a command (``command()``).
That one contract serves the asyncio daemon, the bench tools and the tests alike.

Life cycle: ``open()`` starts I/O, ``close()`` stops it; both are idempotent, and a driver is a
context manager.  ``stats()`` returns counters (rates, errors) for telemetry.

:class:`Backend` is what the daemon flies: the clock its drivers stamp with and the drivers
themselves.  This one is the vehicle (monotonic time, no world); a simulator injects its own
(liva_fsw/sim/backend.py), so the daemon never knows which it flies.
"""
from __future__ import annotations

import math
import threading
import time
from abc import ABC, ABCMeta, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, NamedTuple

import numpy as np

from liva_fsw.core import registry
from liva_fsw.core.config import ConfigError, Section

Clock = Callable[[], float]

NEUTRAL_TOL_US = 1.0     # a channel the board reports within this of neutral is neutral [us]


class DriverError(RuntimeError):
    """A driver could not start, or lost its device; the message says which and why."""


class DriverOptionError(ConfigError, DriverError):
    """A driver option is missing or not allowed: ``FILE: drivers.<role>.options.<key> = VALUE:
    what is allowed``.  Both a ConfigError (the configuration is wrong) and a DriverError (the
    driver cannot be made)."""


def options_section(options: dict, role: str) -> Section:
    """A driver's ``options`` table as a :class:`~liva_fsw.core.config.Section` whose errors
    (:class:`DriverOptionError`) name ``drivers.<role>.options.<key>``, in the file named by the
    ``config_file`` option when the caller gives one.  Every driver and twin validates its options
    through this."""
    return Section(options, options.get("config_file"), f"drivers.{role}.options.", DriverOptionError).use("config_file")


class _DriverMeta(ABCMeta):
    """Every driver's construction ends with :meth:`Driver.check_options`: once the most
    derived ``__init__`` has read its options, an option no one read is an error."""

    def __call__(cls, *args, **kwargs):
        obj = super().__call__(*args, **kwargs)
        obj.check_options()
        return obj


@dataclass(frozen=True)
class AttitudeSample:
    t: float                      # monotonic time of reception [s]
    euler: np.ndarray             # (phi, theta, psi) [rad], NED, ZYX convention
    rates: np.ndarray             # body rates (p, q, r) [rad/s]
    accel: np.ndarray | None = None   # body specific force [m/s^2], when the sensor gives it
    t_sensor: float | None = None     # the sensor's own time stamp [s], when it gives one


@dataclass(frozen=True)
class PositionFix:
    t: float                      # monotonic time of image capture [s] (not of processing)
    xyz: np.ndarray               # position of the body origin in the pool (NED) frame [m]
    euler: np.ndarray | None = None   # attitude the fix implies (cross-check against the IMU)
    covariance: np.ndarray | None = None  # 3x3 position covariance [m^2]
    quality: dict = field(default_factory=dict)   # markers used, reprojection error, ...


_F64 = np.dtype(np.float64)


class SentCommand(NamedTuple):
    """A PWM vector that really went out toward the thrusters (the applied command that F_hat,
    eq. 26, must see), as the thruster driver reports it through :meth:`ThrusterOutput.sent`.
    (A named tuple: made on the loop's thread at every ESC send, it costs a fifth of a frozen
    dataclass.)"""
    seq: int                      # 1 for the first transmission, +1 for each one after it
    t: float                      # when it went out, on the driver's clock [s]
    pwm_us: np.ndarray            # what went out, thruster order [us] (read-only)


class Driver(ABC, metaclass=_DriverMeta):
    """Common life cycle.  Subclasses implement ``_open``/``_close``.

    Options are read through :meth:`option_section` (one :class:`~liva_fsw.core.config.Section`
    per driver, so every read is recorded); after construction an option that no part of the
    driver read is a :class:`DriverOptionError` with a "did you mean" (``rate_hz`` for
    ``rate_hx``), like every other configuration key."""

    role: ClassVar[str] = ""
    deadline_gate: Any = None       # set_deadline_gate(): the control loop's, or None

    def __init__(self, options: dict | None = None, *, clock: Clock = time.monotonic):
        self.options = dict(options or {})
        self.clock = clock
        self._opened = False
        self._lock = threading.Lock()

    def set_deadline_gate(self, gate) -> None:
        """The daemon hands its drivers the control loop's deadline gate (an object with a
        ``wait()``: liva_fsw.app.daemon.gate.DeadlineGate).  A driver with a worker thread of its
        own (a serial reader, a MAVLink receiver, a camera solver) calls :meth:`_stand_aside`
        between two pieces of that work, after it has stamped what it received, so that its
        Python keeps off the GIL across the loop's deadlines."""
        self.deadline_gate = gate

    def _stand_aside(self) -> None:
        """A worker thread, between two pieces of its work: give the GIL back to a control pass
        in progress, stand aside if a deadline is near (nothing without a gate)."""
        g = self.deadline_gate
        if g is not None:
            g.wait()

    def open(self) -> None:
        with self._lock:
            if self._opened:
                return
            self._open()
            self._opened = True

    def close(self) -> None:
        with self._lock:
            if not self._opened:
                return
            try:
                self._close()
            finally:
                self._opened = False

    @property
    def is_open(self) -> bool:
        return self._opened

    def option_section(self) -> Section:
        """This driver's options for validation (:func:`options_section`): the same Section at
        every call, so :meth:`check_options` knows every option that was read."""
        sec = self.__dict__.get("_option_sec")
        if sec is None or sec.table is not self.options:
            sec = self.__dict__["_option_sec"] = options_section(self.options, self.role)
        return sec

    def check_options(self) -> None:
        """Raise :class:`DriverOptionError` for the first option no one read (after __init__)."""
        self.option_section().finish()

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def stats(self) -> dict[str, Any]:
        return {}

    @abstractmethod
    def _open(self) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...


class AttitudeSource(Driver):
    role = "attitude"

    @abstractmethod
    def latest(self) -> AttitudeSample | None:
        """Newest sample, or None if none has arrived yet."""


class PositionSource(Driver):
    role = "position"

    @abstractmethod
    def latest(self) -> PositionFix | None:
        """Newest valid fix, or None if there has never been one."""

    def no_fix_reason(self) -> str | None:
        """Why the newest frame gave no fix (None when it gave one)."""
        return None


class ThrusterOutput(Driver):
    """Thruster PWM output.  ``command()`` is the template method: it validates, clamps and
    counts, and only then hands a finite, in-range PWM vector to ``_send`` (python-can style).

    Options: ``pwm_min_us``, ``pwm_neutral_us``, ``pwm_max_us`` (scalars or per-channel lists),
    ``channels`` (number of thrusters, default 6).

    The applied command is part of the contract: :meth:`sent` is the newest vector that really
    went out, and when.  A driver that hands each command straight to its device
    (``transmits_on_schedule = False``, the default) has it recorded by :meth:`command`; one that
    transmits on a schedule of its own (a rate-limited link) calls :meth:`_record_sent` when it
    transmits.  The daemon and the simulator feed that, and only that, to F_hat.
    """

    role = "thrusters"
    transmits_on_schedule: ClassVar[bool] = False

    def __init__(self, options: dict | None = None, *, clock: Clock = time.monotonic):
        super().__init__(options, clock=clock)
        s = self.option_section()
        self.n_channels = s.integer("channels", 6, lo=1)
        self.pwm_min = self._per_channel(s, "pwm_min_us", 1100.0)
        self.pwm_neutral = self._per_channel(s, "pwm_neutral_us", 1500.0)
        self.pwm_max = self._per_channel(s, "pwm_max_us", 1900.0)
        if not (np.all(self.pwm_min < self.pwm_neutral) and np.all(self.pwm_neutral < self.pwm_max)):
            s.fail("pwm_neutral_us", self.pwm_neutral.tolist(),
                   f"between pwm_min_us {self.pwm_min.tolist()} and pwm_max_us {self.pwm_max.tolist()} on every channel")
        for a in (self.pwm_min, self.pwm_neutral, self.pwm_max):
            a.setflags(write=False)      # fixed for the driver's life (sanitize keeps them as lists)
        self._bounds: tuple | None = None
        self.rejected_non_finite = 0
        self.clamped = 0
        self.last_commanded: np.ndarray = self.pwm_neutral.copy()
        self._sent: SentCommand | None = None
        self._sent_lock = threading.Lock()

    def _per_channel(self, s: Section, key: str, default: float) -> np.ndarray:
        """A scalar for every channel, or one number per channel."""
        v = s.raw(key, default)
        if isinstance(v, (list, tuple, np.ndarray)):
            v = np.asarray(v).tolist()
            if isinstance(v, list) and len(v) == self.n_channels:
                return Section({key: v}, s.file, s.prefix, s.error).vector(key, self.n_channels)
            s.fail(key, v, f"a number or {self.n_channels} numbers (one per channel)")
        return np.full(self.n_channels, s.number(key, default))

    def sanitize(self, pwm_us) -> np.ndarray:
        """Finite, clamped copy of ``pwm_us``: a non-finite channel becomes neutral (counted),
        an out-of-range one is clamped (counted)."""
        if type(pwm_us) is np.ndarray and pwm_us.dtype == _F64 and pwm_us.ndim == 1:
            arr = pwm_us.copy()                  # (the caller's array is never changed)
        else:
            arr = np.array(pwm_us, dtype=float).reshape(-1)
        vals = arr.tolist()                      # Python floats
        if len(vals) != self.n_channels:
            raise ValueError(f"expected {self.n_channels} PWM values, got shape {np.shape(pwm_us)}")
        # on Python floats: for a handful of channels several times cheaper than numpy's
        # isfinite/clip/any chain (this runs at the ESC rate on the loop's thread).  The bounds as
        # Python lists are kept (the arrays are read-only; rebuilt if one is replaced).
        bounds = self._bounds
        if bounds is None or bounds[0] is not self.pwm_min or bounds[1] is not self.pwm_neutral \
                or bounds[2] is not self.pwm_max:
            lo, hi = self.pwm_min.tolist(), self.pwm_max.tolist()
            bounds = self._bounds = (self.pwm_min, self.pwm_neutral, self.pwm_max, lo,
                                     self.pwm_neutral.tolist(), hi, max(lo), min(hi))
        # the common case: every channel finite (a NaN or an inf anywhere makes the sum so; a sum
        # that overflows takes the channel-by-channel path below) and inside the band every
        # channel allows [max(pwm_min), min(pwm_max)]: nothing to change
        if math.isfinite(sum(vals)) and bounds[6] <= min(vals) and max(vals) <= bounds[7]:
            return arr
        lo, neutral, hi = bounds[3], bounds[4], bounds[5]
        bad = 0
        clamped = False
        for i in range(len(vals)):
            v = vals[i]
            if not math.isfinite(v):
                bad += 1
                v = vals[i] = neutral[i]
            if v < lo[i]:
                vals[i], clamped = lo[i], True
            elif v > hi[i]:
                vals[i], clamped = hi[i], True
        if bad:
            self.rejected_non_finite += bad
        if clamped:
            self.clamped += 1
        return np.array(vals, dtype=float)

    def command(self, pwm_us) -> np.ndarray:
        """Hand a PWM vector to the board (non-blocking); returns the sanitized vector handed on.
        That vector is a fresh array made read-only here, so that ``_send``, :meth:`sent` and
        ``last_commanded`` can all keep it without a copy of their own."""
        out = self.sanitize(pwm_us)
        out.flags.writeable = False
        self.last_commanded = out
        self._send(out)
        if not self.transmits_on_schedule:
            self._record_sent(out, owned=True)
        return out

    def sent(self) -> SentCommand | None:
        """The newest PWM vector that really went out, and when (None before the first)."""
        return self._sent

    def _record_sent(self, pwm_us: np.ndarray, t: float | None = None, *, owned: bool = False) -> None:
        """Note a transmission (any thread): ``pwm_us`` went out at ``t`` (default: now).
        ``owned``: ``pwm_us`` is :meth:`command`'s own read-only vector, kept as it is; any other
        vector is copied (and the copy made read-only), so nobody can edit what was sent."""
        if not owned:
            pwm_us = np.array(pwm_us, dtype=float)
            pwm_us.flags.writeable = False
        tt = self.clock() if t is None else float(t)
        with self._sent_lock:
            prev = self._sent
            self._sent = SentCommand(1 if prev is None else prev.seq + 1, tt, pwm_us)

    def neutral(self) -> np.ndarray:
        return self.command(self.pwm_neutral)

    @abstractmethod
    def _send(self, pwm_us: np.ndarray) -> None:
        """Queue a validated PWM vector for output (read-only and the driver's to keep)."""

    def output(self) -> np.ndarray | None:
        """The PWM the board reports it is outputting, or None if it reports nothing."""
        return None

    def output_is_neutral(self, tol_us: float = NEUTRAL_TOL_US) -> bool | None:
        """The board reports neutral on every channel, to ``tol_us`` (:func:`pwm_is_neutral`);
        None when it reports no output at all."""
        out = self.output()
        return None if out is None else pwm_is_neutral(out, self.pwm_neutral, tol_us)

    def confirm_neutral(self, timeout_s: float, *, tol_us: float = NEUTRAL_TOL_US,
                        poll_s: float = 0.005) -> bool | None:
        """Neutral until confirmed: command neutral, every ``poll_s``, until the board reports it
        on every channel (True), for at most ``timeout_s`` of wall time (False); None when the
        driver reports no output at all (nothing can confirm it).  Blocks the calling thread: the
        bench tools use it; the daemon, on its event loop and its backend's clock, runs its own
        loop over the same predicate (liva_fsw/app/daemon/output.py)."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.neutral()
            ok = self.output_is_neutral(tol_us)
            if ok is None or ok:
                return ok
            if time.monotonic() >= deadline:
                return False
            time.sleep(poll_s)

    def link_ok(self) -> bool:
        return self.is_open

    def stats(self) -> dict[str, Any]:
        return {"rejected_non_finite": self.rejected_non_finite, "clamped": self.clamped}


class Backend:
    """The vehicle the daemon flies: its clock and its drivers.  The daemon calls these hooks and
    nothing else; a simulated backend overrides them (liva_fsw/sim/backend.py).

    This one is the hardware: monotonic time (``clock_kind = "realtime"``), drivers made from the
    registry, no world (no true pose, nothing to advance).  Asyncio stays in the application: the
    backend only says what time it is and, on a ``"fast"`` clock, moves simulated time on.
    """

    clock_kind: str = "realtime"     # "realtime": time passes by itself; "fast": advance_to() moves it

    def setup(self, vehicle, *, mission_duration_s: float) -> None:
        """Before any driver is made: the vehicle the daemon flies, and its mission's length."""

    def now(self) -> float:
        """The clock the drivers stamp with and the daemon ticks on [s]."""
        return time.monotonic()

    def make_driver(self, role: str, name: str, options: dict) -> Driver:
        """The driver registered as (role, name), built with this backend's clock."""
        cls = registry.load(role, name)
        if getattr(cls, "needs_world", False):
            raise DriverError(f"{role} driver {name!r} lives in a simulated world, and this backend has none "
                              "(the vehicle); fly it on the simulated backend (liva-fsw run --sim)")
        return cls(dict(options), clock=self.now)

    def advance_to(self, t: float) -> None:
        """A ``"fast"`` clock: move simulated time (and the world) on to ``t``."""
        raise RuntimeError(f"the {type(self).__name__} clock runs by itself ({self.clock_kind}): nothing to advance")

    def start(self) -> None:
        """The drivers are open: time may start to run."""

    def catch_up(self, t: float) -> None:
        """A ``"realtime"`` clock, before each tick: bring anything simulated up to ``t``."""

    def mission_started(self, t: float, *, place: bool = False) -> None:
        """The mission's t = 0 is ``t`` (``place``: a simulator puts the vehicle at its start)."""

    def mission_ended(self, t: float) -> None:
        """The mission ended at ``t``."""

    def true_eta(self) -> np.ndarray | None:
        """The true pose eta (a simulator's truth), or None (on the vehicle nobody knows it)."""
        return None

    def metadata(self) -> dict[str, Any]:
        """What the flight log records about the backend (scenario, seed)."""
        return {"scenario": "", "seed": ""}

    def thrusters_have_dynamics(self) -> bool:
        """Whether the thrusters lag their command (dead time, spin-up): real ones always do, so
        the daemon's ``thrust_model = "auto"`` carries the calibration's dynamics behind F_hat."""
        return True

    def close(self) -> None:
        """The daemon has closed its drivers."""


def is_finite_vec(x: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(x)))


def pwm_is_neutral(pwm_us, neutral_us, tol_us: float = NEUTRAL_TOL_US) -> bool:
    """"The output is neutral": every channel of ``pwm_us`` within ``tol_us`` of ``neutral_us``
    (a non-finite channel never is)."""
    return bool(np.all(np.abs(np.asarray(pwm_us, dtype=float) - neutral_us) <= tol_us))


__all__ = ["AttitudeSample", "PositionFix", "SentCommand", "Driver", "AttitudeSource", "PositionSource",
           "ThrusterOutput", "DriverError", "DriverOptionError", "options_section", "Clock", "Backend", "is_finite_vec", "pwm_is_neutral", "NEUTRAL_TOL_US",
           "math"]
