"""Bench instruments over serial: load-cell amplifier + current/voltage sensor (paper §2.5, eq. 18).

On the thruster bench a microcontroller reads the load-cell amplifier (e.g. an HX711, raw 24-bit
counts) and a current/voltage sensor (e.g. an INA226 or a hall sensor + divider) and prints one
text line per reading.  The line format (ASCII, ``\\n`` or ``\\r\\n`` terminated)::

    $BENCH,<t_ms>,<kind>,<force>,<current_a>,<voltage_v>[*<HH>]

* ``t_ms``      -- the microcontroller's millis() (unsigned integer), kept as ``t_sensor``;
* ``kind``      -- ``R``: ``force`` is the amplifier's raw counts (signed integer), to be tared and
  scaled here; ``F``: ``force`` is already a calibrated load-cell force in N (tare still applies);
* ``current_a`` -- supply current into the ESC [A]; ``voltage_v`` -- supply voltage [V];
* ``*HH``       -- optional NMEA-0183-style checksum: XOR of the bytes between ``$`` and ``*``, two
  hex digits.  When present it is checked.

Anything else (a line that does not parse, a bad checksum, a non-finite or out-of-range field,
a boot banner) is rejected and counted (``stats()['rejected']``, with the last reason).
Every accepted line is stamped with the injected clock when it is read.

The force at the load cell becomes thruster thrust by the lever (eq. 18):
``F_T * l1 = F_measured * l2``, i.e. ``F_T = F_measured * l2 / l1`` with ``l1`` the thruster's arm
and ``l2`` the load cell's arm about the pivot.

Tare and scale: :meth:`BenchInstruments.tare` averages readings with no load (thruster at
neutral) into the zero offset; :meth:`BenchInstruments.scale_by_known_weight` averages readings with
a known mass hung on the load cell and sets counts per newton (``m * g`` at the cell).
"""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from liva_fsw.core.config import ConfigError, Section, load_toml, toml_text
from liva_fsw.core.constants import STANDARD_GRAVITY_M_S2
from liva_fsw.drivers.vn100_protocol import checksum8


@dataclass(frozen=True)
class LoadCellCal:
    """Load-cell calibration and lever geometry (eq. 18)."""
    offset: float = 0.0          # reading at zero load (counts for R lines, N for F lines)
    counts_per_n: float | None = None   # R lines: counts per newton at the cell (None: not scaled yet)
    l1_m: float = 1.0            # thruster arm about the pivot
    l2_m: float = 1.0            # load-cell arm about the pivot
    sign: float = 1.0            # -1 if the cell reads negative for forward thrust

    @property
    def lever_ratio(self) -> float:
        """F_T / F_measured = l2 / l1 (eq. 18)."""
        return self.l2_m / self.l1_m


def load_loadcell(path: str | Path) -> LoadCellCal:
    """Read a load-cell calibration file (``[loadcell]`` offset, counts_per_n, l1_m, l2_m, sign)."""
    root = Section(load_toml(path), path)
    doc = root.sub("loadcell")
    cpn = doc.raw("counts_per_n", None)
    if cpn is not None:
        cpn = doc.number("counts_per_n", lo=-1e9, hi=1e9)
        if cpn == 0:
            raise ConfigError(path, "loadcell.counts_per_n", cpn, "a non-zero number")
    sign = doc.number("sign", 1.0, lo=-1.0, hi=1.0)
    if sign not in (1.0, -1.0):
        raise ConfigError(path, "loadcell.sign", sign, "1 or -1")
    cal = LoadCellCal(doc.number("offset", 0.0, lo=-1e9, hi=1e9), cpn, doc.number("l1_m", 1.0, lo=0, lo_open=True, hi=10.0),
                      doc.number("l2_m", 1.0, lo=0, lo_open=True, hi=10.0), sign)
    root.finish()
    return cal


def save_loadcell(cal: LoadCellCal, path: str | Path, comment: str = "") -> None:
    """Write the load-cell calibration file (read by :func:`load_loadcell`), ``comment`` first."""
    lc = {"offset": float(cal.offset)}
    if cal.counts_per_n is not None:
        lc["counts_per_n"] = float(cal.counts_per_n)
    lc.update(l1_m=float(cal.l1_m), l2_m=float(cal.l2_m), sign=float(cal.sign))
    note = "l1_m: the thruster's arm about the pivot, l2_m: the load cell's arm about the pivot (eq. 18)"
    Path(path).write_text(toml_text({"loadcell": lc}, (comment.rstrip("\n") + "\n" if comment else "") + note))


