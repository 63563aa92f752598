"""The simulated thruster bench (paper §2.5, Figure 3, eq. 18) and its thruster-output driver.

A thruster with a deadband, noise and dynamics (a dead time, then a first-order spin-up and a
faster spin-down, rate-limited: the ``[dynamics]`` table, the same fields as the calibration
file's :class:`liva_fsw.core.thruster.ThrusterDynamics`) sits on a lever; the lever pushes a
load cell (eq. 18: ``F_T * l1 = F_measured * l2``); a current/voltage sensor sees what it draws
from a supply with internal resistance.  A simulated microcontroller samples them at the load-cell
amplifier's rate and prints the text lines of :mod:`liva_fsw.calib.bench_instruments` on a pty
(a :class:`liva_fsw.sim.uart.SimUart`), so the real serial reader is exercised.  The thruster's true behaviour is a data
file (``liva_fsw/data/sim_bench_thruster.toml``, pyvisa-sim style), not code.

:class:`SimBenchThrusterOutput` is the ``ThrusterOutput`` (driver name ``sim-bench``) that drives
it: the sweep tool talks to it exactly as it will talk to the MAVLink ESC driver.
"""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.interpolate import PchipInterpolator

from liva_fsw.core.config import ConfigError, Section, data_path, load_toml
from liva_fsw.core.constants import STANDARD_GRAVITY_M_S2
from liva_fsw.core.ports import DriverError, ThrusterOutput
from liva_fsw.calib.bench_instruments import format_line
from liva_fsw.sim.uart import SimUart

DEFAULT_FILE = "sim_bench_thruster.toml"


@dataclass(frozen=True)
class BenchSpec:
    """The simulated bench's truth (loaded from the data file)."""
    pwm_us: np.ndarray
    thrust_n: np.ndarray
    current_a: np.ndarray
    supply_voltage_v: float
    supply_resistance_ohm: float
    dead_time_s: float                  # new PWM -> the first change of thrust
    spin_up_time_constant_s: float      # first order while |thrust| grows
    spin_down_time_constant_s: float    # ... while it falls
    slew_limit_n_per_s: float           # |d thrust / dt| at most (inf: none)
    thrust_noise_n: float
    current_noise_a: float
    voltage_noise_v: float
    l1_m: float
    l2_m: float
    offset_counts: float
    counts_per_n: float
    noise_counts: float
    sample_rate_hz: float
    garbage_rate: float
    checksum: bool
    source: str
    # the current the thruster, its ESC and its wiring are built for: the bench's over-current
    # limit when this thruster is swept (``calib thrusters sweep`` without --max-current-a)
    rated_current_a: float = 40.0

    @property
    def dynamics(self):
        """The truth as the calibration file's type (what a step-response fit should recover)."""
        from liva_fsw.core.thruster import ThrusterDynamics
        return ThrusterDynamics(self.dead_time_s, self.spin_up_time_constant_s, self.spin_down_time_constant_s,
                                self.slew_limit_n_per_s, f"simulated bench thruster ({self.source})", False)

    def thrust_at(self, pwm_us) -> np.ndarray:
        """True steady-state thrust [N] (PCHIP through the table)."""
        return _pchip(self.pwm_us, self.thrust_n)(np.clip(pwm_us, self.pwm_us[0], self.pwm_us[-1]))

    def current_at(self, pwm_us) -> np.ndarray:
        return _pchip(self.pwm_us, self.current_a)(np.clip(pwm_us, self.pwm_us[0], self.pwm_us[-1]))


_PCHIP_CACHE: dict = {}


def _pchip(x: np.ndarray, y: np.ndarray) -> PchipInterpolator:
    key = (x.tobytes(), y.tobytes())
    if key not in _PCHIP_CACHE:
        _PCHIP_CACHE[key] = PchipInterpolator(x, y)
    return _PCHIP_CACHE[key]


