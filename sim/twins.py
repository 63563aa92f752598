"""Simulated drivers that live in the simulated vehicle (:class:`~liva_fsw.sim.world.SimWorld`).

The three twins honour the same contracts as the real drivers (liva_fsw/core/ports.py) and the
real ones' timing:

* :class:`SimAttitude` -- an AHRS sampling at ``rate_hz`` (default 200 Hz, a VN-100's usual
  output rate), each sample stamped at reception ``latency_s`` after it was measured;
* :class:`SimPosition` -- the camera pose mapper: a frame every 1/``rate_hz`` (30 fps), the fix
  available ``latency_s`` after capture (image processing) and stamped with the capture time;
* :class:`SimThrusters` -- an ESC board that applies the newest command at its own update rate
  (``update_rate_hz``) after ``latency_s``, and reports what it outputs (``output()``), like
  ``SERVO_OUTPUT_RAW``.  Thrust is the calibration table's steady state for the output PWM.

Each declares ``needs_world = True`` and takes the world as its constructor's ``world=``: the
simulated backend (liva_fsw/sim/backend.py) creates them, ``cls(options, clock=..., world=...)``.

Failures on demand, for the failsafe tests and for operators trying the GCS: ``fail(mode)`` with
``"silence"`` (no more samples / the board stops answering), ``"bad_data"`` (non-finite samples /
a board reporting garbage), ``"drop_link"`` (thrusters: commands no longer reach the board, which
-- like ArduSub's RC passthrough -- holds its last output) and ``None`` to heal.  They can also be
scheduled from the options (``fail_at_s`` + ``fail_mode``).
"""
from __future__ import annotations

import math
from collections import deque
from typing import ClassVar

import numpy as np

from liva_fsw.core.config import Section
from liva_fsw.core.ports import AttitudeSample, AttitudeSource, DriverError, PositionFix, PositionSource, ThrusterOutput
from liva_fsw.sim.world import SimWorld

FAIL_MODES = (None, "silence", "bad_data", "drop_link")


def _world_of(world, who: str) -> SimWorld:
    if not isinstance(world, SimWorld):
        raise DriverError(f"{who}: a twin of the simulated world needs world= a SimWorld, got {world!r} "
                          "(the simulated backend gives it: liva-fsw run --sim)")
    return world


class _Failable:
    fail_mode: str | None = None

    def _init_fail(self, s: Section) -> None:
        """``fail_mode`` (one of FAIL_MODES) from ``fail_at_s`` on (options Section ``s``)."""
        self.fail_mode = None
        mode = s.choice("fail_mode", None, choices=FAIL_MODES)
        self._fail_at = None
        if mode is not None:
            self._fail_at = s.number("fail_at_s", 0.0, lo=0.0, hi=1e6)
        self._scheduled = mode

    def fail(self, mode: str | None) -> None:
        if mode not in FAIL_MODES:
            raise ValueError(f"fail mode must be one of {FAIL_MODES}, got {mode!r}")
        self.fail_mode = mode

    def _resample(self, t: float, world) -> None:
        """Replace the sample measured at time t (the world changed at that instant)."""
        self._pending = deque(p for p in self._pending if abs(p[2] - t) > 1e-12)
        if self._latest is not None and abs(self._captured - t) <= 1e-12:
            self._latest = self._prev_latest
        self._next = t
        self._sample_now(t, world)

    def _check_schedule(self, t: float) -> None:
        if self._fail_at is not None and t >= self._fail_at:
            self.fail_mode = self._scheduled
            self._fail_at = None


class _DelayedSensor(_Failable):
    """What the simulated sensors share: a sample rate, a delivery latency, optional noise, the
    failures on demand, and a queue of samples that become visible when their latency has passed."""

    def _init_sensor(self, s: Section, *, rate_hz: float, latency_s: float,
                     latency_hi: float, noise_key: str, seed: int) -> None:
        self.rate = s.number("rate_hz", rate_hz, lo=0.1, hi=10000.0)
        self.latency = s.number("latency_s", latency_s, lo=0.0, hi=latency_hi)
        self.noise = s.number(noise_key, 0.0, lo=0.0, hi=1.0)
        self._rng = np.random.default_rng(s.integer("seed", seed, lo=0, hi=2**32 - 1))
        self._init_fail(s)
        self._pending: deque = deque()
        self._latest = None
        self._prev_latest = None
        self._captured = -math.inf
        self._next = 0.0

    def _open(self):
        self.world.attach(self)

    def _close(self):
        pass

    def _due(self, t: float) -> bool:
        """True when a sample is due at t (rate gate) and the sensor is not silenced."""
        self._check_schedule(t)
        if t + 1e-12 < self._next:
            return False
        self._next = max(self._next + 1.0 / self.rate, t)
        return self.fail_mode != "silence"

    def _deliver(self) -> int:
        """Make the samples whose latency has passed visible; returns how many."""
        now = self.world.now()
        n = 0
        with self.world.lock:
            while self._pending and self._pending[0][0] <= now + 1e-12:
                _, sample, cap = self._pending.popleft()
                self._prev_latest, self._latest, self._captured = self._latest, sample, cap
                n += 1
        return n