@dataclass(frozen=True)
class BenchSample:
    t: float              # host monotonic time of reception [s]
    t_sensor: float       # microcontroller time [s]
    kind: str             # "R" or "F"
    reading: float        # raw counts or N (as printed)
    current_a: float
    voltage_v: float
    force_cell_n: float   # tared/scaled force at the load cell [N] (NaN if not scaled)
    thrust_n: float       # F_T by eq. 18 [N] (NaN if not scaled)


class LineError(ValueError):
    pass


def checksum(body: str) -> str:
    """The line's ``*HH``: the NMEA-style XOR of the bytes between ``$`` and ``*``, two hex digits
    (the VN-100's 8-bit checksum, :func:`liva_fsw.drivers.vn100_protocol.checksum8`)."""
    return f"{checksum8(body.encode('ascii')):02X}"


def format_line(t_ms: int, kind: str, force: float, current_a: float, voltage_v: float, *, with_checksum: bool = True) -> str:
    """The line a bench microcontroller prints (used by the simulated bench and the docs)."""
    f = f"{int(force)}" if kind == "R" else f"{force:.4f}"
    body = f"BENCH,{int(t_ms)},{kind},{f},{current_a:.3f},{voltage_v:.3f}"
    return f"${body}*{checksum(body)}\r\n" if with_checksum else f"${body}\r\n"


def parse_line(raw: bytes | str) -> tuple[float, str, float, float, float]:
    """Parse one line -> (t_sensor_s, kind, reading, current_a, voltage_v); LineError says why not."""
    if isinstance(raw, bytes):
        try:
            s = raw.decode("ascii")
        except UnicodeDecodeError:
            raise LineError("not ASCII") from None
    else:
        s = raw
    s = s.strip()
    if not s.startswith("$"):
        raise LineError("does not start with '$'")
    body = s[1:]
    if "*" in body:
        body, _, cs = body.partition("*")
        if len(cs) != 2 or checksum(body) != cs.upper():
            raise LineError(f"bad checksum {cs!r} (expected {checksum(body)})")
    f = body.split(",")
    if len(f) != 6 or f[0] != "BENCH":
        raise LineError(f"expected 'BENCH' and 5 fields, got {len(f)} fields")
    try:
        t_ms = int(f[1])
        kind = f[2]
        if kind == "R":
            reading = float(int(f[3]))
        elif kind == "F":
            reading = float(f[3])
        else:
            raise LineError(f"kind {kind!r} is not R or F")
        cur = float(f[4])
        volt = float(f[5])
    except ValueError as exc:
        raise LineError(f"field does not parse: {exc}") from None
    if t_ms < 0:
        raise LineError("negative time stamp")
    if not all(math.isfinite(v) for v in (reading, cur, volt)):
        raise LineError("non-finite field")
    if not (-1000.0 <= cur <= 1000.0) or not (0.0 <= volt <= 100.0):
        raise LineError(f"current {cur} A or voltage {volt} V out of range")
    if kind == "R" and abs(reading) > 2 ** 31:
        raise LineError("raw reading out of range")
    return t_ms / 1000.0, kind, reading, cur, volt