def load_bench_spec(path: str | Path | None = None, **overrides) -> BenchSpec:
    """Read the simulated thruster's data file; keyword overrides replace fields (e.g. a short
    ``spin_up_time_constant_s`` for a time-compressed CI sweep; ``time_constant_s`` sets both time
    constants)."""
    from liva_fsw.core.thruster import parse_dynamics
    path = Path(path) if path else data_path(DEFAULT_FILE)
    doc = Section(load_toml(path), path)
    th, lv, lc, mcu = doc.sub("thruster"), doc.sub("lever"), doc.sub("loadcell"), doc.sub("mcu")
    dyn = parse_dynamics(doc.sub("dynamics"), path)
    pwm = th.vector("pwm_us", lo=500, hi=2500)
    thr = th.vector("thrust_n", len(pwm), lo=-1e4, hi=1e4)
    cur = th.vector("current_a", len(pwm), lo=0, hi=1000.0)
    if np.any(np.diff(pwm) <= 0):
        k = int(np.nonzero(np.diff(pwm) <= 0)[0][0]) + 1
        raise ConfigError(path, f"thruster.pwm_us[{k}]", float(pwm[k]), "strictly increasing")
    if np.any(np.diff(thr) < 0):
        k = int(np.nonzero(np.diff(thr) < 0)[0][0]) + 1
        raise ConfigError(path, f"thruster.thrust_n[{k}]", float(thr[k]), "non-decreasing")
    spec = BenchSpec(
        pwm, thr, cur,
        th.number("supply_voltage_v", lo=0, lo_open=True, hi=100.0), th.number("supply_resistance_ohm", 0.0, lo=0, hi=10.0),
        dyn.dead_time_s, dyn.spin_up_time_constant_s, dyn.spin_down_time_constant_s, dyn.slew_limit_n_per_s,
        th.number("thrust_noise_n", lo=0, hi=100.0), th.number("current_noise_a", lo=0, hi=100.0),
        th.number("voltage_noise_v", 0.0, lo=0, hi=10.0),
        lv.number("l1_m", lo=0, lo_open=True, hi=10.0), lv.number("l2_m", lo=0, lo_open=True, hi=10.0),
        lc.number("offset_counts", lo=-1e9, hi=1e9), lc.number("counts_per_n", lo=1, hi=1e9), lc.number("noise_counts", lo=0, hi=1e9),
        mcu.number("sample_rate_hz", lo=1, hi=5000), mcu.number("garbage_rate", 0.0, lo=0, hi=1),
        mcu.boolean("checksum", True), str(path),
        rated_current_a=th.number("rated_current_a", 40.0, lo=0.1, hi=500.0))
    if spec.rated_current_a < float(np.max(cur)):
        raise ConfigError(path, "thruster.rated_current_a", spec.rated_current_a,
                          f"at least the table's largest current ({float(np.max(cur)):g} A): a sweep of this "
                          "thruster would otherwise always abort")
    doc.finish()
    if "time_constant_s" in overrides:
        tau = overrides.pop("time_constant_s")
        overrides.setdefault("spin_up_time_constant_s", tau)
        overrides.setdefault("spin_down_time_constant_s", tau)
    bad = set(overrides) - set(BenchSpec.__dataclass_fields__)
    if bad:
        raise ConfigError(path, ", ".join(sorted(bad)), "<override>", f"fields of {DEFAULT_FILE}")
    return replace(spec, **{k: float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v
                            for k, v in overrides.items()})