class SimAttitude(_DelayedSensor, AttitudeSource):
    """Options: rate_hz (200), latency_s (0.002), noise_rad (0), fail_mode, fail_at_s."""

    needs_world: ClassVar[bool] = True

    def __init__(self, options=None, *, clock=None, world: SimWorld | None = None):
        options = dict(options or {})
        self.world = _world_of(world, "sim attitude")
        super().__init__(options, clock=clock or self.world.now)
        self._init_sensor(self.option_section(), rate_hz=200.0, latency_s=0.002, latency_hi=1.0,
                          noise_key="noise_rad", seed=11)
        self.samples = 0

    def _sample_now(self, t: float, world) -> None:
        if not self._due(t):
            return
        eta, nu = world.plant.eta, world.plant.nu
        euler = np.array(eta[3:6], dtype=float) + world.noise[3:6]
        rates = np.array(nu[3:6], dtype=float)
        if self.noise:
            euler = euler + self._rng.normal(0.0, self.noise, 3)
        if self.fail_mode == "bad_data":
            euler = np.array([np.nan, 0.0, np.inf])
        self._pending.append((t + self.latency, AttitudeSample(t=t + self.latency, euler=euler, rates=rates,
                                                                t_sensor=t), t))

    def latest(self) -> AttitudeSample | None:
        self.samples += self._deliver()
        return self._latest

    def stats(self):
        return {"samples": self.samples, "rate_hz": self.rate, "fail": self.fail_mode or ""}


class SimPosition(_DelayedSensor, PositionSource):
    """Options: rate_hz (30), latency_s (0.05), noise_m (0), fail_mode, fail_at_s."""

    needs_world: ClassVar[bool] = True

    def __init__(self, options=None, *, clock=None, world: SimWorld | None = None):
        options = dict(options or {})
        self.world = _world_of(world, "sim position")
        super().__init__(options, clock=clock or self.world.now)
        self._init_sensor(self.option_section(), rate_hz=30.0, latency_s=0.05, latency_hi=2.0,
                          noise_key="noise_m", seed=12)
        self.fixes = 0
        self._reason: str | None = "no frame yet"

    def _sample_now(self, t: float, world) -> None:
        if not self._due(t):
            return
        xyz = np.array(world.plant.eta[0:3], dtype=float) + world.noise[0:3]
        if self.noise:
            xyz = xyz + self._rng.normal(0.0, self.noise, 3)
        if self.fail_mode == "bad_data":
            xyz = np.array([np.nan, np.nan, np.nan])
        # stamped with the capture time, available after the processing latency
        self._pending.append((t + self.latency, PositionFix(t=t, xyz=xyz, quality={"sim": True}), t))

    def latest(self) -> PositionFix | None:
        n = self._deliver()
        if n:
            self.fixes += n
            self._reason = None
        return self._latest

    def no_fix_reason(self):
        if self.fail_mode == "silence":
            return "no frames (simulated camera silent)"
        return self._reason

    def stats(self):
        return {"fixes": self.fixes, "rate_hz": self.rate, "fail": self.fail_mode or ""}


class SimThrusters(_Failable, ThrusterOutput):
    """Options: update_rate_hz (400), latency_s (0.002), pwm_*_us (from the vehicle's
    calibration unless given), fail_mode, fail_at_s."""

    needs_world: ClassVar[bool] = True

    def __init__(self, options=None, *, clock=None, world: SimWorld | None = None):
        options = dict(options or {})
        self.world = _world_of(world, "sim thrusters")
        tm = self.world.vehicle.thrusters
        options.setdefault("pwm_min_us", tm.pwm_min_us)
        options.setdefault("pwm_neutral_us", tm.pwm_neutral_us)
        options.setdefault("pwm_max_us", tm.pwm_max_us)
        options.setdefault("channels", tm.n)
        super().__init__(options, clock=clock or self.world.now)
        s = self.option_section()
        self.rate = s.number("update_rate_hz", 400.0, lo=0.1, hi=10000.0)
        self.latency = s.number("latency_s", 0.002, lo=0.0, hi=1.0)
        self._init_fail(s)
        self._cmds: deque = deque()
        self._out: np.ndarray | None = None     # what the board outputs (None: no pulse yet)
        self._next = 0.0
        self.n_sent = 0                         # commands that reached the board (sent() is the contract's)
        self.applied = 0
        self.dropped = 0

    def _open(self):
        self.world.attach(self)

    def _close(self):
        pass

    def _sample_now(self, t, world):
        pass

    def _send(self, pwm_us: np.ndarray) -> None:
        t = self.world.now()
        with self.world.lock:
            self._check_schedule(self.world.t)
            if self.fail_mode in ("drop_link", "silence"):
                self.dropped += 1
                return
            self._cmds.append((t + self.latency, pwm_us))     # (command()'s read-only vector: kept as it is)
            self.n_sent += 1
            if len(self._cmds) > 1000:
                self._cmds.popleft()

    def _apply(self, t: float) -> np.ndarray | None:
        """Called by the world each physics step: at the board's update instants, output the newest
        command that has arrived; returns the PWM on the wires (None: no pulse yet)."""
        self._check_schedule(t)
        if t + 1e-12 >= self._next:
            self._next = max(self._next + 1.0 / self.rate, t)
            newest = None
            while self._cmds and self._cmds[0][0] <= t + 1e-12:
                newest = self._cmds.popleft()[1]
            if newest is not None:
                self._out = newest
                self.applied += 1
        return self._out

    def output(self) -> np.ndarray | None:
        with self.world.lock:
            if self.fail_mode == "silence":
                return None
            if self.fail_mode == "bad_data":
                return np.full(self.n_channels, np.nan)
            return None if self._out is None else self._out.copy()

    def link_ok(self) -> bool:
        return self.is_open and self.fail_mode not in ("drop_link", "silence")

    def stats(self):
        s = super().stats()
        s.update({"sent": self.n_sent, "applied": self.applied, "dropped": self.dropped,
                  "update_rate_hz": self.rate, "fail": self.fail_mode or ""})
        return s