class BenchInstruments:
    """Reader thread for the bench microcontroller's serial line.

    ``port`` is a device path / pyserial URL, or an already open pyserial-like object (with
    ``readline()``).  Samples go into a ring buffer; ``since(t)`` returns those received after t.
    """

    def __init__(self, port, *, baudrate: int = 115200, loadcell: LoadCellCal | None = None,
                 clock=time.monotonic, buffer: int = 200_000):
        self._port_arg = port
        self.baudrate = baudrate
        self.cal = loadcell or LoadCellCal()
        self.clock = clock
        self._buf: deque[BenchSample] = deque(maxlen=buffer)
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ser = None
        self.accepted = 0
        self.rejected = 0
        self.last_reject: str | None = None
        self.error: str | None = None

    # --- life cycle ---
    def open(self) -> "BenchInstruments":
        if self._thread is not None:
            return self
        if isinstance(self._port_arg, (str, Path)):
            import serial
            try:
                self._ser = serial.serial_for_url(str(self._port_arg), baudrate=self.baudrate, timeout=0.1)
            except (serial.SerialException, OSError) as exc:
                raise OSError(f"bench instruments: cannot open {self._port_arg}: {exc}") from None
        else:
            self._ser = self._port_arg
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="bench-instruments", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._ser is not None and isinstance(self._port_arg, (str, Path)):
            try:
                self._ser.close()
            except Exception:
                pass
        self._ser = None

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    # --- reading ---
    MAX_LINE = 256

    def _run(self) -> None:
        pending = b""
        ser = self._ser
        while not self._stop.is_set():
            try:
                n = getattr(ser, "in_waiting", 0)
                chunk = ser.read(n if n > 0 else 1)     # blocks up to the port's timeout
            except Exception as exc:          # device unplugged, pty closed
                self.error = f"serial read failed: {exc}"
                with self._cond:
                    self._cond.notify_all()
                return
            if not chunk:
                continue
            t = self.clock()
            pending += chunk
            *lines, pending = pending.split(b"\n")
            for line in lines:
                self.feed(line + b"\n", t)
            if len(pending) > self.MAX_LINE:
                self._reject(f"no newline in {len(pending)} bytes")
                pending = b""

    def feed(self, line: bytes | str, t: float | None = None) -> BenchSample | None:
        """Parse one line (the reader thread calls this; tests may too)."""
        t = self.clock() if t is None else t
        try:
            ts, kind, reading, cur, volt = parse_line(line)
        except LineError as exc:
            self._reject(str(exc))
            return None
        fc = self._force(kind, reading)
        s = BenchSample(t, ts, kind, reading, cur, volt, fc, fc * self.cal.lever_ratio)
        with self._cond:
            self._buf.append(s)
            self.accepted += 1
            self._cond.notify_all()
        return s

    def _reject(self, why: str) -> None:
        self.rejected += 1
        self.last_reject = why

    def _force(self, kind: str, reading: float) -> float:
        c = self.cal
        if kind == "R":
            if c.counts_per_n is None:
                return float("nan")
            return c.sign * (reading - c.offset) / c.counts_per_n
        return c.sign * (reading - c.offset) * (c.counts_per_n or 1.0)

    def latest(self) -> BenchSample | None:
        with self._cond:
            return self._buf[-1] if self._buf else None

    def since(self, t: float) -> list[BenchSample]:
        with self._cond:
            return [s for s in self._buf if s.t > t]

    def wait_samples(self, n: int, timeout: float, *, after: float | None = None) -> list[BenchSample]:
        """Wait for ``n`` samples received after ``after`` (default now); TimeoutError if they do not come."""
        after = self.clock() if after is None else after
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                got = [s for s in self._buf if s.t > after]
                if len(got) >= n:
                    return got[:n]
                if self.error:
                    raise OSError(f"bench instruments: {self.error}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"bench instruments: {len(got)} of {n} readings in {timeout:g} s "
                                       f"(rejected lines so far: {self.rejected}, last: {self.last_reject})")
                self._cond.wait(min(left, 0.1))

    def stats(self) -> dict:
        return {"accepted": self.accepted, "rejected": self.rejected, "last_reject": self.last_reject}

    # --- tare and scale ---
    def tare(self, n: int = 50, timeout: float = 10.0) -> LoadCellCal:
        """Zero offset from ``n`` readings with no load on the cell (thruster at neutral)."""
        got = self.wait_samples(n, timeout)
        kinds = {s.kind for s in got}
        if len(kinds) != 1:
            raise ValueError("bench instruments: mixed R and F lines during tare")
        self.cal = replace(self.cal, offset=float(np.mean([s.reading for s in got])))
        return self.cal

    def scale_by_known_weight(self, mass_kg: float, n: int = 50, timeout: float = 10.0) -> LoadCellCal:
        """Counts per newton from ``n`` readings with ``mass_kg`` hung on the load cell (after tare)."""
        if not (mass_kg > 0 and math.isfinite(mass_kg)):
            raise ValueError(f"known mass must be a positive number of kg, got {mass_kg!r}")
        got = self.wait_samples(n, timeout)
        if any(s.kind != "R" for s in got):
            raise ValueError("bench instruments: the microcontroller prints calibrated forces (F lines); "
                             "scale it there, or switch it to raw counts (R lines)")
        delta = float(np.mean([s.reading for s in got])) - self.cal.offset
        noise = float(np.std([s.reading for s in got]))
        if abs(delta) < max(10.0 * noise / math.sqrt(n), 1.0):
            raise ValueError(f"bench instruments: the known weight changed the reading by only {delta:.1f} counts "
                             f"(noise {noise:.1f}): is it hung on the cell, and was the cell tared without it?")
        self.cal = replace(self.cal, counts_per_n=self.cal.sign * delta / (mass_kg * STANDARD_GRAVITY_M_S2))
        return self.cal