class SimBench:
    """The bench: thruster + lever + load cell + current sensor + microcontroller on a pty."""

    def __init__(self, spec: BenchSpec | None = None, *, seed: int | None = 0, neutral_us: float = 1500.0):
        self.spec = spec or load_bench_spec()
        self.rng = np.random.default_rng(seed)
        self._pwm = float(neutral_us)
        self._history: deque = deque([(-math.inf, float(neutral_us))])   # (time, PWM) of every change
        self._thrust = 0.0
        self._current = 0.0
        self.hung_mass_kg = 0.0
        self.silent = False
        self._extra: list[bytes] = []
        self.uart: SimUart | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.port = ""
        self.lines_sent = 0
        self.lines_dropped = 0
        self.pwm_log: list[tuple[float, float]] = []   # (time, pwm) every change the thruster saw
        self.f_full = max(float(np.max(np.abs(self.spec.thrust_n))), 1e-9)

    def start(self) -> "SimBench":
        if self._thread is not None:
            return self
        # the microcontroller's UART: the line rate is not modelled; what the pty cannot take now
        # waits in its transmit FIFO, lost when the FIFO overflows (nobody reads)
        self.uart = SimUart(None, hold_unsent_bytes=self.TX_FIFO, on_lost=self._lost)
        self.port = self.uart.port
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim-bench-mcu", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self.uart is not None:
            self.uart.close()
            self.uart = None

    # --- what the bench engineer / the ESC do ---
    def set_pwm(self, pwm_us: float) -> None:
        with self._lock:
            if pwm_us != self._pwm:
                now = time.monotonic()
                self.pwm_log.append((now, float(pwm_us)))
                self._history.append((now, float(pwm_us)))
            self._pwm = float(pwm_us)

    SUBSTEP_S = 2.5e-4      # the thruster's dynamics are integrated in steps this long

    def _pwm_at(self, t: float) -> float:
        """The PWM commanded at time t (the ESC sees it ``dead_time_s`` later)."""
        h = self._history
        while len(h) > 1 and h[1][0] <= t:        # drop what no later call can need
            h.popleft()
        return h[0][1]

    def _advance(self, t0: float, t1: float) -> None:
        """Integrate the thrust and current from t0 to t1: the PWM of ``dead_time_s`` ago sets the
        steady state; first order toward it (spin-up constant while |thrust| grows, spin-down
        otherwise), the change per step at most the slew limit."""
        sp = self.spec
        t = t0
        f, cur = self._thrust, self._current
        last_pwm, f_ss, i_ss = None, 0.0, 0.0
        while t < t1 - 1e-12:
            h = min(self.SUBSTEP_S, t1 - t)
            t += h
            with self._lock:
                pwm = self._pwm_at(t - sp.dead_time_s)
            if pwm != last_pwm:
                f_ss, i_ss, last_pwm = float(sp.thrust_at(pwm)), float(sp.current_at(pwm)), pwm
            growing = abs(f_ss) > abs(f) and f_ss * f >= 0.0
            tau = sp.spin_up_time_constant_s if growing else sp.spin_down_time_constant_s
            a = 1.0 - math.exp(-h / tau) if tau > 0 else 1.0
            df = a * (f_ss - f)
            lim = sp.slew_limit_n_per_s * h
            if df > lim:
                df = lim
            elif df < -lim:
                df = -lim
            f += df
            cur += a * (i_ss - cur)
        self._thrust, self._current = f, cur

    @property
    def pwm_us(self) -> float:
        return self._pwm

    def hang_mass(self, mass_kg: float) -> None:
        """Hang a known mass on the load cell (the scale step)."""
        self.hung_mass_kg = float(mass_kg)

    def inject(self, data: bytes) -> None:
        """Put raw bytes on the wire (garbage, banners) before the next line."""
        with self._lock:
            self._extra.append(data)

    # --- the microcontroller ---
    def _run(self) -> None:
        sp = self.spec
        period = 1.0 / sp.sample_rate_hz
        t0 = time.monotonic()
        last = t0
        nxt = t0
        while not self._stop.is_set():
            nxt += period
            delay = nxt - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                nxt = time.monotonic()
            now = time.monotonic()
            dt, last = now - last, now
            with self._lock:
                extra, self._extra = self._extra, []
            self._advance(now - dt, now)
            rng = self.rng
            # turbulence grows with thrust (thrust_noise_n is its 1 sigma at full thrust); at rest only
            # the amplifier's own noise remains
            f_t = self._thrust + rng.normal(0, sp.thrust_noise_n * abs(self._thrust) / self.f_full)
            f_cell = f_t * sp.l1_m / sp.l2_m + self.hung_mass_kg * STANDARD_GRAVITY_M_S2   # eq. 18
            counts = round(sp.offset_counts + sp.counts_per_n * f_cell + rng.normal(0, sp.noise_counts))
            cur = max(0.0, self._current + rng.normal(0, sp.current_noise_a))
            volt = sp.supply_voltage_v - sp.supply_resistance_ohm * self._current + rng.normal(0, sp.voltage_noise_v)
            line = format_line(int((now - t0) * 1000), "R", counts, cur, volt, with_checksum=sp.checksum).encode()
            if sp.garbage_rate and rng.random() < sp.garbage_rate:
                k = int(rng.integers(1, len(line) - 3))
                line = line[:k] + bytes([line[k] ^ 0x5A]) + line[k + 1:]
            if self.silent:
                continue
            self._write(b"".join(extra) + line)

    TX_FIFO = 4096

    def _write(self, data: bytes) -> None:
        """Like a UART with a transmit FIFO: what the pty cannot take now goes out on the next
        tick; when nobody reads and the FIFO overflows, its bytes are lost (as on a real wire)."""
        self.lines_sent += 1
        uart = self.uart
        if uart is not None:                  # None once stopped
            uart.write(data, time.monotonic())

    def _lost(self, data: bytes) -> None:
        self.lines_dropped += data.count(b"\n")


class SimBenchThrusterOutput(ThrusterOutput):
    """``ThrusterOutput`` driving the simulated bench (driver name ``sim-bench``).

    Options (besides the base class's PWM range and ``channels``): ``bench_file`` (the bench data
    file, default ``liva_fsw/data/sim_bench_thruster.toml``), ``bench_channel`` (which output the
    bench thruster is wired to, default 0), ``seed``, and any field of the data file to override
    (``time_constant_s``, ``sample_rate_hz``, ``thrust_noise_n``, ``garbage_rate``, ...).
    ``serial_port`` is the pty the bench's microcontroller prints on.
    """

    _OWN = {"bench_file", "bench_channel", "seed", "channels", "pwm_min_us", "pwm_neutral_us", "pwm_max_us",
            "config_file"}

    def __init__(self, options: dict | None = None, *, clock=time.monotonic):
        super().__init__(options, clock=clock)
        s = self.option_section()
        self.channel = s.integer("bench_channel", 0, lo=0, hi=self.n_channels - 1)
        self.seed = s.integer("seed", 0, lo=0, hi=2**32 - 1)
        overrides = {k: v for k, v in self.options.items() if k not in self._OWN}
        s.use(*self.options)                     # the bench file's fields: load_bench_spec checks them
        try:
            self.spec = load_bench_spec(self.options.get("bench_file"), **overrides)
        except ConfigError as exc:
            raise DriverError(f"sim-bench: {exc}") from None
        self.rated_current_a = self.spec.rated_current_a     # the sweep's default over-current limit
        self.bench: SimBench | None = None
        self.n_sent = 0                    # commands handed over (sent() is the contract's)

    def _open(self) -> None:
        self.bench = SimBench(self.spec, seed=self.seed,
                              neutral_us=float(self.pwm_neutral[self.channel])).start()

    def _close(self) -> None:
        if self.bench is not None:
            self.bench.stop()

    @property
    def serial_port(self) -> str:
        if self.bench is None:
            raise DriverError("sim-bench: not open")
        return self.bench.port

    def hang_mass(self, mass_kg: float) -> None:
        if self.bench is None:
            raise DriverError("sim-bench: not open")
        self.bench.hang_mass(mass_kg)

    def _send(self, pwm_us: np.ndarray) -> None:
        if self.bench is None:
            raise DriverError("sim-bench: command before open()")
        self.bench.set_pwm(float(pwm_us[self.channel]))
        self.n_sent += 1

    def output(self) -> np.ndarray | None:
        if self.bench is None:
            return None
        out = self.last_commanded.copy()
        out[self.channel] = self.bench.pwm_us
        return out

    def stats(self) -> dict:
        d = super().stats()
        d["sent"] = self.n_sent
        if self.bench is not None:
            d.update(lines_sent=self.bench.lines_sent, lines_dropped=self.bench.lines_dropped)
        return d
